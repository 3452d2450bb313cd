"""Where ``forge-train`` gets its frames: one dispatch from a path to a ``FrameSource``.

    RUN_DIR        (holds run.json)                    -> storage.shards.open_run(path)
    BOP folder     (holds train_pbr/, or is a split or
                    scene folder with scene_gt.json)   -> storage.bop.open_bop(path)
    synthetic:...  tests and smoke runs only: tiny ray-cast frames from the source checkout's
                   tests/factory/train/synthetic.py (``synthetic:scenes-8_views-4_objects-2_
                   ids-4+6_width-320_height-240_seed-0``); not part of an installed wheel.

Both readers must return an object satisfying ``factory.train.dataset.FrameSource``.
"""
from __future__ import annotations

import importlib
import sys
from pathlib import Path

from factory.config import ConfigError
from factory.train.dataset import FrameSource

SYNTHETIC = "synthetic:"
_REPO = Path(__file__).resolve().parents[1]


def _reader(module: str, function: str, path: str, kind: str):
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name not in (module, module.split(".")[0]):
            raise
        raise ConfigError("data", f"{path} is a {kind}, but {module} (its reader) is not installed yet") from None
    reader = getattr(mod, function, None)
    if reader is None:
        raise ConfigError("data", f"{path} is a {kind}, but {module}.{function} does not exist yet")
    return reader(path)


def _synthetic(spec: str):
    name = "tests.factory.train.synthetic"
    if not (_REPO / "tests" / "factory" / "train" / "synthetic.py").is_file():
        raise ConfigError("data", f"'{spec}': the synthetic: scheme needs a source checkout (tests/ is not installed)")
    if str(_REPO) not in sys.path:
        sys.path.insert(0, str(_REPO))
    try:
        return importlib.import_module(name).parse_spec(spec)
    except ValueError as exc:
        raise ConfigError("data", str(exc)) from None


def is_bop_folder(path: Path) -> bool:
    return ((path / "train_pbr").is_dir() or (path / "scene_gt.json").is_file()
            or any(path.glob("*/scene_gt.json")) or any(path.glob("*/*/scene_gt.json")))


def open_frame_source(path: str) -> FrameSource:
    """The frames under ``path`` (a run directory, a BOP folder, or a ``synthetic:`` spec).

    Raises ConfigError('data', ...) naming the path when it is missing, of no known kind, its
    reader is not installed, or the reader returns something that is not a FrameSource.
    """
    if path.startswith(SYNTHETIC):
        source = _synthetic(path)
    else:
        p = Path(path)
        if not p.exists():
            raise ConfigError("data", f"{path} does not exist")
        if (p / "run.json").is_file():
            source = _reader("storage.shards", "open_run", path, "run directory (run.json)")
        elif is_bop_folder(p):
            source = _reader("storage.bop", "open_bop", path, "BOP folder")
        else:
            raise ConfigError("data", f"{path} is neither a run directory (no run.json) nor a BOP folder "
                                      "(no train_pbr/ or scene_gt.json)")
    if not isinstance(source, FrameSource):
        missing = [n for n in ("objects", "__len__", "frame", "instances", "scene_key") if not hasattr(source, n)]
        raise ConfigError("data", f"{path}: the reader returned a {type(source).__name__} without {missing}")
    return source
