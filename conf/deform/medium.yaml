# Medium: a clear bend (|goal| <= 135 deg, limits 15-30 deg), visible noise, sometimes one dent.
preset: medium
bend:
  n_bones: [5, 14]
  goal_deg: [-135.0, 135.0]
  limit_deg: [15.0, 30.0]
noise:
  strength: 0.006
dent:
  count: [0, 1]
  radius: [0.05, 0.12]
  depth: [0.1, 0.25]
max_attempts: 12
