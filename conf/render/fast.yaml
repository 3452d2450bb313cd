# No shadows, no sensor noise: the cheapest full-GT frame.
shadows: false
n_lights: [1, 1]
noise_std: [0.0, 0.0]
blur_prob: 0.0
