# Light: a gentle bow (|goal| <= 45 deg, small per-bone limits) and faint surface noise.
preset: light
bend:
  n_bones: [5, 14]
  goal_deg: [-45.0, 45.0]
  limit_deg: [5.0, 15.0]
noise:
  strength: 0.003
dent:
  count: [0, 0]
