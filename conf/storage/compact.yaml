# Blosc/zstd level 3: about 20 % smaller shards, about 2.5x the write time of lz4.
codec: zstd
clevel: 3
