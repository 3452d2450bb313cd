# No deformation: every variant is the canonical model, vertex for vertex (a rigid baseline).
preset: none
bend:
  goal_deg: [0.0, 0.0]
  limit_deg: [0.0, 0.0]
  single_axis_prob: 0.0
noise:
  strength: 0.0
dent:
  count: [0, 0]
