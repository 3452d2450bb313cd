# The BOP'20 PBR scale: 20 targets and 10 distractors per scene.
n_targets: 20
n_distractors: 10
physics:
  # 5 s of simulated time (default 10 s): a pile of 30 settles in ~340 steps (median), but a few
  # scenes in ten have one body spinning or creeping for thousands; they now stop at 1200 steps
  # and drop the bodies still moving as 'not settled'. Scenes settled by then are unchanged.
  max_steps: 1200
