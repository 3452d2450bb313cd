# Blosc/zstd compression level of the zarr arrays (decoded bytes, and so checksums, do not depend on it).
clevel: 3
