# The BOP'20 PBR scale: 20 targets and 10 distractors per scene.
n_targets: 20
n_distractors: 10
