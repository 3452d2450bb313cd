"""Where ``forge-train`` gets its frames: one dispatch from a path to a ``FrameSource``.

    RUN_DIR        (holds run.json)                    -> storage.shards.open_run(path)
    BOP folder     (holds train_pbr/, or is a split or
                    scene folder with scene_gt.json)   -> storage.bop.open_bop(path)
    synthetic:...  smoke runs and tests: tiny ray-cast frames, ``factory.train.synthetic``
                   (``synthetic:scenes-8_views-4_objects-2_ids-4+6_width-320_height-240_seed-0``)

Both readers return an object satisfying ``factory.train.dataset.FrameSource``. A BOP folder
without xyz maps (annotated recordings, other datasets) gets its coordinate targets ray-cast
from its models at the GT poses (``factory.train.coordinates.RenderedCoordinates``).
"""
import logging
from pathlib import Path


from factory.config import ConfigError
from factory.train.coordinates import RenderedCoordinates
from factory.train.dataset import FrameSource
from factory.train.synthetic import parse_spec
from storage.bop import DEFAULT_SPLIT, BopDataset, open_bop, read_models_tables, read_ply_mesh
from storage.shards import open_run

SYNTHETIC = "synthetic:"

log = logging.getLogger("poseforge.train")


def model_meshes(data: BopDataset) -> dict:
    """(obj_id, variant_id) -> (vertices, faces, canonical vertices), metres, of every model of
    a BOP dataset; a variant's canonical vertices are its base model's (same topology)."""
    info, _, _ = read_models_tables(data.root)
    plys = {i: read_ply_mesh(data.root / "models" / f"obj_{i:06d}.ply") for i in sorted(info)}
    out = {}
    for bop_id, (vertices, faces) in plys.items():
        base, variant = data.base_of(bop_id)
        canonical = plys.get(base, (vertices, faces))[0]
        out[(base, variant)] = (vertices / 1000.0, faces, (canonical if len(canonical) == len(vertices)
                                                           else vertices) / 1000.0)
    return out


def with_coordinates(data: BopDataset) -> FrameSource:
    """``data`` itself when its scenes hold xyz maps, else wrapped in ``RenderedCoordinates``."""
    if any((data.scene_path(s) / "xyz").is_dir() for s in data.scene_ids):
        return data
    log.info("%s has no xyz maps: coordinate targets are ray-cast from its models at the GT poses", data.root)
    return RenderedCoordinates(data, model_meshes(data))


def is_bop_folder(path: Path) -> bool:
    return ((path / "train_pbr").is_dir() or (path / "scene_gt.json").is_file()
            or any(path.glob("*/scene_gt.json")) or any(path.glob("*/*/scene_gt.json")))


def open_frame_source(path: str, split: str = DEFAULT_SPLIT) -> FrameSource:
    """The frames under ``path`` (a run directory, a BOP folder, or a ``synthetic:`` spec);
    ``split`` is the BOP split folder read when ``path`` is a dataset folder.

    Raises ConfigError('data', ...) naming the path when it is missing, of no known kind or
    unreadable.
    """
    if path.startswith(SYNTHETIC):
        try:
            return parse_spec(path)
        except ValueError as exc:
            raise ConfigError("data", str(exc)) from None
    p = Path(path)
    if not p.exists():
        raise ConfigError("data", f"{path} does not exist")
    if not ((p / "run.json").is_file() or is_bop_folder(p)):
        raise ConfigError("data", f"{path} is neither a run directory (no run.json) nor a BOP folder "
                                  "(no train_pbr/ or scene_gt.json)")
    try:
        return open_run(path) if (p / "run.json").is_file() else with_coordinates(open_bop(path, split))
    except (FileNotFoundError, ValueError) as exc:
        raise ConfigError("data", str(exc)) from None
