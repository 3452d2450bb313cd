# A BOP models/ folder: obj_XXXXXX.ply in millimetres plus models_info.json (symmetries kept).
source: bop
models_dir: ???
units: mm
