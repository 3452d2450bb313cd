# Heavy: the thesis' full ranges (|goal| <= 270 deg, limits 30-50 deg), strong noise, up to two
# dents. Stubby objects fold under such bends; the quality limits redraw them (more attempts).
preset: heavy
bend:
  n_bones: [5, 14]
  goal_deg: [-270.0, 270.0]
  limit_deg: [30.0, 50.0]
noise:
  strength: 0.01
dent:
  count: [0, 2]
  radius: [0.05, 0.15]
  depth: [0.1, 0.3]
max_attempts: 16
