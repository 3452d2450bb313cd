# The BOP'20 PBR scale: 20 targets and 10 distractors per scene.
n_targets: 20
n_distractors: 10
# Piles of 30 settle sooner with more damping and rolling/spinning friction (bench_physics, 10
# fixed-seed piles against the defaults): steps median 452 -> ~290, max 1672 -> ~680; the cap
# (5 s simulated) bounds the worst case.
physics:
  linear_damping: 0.3
  angular_damping: 0.6
  rolling_friction: 0.01
  spinning_friction: 0.01
  max_steps: 1200
