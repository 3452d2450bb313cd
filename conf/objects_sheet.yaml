# forge-objects: a table and a PNG contact sheet of an object set.
defaults:
  - objects_sheet_schema
  - hydra_quiet
  - objects: household
  - _self_
out: objects.png
columns: 4
tile: 256
