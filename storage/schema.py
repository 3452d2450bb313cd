"""The run store's layout as code: every path template, array name, dtype, unit and chunk shape.

Readers check ``FORMAT_VERSION``; bump it on any change that old readers would misread.

Run directory::

    run.json                          resolved config, its hash, seed, shard plan, versions
    driver.lock                       the driver holding the run (host, pid, heartbeat)
    objects/<obj_id:06d>.zarr          canonical model + variants (n_variants, V, 3) of one object
    objects/<obj_id:06d>.commit.json   canonical model written (last)
    objects/<obj_id:06d>.variants/<chunk:04d>.json   a chunk of variants written, with their stats
    shards/<shard:06d>.zarr            frames of one shard (one frame per chunk)
    shards/<shard:06d>.commit.json     commit record (frame count, checksums, seed, timings), written last
    shards/<shard:06d>.failed.json     failure record (error, traceback) of the latest attempt
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numcodecs import blosc
from zarr.codecs import BloscCodec, BloscShuffle

FORMAT_VERSION = 1
DEPTH_SCALE_MM = 0.1  # stored depth * 0.1 = millimetres (BOP PBR's depth_scale); max 6.5535 m
MAX_DEPTH_M = 65535 * DEPTH_SCALE_MM / 1000.0

RUN_JSON = "run.json"
LOCK = "driver.lock"


def object_group(obj_id: int) -> str:
    return f"objects/{obj_id:06d}.zarr"


def object_commit(obj_id: int) -> str:
    return f"objects/{obj_id:06d}.commit.json"


def variant_chunk_commit(obj_id: int, chunk: int) -> str:
    return f"objects/{obj_id:06d}.variants/{chunk:04d}.json"


def shard_group(shard_id: int) -> str:
    return f"shards/{shard_id:06d}.zarr"


def shard_commit(shard_id: int) -> str:
    return f"shards/{shard_id:06d}.commit.json"


def shard_failure(shard_id: int) -> str:
    return f"shards/{shard_id:06d}.failed.json"


CODECS = ("lz4", "zstd")
DEFAULT_CODEC, DEFAULT_CLEVEL = "lz4", 5  # make bench: under half zstd 3's write time, ~25 % larger shards


def compressor(codec: str = DEFAULT_CODEC, clevel: int = DEFAULT_CLEVEL) -> BloscCodec:
    """Blosc with byte shuffle. Measured on demo frames against bit-shuffle: xyz maps and bit
    planes compress 2-3x faster and xyz maps 10-20 % smaller with either codec; lz4 depth too."""
    return BloscCodec(cname=codec, clevel=clevel, shuffle=BloscShuffle.shuffle)


# Write every chunk, even one equal to the fill value: zarr's test for such chunks cost more
# than compressing them (30-45 % of the shard writing time on demo frames).
WRITE_CONFIG = {"write_empty_chunks": True}


def use_codec_threads(n: int) -> None:
    """Threads Blosc may use in this process. A generation worker sets 1: the cores are already
    shared out one worker each, and Blosc's default (one thread per core) oversubscribes them."""
    blosc.set_nthreads(n)


@dataclass(frozen=True)
class ArraySpec:
    dtype: str
    shape: tuple  # per frame (or per instance row); 'H', 'W' stand for the image size
    unit: str
    per_frame_chunk: bool  # one chunk per frame (images) vs. one chunk for the whole array

    def frame_shape(self, height: int, width: int) -> tuple[int, ...]:
        return tuple(height if s == "H" else width if s == "W" else s for s in self.shape)


FRAME_ARRAYS = {
    "rgb": ArraySpec("uint8", ("H", "W", 3), "sRGB 0..255", True),
    "depth": ArraySpec("uint16", ("H", "W"), "z-depth in 0.1 mm (x DEPTH_SCALE_MM = mm), 0 = no surface", True),
    "instance": ArraySpec("uint16", ("H", "W"), "0 = background, k = instance k of the scene", True),
    "xyz": ArraySpec("float32", ("H", "W", 3), "canonical-model coordinates of the surface seen, metres; 0 off objects", True),
    "amodal_bits": ArraySpec("uint64", ("H", "W"), "bit k-1: instance k's full silhouette (cropped to the image)", True),
    "visib_bits": ArraySpec("uint64", ("H", "W"), "bit k-1: instance k's visible pixels (BOP depth test)", True),
    "K": ArraySpec("float64", (3, 3), "camera matrix, pixels", False),
    "T_w2c": ArraySpec("float64", (4, 4), "world -> camera (OpenCV axes), metres", False),
    "scene_index": ArraySpec("int32", (), "scene of the shard this frame belongs to", False),
    "view_index": ArraySpec("int32", (), "view within its scene", False),
}

INSTANCE_ARRAYS = {
    "frame": ArraySpec("int32", (), "frame index within the shard", False),
    "instance_id": ArraySpec("uint16", (), "k of the instance map and bit planes", False),
    "obj_id": ArraySpec("int32", (), "object id (distractors >= 1000)", False),
    "variant_id": ArraySpec("int32", (), "deformation variant, -1 = canonical", False),
    "is_target": ArraySpec("bool", (), "a target (in scene_gt) rather than a distractor", False),
    "T_m2c": ArraySpec("float64", (4, 4), "model (variant frame) -> camera, metres", False),
    "bbox_obj": ArraySpec("int32", (4,), "[x, y, w, h] of the full silhouette, may leave the image", False),
    "bbox_visib": ArraySpec("int32", (4,), "[x, y, w, h] of the visible pixels, -1s when none", False),
    "px_count_all": ArraySpec("int64", (), "silhouette pixels on BOP's 3x canvas", False),
    "px_count_valid": ArraySpec("int64", (), "silhouette pixels in the image with scene depth", False),
    "px_count_visib": ArraySpec("int64", (), "visible pixels", False),
    "visib_fract": ArraySpec("float64", (), "px_count_visib / px_count_all", False),
}


def depth_to_stored(depth_m: np.ndarray, source: str) -> np.ndarray:
    """float z-depth in metres -> uint16 in 0.1 mm; refuses depths the format cannot hold."""
    if depth_m.size and float(depth_m.max()) > MAX_DEPTH_M:
        raise ValueError(f"{source}: depth {float(depth_m.max()):.3f} m exceeds the {MAX_DEPTH_M} m the uint16 "
                         f"0.1 mm format holds; shrink the camera radius or the floor")
    return np.round(depth_m * (1000.0 / DEPTH_SCALE_MM)).astype(np.uint16)


def depth_from_stored(stored: np.ndarray) -> np.ndarray:
    return stored.astype(np.float32) * np.float32(DEPTH_SCALE_MM / 1000.0)
