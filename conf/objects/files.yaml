# Mesh files matching a glob (PLY, OBJ+MTL, STL, GLB); ids follow the sorted file order.
source: files
glob: ???
units: auto
