# Blosc/lz4: fast writes (a worker spends little of its time compressing). Decoded bytes, and so
# checksums, do not depend on the codec.
codec: lz4
clevel: 5
