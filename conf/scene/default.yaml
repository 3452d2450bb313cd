# Thesis §4.3: seven targets and six distractors dropped into a box with walls.
n_targets: 7
n_distractors: 6
