# The BOP'20 PBR scale: 20 targets and 10 distractors per scene.
n_targets: 20
n_distractors: 10
# Piles of 30 that have not settled after 2.5 s simulated stop as soon as their last bodies
# creep or rock under twice the rest thresholds (bench_physics, 20 fixed-seed piles against
# the defaults: steps mean 609 -> 464, p90 1643 -> 619, max 2400 -> 1619; bodies kept and
# penetration unchanged; the rest check as the defaults'). Piles settled by then are unchanged.
physics:
  late_rest_after: 600
  late_rest_scale: 2.0
