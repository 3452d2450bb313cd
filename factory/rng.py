"""Generators derived from (run seed, stage, unit ids), never from time or worker order."""
from __future__ import annotations

import zlib

import numpy as np


def stage_key(stage: str) -> int:
    """A stable 32-bit number for a stage name (``hash()`` is salted per process)."""
    return zlib.crc32(stage.encode("utf-8"))


def derive_rng(run_seed: int, stage: str, *unit: int) -> np.random.Generator:
    """The generator of one unit of work, e.g. ``derive_rng(seed, "scene", shard, scene)``."""
    if run_seed < 0 or any(u < 0 for u in unit):
        raise ValueError(f"seeds and unit ids must be non-negative, got {run_seed}, {unit}")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([run_seed, stage_key(stage), *unit])))
