# forge-fixture: printable fixtures with an AprilTag seat (paper 000, §III). Lengths in mm.
defaults:
  - fixture_schema
  - hydra_quiet
  - objects: household
  - fixture/printer: prusa_mk4
  - _self_
type: auto            # auto | topdown | slider | topper (layout=... builds a scene fixture)
clearance_mm: 0.3
out_dir: fixtures_out
layout: ""
seed: 0
sheet_dpi: 600
