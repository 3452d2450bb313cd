"""BOP datasets: the writer pieces of ``forge-export``, a reader (``open_bop``) and the checker.

Rules: ``notes/bop-format.md`` (bop_toolkit's layout, JSON style, masks, gt_info definitions).
What this module adds to the standard layout, all optional for readers of other datasets::

    DATASET/
      camera.json                         fx, fy, cx, cy, width, height, depth_scale (first frame's camera)
      export.json                         which run and options made this dataset (a re-export must match)
      models/obj_XXXXXX.ply (+ .png)      mm; one model per (object, variant) seen in the scenes
      models/models_info.json             diameter, min/size; symmetries for canonical models only
      models/variants.json                per obj_id: base_obj_id, variant_id (-1 = canonical), name
      models/xyz_normalisation.json       per base obj_id: min, size (mm) of the canonical model's bbox
      train_pbr/<shard:06d>/              one scene folder per committed shard (scene id = shard id)
        rgb/ depth/ mask/ mask_visib/     as BOP
        xyz/{im:06d}_{gt:06d}.png         canonical coordinates of the surface seen, cropped to bbox_visib
        scene_camera.json scene_gt.json scene_gt_info.json scene_gt_coco.json
        export_record.json                completion marker and provenance (written last, see below)

Deformed objects: a deformed instance has its own obj_id, ``1000 * base_obj_id + variant_id + 1``
(the canonical model keeps ``base_obj_id``), with its deformed mesh in ``models/``; every BOP
tool then uses the geometry that is really in the image. ``variants.json`` maps ids back.

xyz maps: ``xyz/{im}_{gt}.png`` is a 16-bit RGB PNG covering gt's ``bbox_visib`` (``h + 1`` rows,
``w + 1`` columns from ``(x, y)``). At pixels where that instance is the surface seen, channel c
holds ``1 + round(65534 * (p_c - min_c) / size_c)`` for the canonical-model point p (mm) and
the base object's ``xyz_normalisation`` (min, size); 0 means no value. Nothing is written for a
gt with no visible pixel.

Completion: a scene is written into ``DATASET/.partial/`` and renamed into the split folder
when whole, with ``export_record.json`` written last inside it; a scene folder counts as done
only with a record naming the same shard and commit checksums. Readers therefore never see a
half-written scene; a leftover partial folder is deleted and the scene redone.
"""
import datetime
import json
import os
import re
import shutil
import socket
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import cv2
import numpy as np
import trimesh

from factory import bop_checks
from factory.bop_checks import clip_bbox
from factory.config import require, require_choice
from factory.frame import MAX_INSTANCES, Frame, InstanceGT, bit_plane, set_bit_plane
from factory.gt import bbox_from_mask
from factory.objects.model import ObjectModel, diameter
from factory.raycast import RayScene
from storage import schema
from storage.schema import XYZ_LEVELS, decode_xyz, encode_xyz
from storage.images import decode_image, encode_image
from storage.location import Location
from storage.meshes import ply_bytes, split_uv_seams
from storage.objects_store import StoredObject
from storage.runstore import config_diff, pid_alive
from storage.shards import ShardReader

DEFAULT_SPLIT = "train_pbr"
VARIANT_ID_FACTOR = 1000
MAX_VARIANT_ID = 998  # 1000 * b + 998 + 1 stays below 1000 * (b + 1) + 1, the first variant id of b + 1
DEPTH_SCALE = schema.DEPTH_SCALE_MM
VISIB_FRACT_IGNORE = 0.1  # bop_toolkit's calc_gt_coco: ignore instances less visible than this

SCENE_RE = re.compile(r"^\d{6}$")
PARTIAL_DIR = ".partial"
EXPORT_JSON = "export.json"
EXPORT_RECORD = "export_record.json"
MODELS_DIR = "models"
MODELS_INFO = "models/models_info.json"
VARIANTS_JSON = "models/variants.json"
XYZ_NORMALISATION = "models/xyz_normalisation.json"
SCENE_FILES = ("scene_camera.json", "scene_gt.json", "scene_gt_info.json")


# ---------------------------------------------------------------------------------------------
# Names, JSON and files

def rgb_name(im_id: int, ext: str) -> str:
    return f"rgb/{im_id:06d}.{ext}"


def depth_name(im_id: int) -> str:
    return f"depth/{im_id:06d}.png"


def mask_name(folder: str, im_id: int, gt_id: int) -> str:
    """``mask``, ``mask_visib`` or ``xyz`` file of gt ``gt_id`` (index into the image's scene_gt list)."""
    return f"{folder}/{im_id:06d}_{gt_id:06d}.png"


def bop_json_text(content: Any) -> str:
    """JSON as bop_toolkit's ``inout.save_json`` writes it: one top-level entry per line, keys sorted
    (int keys numerically, written as strings), each value ``json.dumps(v, sort_keys=True)``."""
    if isinstance(content, dict):
        items = sorted(content.items(), key=lambda kv: kv[0])
        lines = [f'  "{k}": {json.dumps(v, sort_keys=True)}' for k, v in items]
        return "{\n" + ",\n".join(lines) + ("\n" if lines else "") + "}"
    if isinstance(content, list):
        lines = [f"  {json.dumps(v, sort_keys=True)}" for v in content]
        return "[\n" + ",\n".join(lines) + ("\n" if lines else "") + "]"
    return json.dumps(content, sort_keys=True)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``path`` whole or not at all (temp file + rename in the same folder)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_bop_json(path: Path, content: Any) -> None:
    write_atomic(Path(path), bop_json_text(content).encode())


def read_json(path: Path) -> Any:
    """A JSON file, with errors naming it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: invalid JSON ({exc})") from exc


def int_keys(content: Mapping, source: str) -> Dict[int, Any]:
    """A BOP per-id dict with its string keys as ints; a non-integer key is an error naming ``source``."""
    out = {}
    for key, value in content.items():
        try:
            out[int(key)] = value
        except (TypeError, ValueError):
            raise ValueError(f"{source}: key {key!r} is not an integer id") from None
    return out


# ---------------------------------------------------------------------------------------------
# Ids and per-image records

def bop_obj_id(obj_id: int, variant_id: int) -> int:
    """The BOP obj_id of (object, variant): the object's own id for the canonical model (-1), else
    ``1000 * obj_id + variant_id + 1``."""
    if not 1 <= obj_id < VARIANT_ID_FACTOR:
        raise ValueError(f"target obj_id {obj_id} is outside 1..{VARIANT_ID_FACTOR - 1}; the BOP id scheme "
                         f"reserves 1000 * obj_id + variant + 1 for variants")
    if variant_id < 0:
        return obj_id
    if variant_id > MAX_VARIANT_ID:
        raise ValueError(f"object {obj_id}: variant {variant_id} exceeds {MAX_VARIANT_ID}, the most the BOP id "
                         f"scheme 1000 * obj_id + variant + 1 can hold")
    return VARIANT_ID_FACTOR * obj_id + variant_id + 1


def camera_record(K: np.ndarray, T_w2c: np.ndarray, depth_scale: float = DEPTH_SCALE) -> dict:
    """``scene_camera.json`` entry: cam_K (9, row-major), depth_scale, cam_R_w2c (9), cam_t_w2c (3, mm)."""
    return {"cam_K": [float(v) for v in np.asarray(K, np.float64).reshape(9)], "depth_scale": float(depth_scale),
            "cam_R_w2c": [float(v) for v in np.asarray(T_w2c, np.float64)[:3, :3].reshape(9)],
            "cam_t_w2c": [float(v) * 1000.0 for v in np.asarray(T_w2c, np.float64)[:3, 3]]}


def gt_record(obj_id: int, T_m2c: np.ndarray) -> dict:
    """``scene_gt.json`` entry of a model -> camera pose (metres in, mm out)."""
    T = np.asarray(T_m2c, np.float64)
    return {"obj_id": int(obj_id), "cam_R_m2c": [float(v) for v in T[:3, :3].reshape(9)],
            "cam_t_m2c": [float(v) * 1000.0 for v in T[:3, 3]]}


def gt_info_record(gt: InstanceGT) -> dict:
    """``scene_gt_info.json`` entry, straight from the store (computed once, by the renderer)."""
    return {"bbox_obj": [int(v) for v in gt.bbox_obj], "bbox_visib": [int(v) for v in gt.bbox_visib],
            "px_count_all": int(gt.px_count_all), "px_count_valid": int(gt.px_count_valid),
            "px_count_visib": int(gt.px_count_visib), "visib_fract": float(gt.visib_fract)}


def mask_rle(mask: np.ndarray) -> dict:
    """Uncompressed COCO RLE of a (H, W) bool mask, column-major, as bop_toolkit's ``binary_mask_to_rle``
    (counts alternate zeros and ones, starting with zeros). Only the columns holding the mask are scanned."""
    height, width = mask.shape
    size = [int(height), int(width)]
    cols = np.flatnonzero(mask.any(axis=0))
    if len(cols) == 0:
        return {"counts": [height * width] if mask.size else [], "size": size}
    x0, x1 = int(cols[0]), int(cols[-1])
    flat = mask[:, x0:x1 + 1].ravel(order="F")
    edges = np.concatenate([[0], np.flatnonzero(flat[1:] != flat[:-1]) + 1, [flat.size]])
    counts = np.diff(edges)
    if flat[0]:
        counts = np.concatenate([[0], counts])
    counts[0] += x0 * height
    if not flat[-1]:
        counts[-1] += (width - 1 - x1) * height
    else:
        counts = np.concatenate([counts, [(width - 1 - x1) * height]]) if x1 < width - 1 else counts
    return {"counts": counts.tolist(), "size": size}


def rle_mask(rle: dict) -> np.ndarray:
    """The (H, W) bool mask of an uncompressed COCO RLE."""
    h, w = rle["size"]
    flat = np.zeros(h * w, bool)
    start = 0
    for i, count in enumerate(rle["counts"]):
        if i % 2 == 1:
            flat[start:start + count] = True
        start += count
    return flat.reshape((h, w), order="F")


def coco_bbox(mask: np.ndarray) -> List[int]:
    """COCO ``[x, y, w, h]`` of a mask, with COCO's ``w = x_max - x_min + 1`` (bop_toolkit's pycoco_utils)."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    return [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]


MASK_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


def mask_png(mask: np.ndarray) -> bytes:
    """PNG bytes of a (H, W) bool mask as 0/255 uint8. Masks are mostly zeros: without row
    filters zlib level 1 encodes them ~40% faster than OpenCV's default, a few hundred bytes larger."""
    ok, buffer = cv2.imencode(".png", mask.view(np.uint8) * np.uint8(255), MASK_PNG_PARAMS)
    if not ok:
        raise ValueError(f"OpenCV could not encode a mask of shape {mask.shape}")
    return buffer.tobytes()


def gt_mask(bits: np.ndarray, gt: InstanceGT) -> np.ndarray:
    """(H, W) bool mask of instance ``gt`` in a frame's (H, W) uint64 bit planes. Only the window
    of its bbox_obj cut to the image is unpacked: its silhouette, and so its visible part, lie in it."""
    height, width = bits.shape
    out = np.zeros((height, width), bool)
    x, y, w, h = clip_bbox(gt.bbox_obj, width, height)
    if w >= 0:
        window = (slice(y, y + h + 1), slice(x, x + w + 1))
        out[window] = bit_plane(bits[window], gt.instance_id)
    return out


# ---------------------------------------------------------------------------------------------
# Export options

@dataclass
class BopExportConfig:
    """What goes into the exported BOP folder (Hydra schema ``export.bop``)."""

    split: str = DEFAULT_SPLIT
    rgb_format: str = "jpg"  # jpg (BOP's PBR splits) or png (lossless)
    jpeg_quality: int = 95
    xyz: bool = True  # xyz/ coordinate maps and models/xyz_normalisation.json
    coco: bool = True  # scene_gt_coco.json
    dataset_name: str = ""  # COCO supercategory / description; empty: the out_dir's folder name

    def __post_init__(self):
        require(bool(re.fullmatch(r"[A-Za-z0-9_]+", self.split)), "split",
                f"'{self.split}' must be a plain folder name (letters, digits, _)")
        require_choice(self.rgb_format, "rgb_format", ["jpg", "png"])
        require(1 <= self.jpeg_quality <= 100, "jpeg_quality", f"must be in [1, 100], got {self.jpeg_quality}")

    def identity(self) -> dict:
        """The options a dataset is made with (``export.json``); a re-export must use the same."""
        return {"split": self.split, "rgb_format": self.rgb_format, "jpeg_quality": int(self.jpeg_quality),
                "xyz": bool(self.xyz), "coco": bool(self.coco)}


# ---------------------------------------------------------------------------------------------
# Models

@dataclass(frozen=True)
class ModelEntry:
    """One model of the dataset: BOP ``bop_id`` is (``base_obj_id``, ``variant_id``) of the run."""

    bop_id: int
    base_obj_id: int
    variant_id: int
    name: str


def model_info_record(model: ObjectModel, with_symmetries: bool) -> dict:
    """``models_info.json`` entry (mm) of ``model``; symmetries as 16 numbers / axis+offset, mm."""
    record = model.info.to_bop()
    if with_symmetries and len(model.symmetries_discrete):
        mats = np.array(model.symmetries_discrete, np.float64).reshape(-1, 4, 4).copy()
        mats[:, :3, 3] *= 1000.0
        record["symmetries_discrete"] = [[float(v) for v in m.reshape(16)] for m in mats]
    if with_symmetries and model.symmetries_continuous:
        record["symmetries_continuous"] = [
            {"axis": [float(v) for v in np.asarray(s["axis"], np.float64)],
             "offset": [float(v) * 1000.0 for v in np.asarray(s["offset"], np.float64)]}
            for s in model.symmetries_continuous]
    return record


def model_ply(model: ObjectModel, texture_file: Optional[str]) -> bytes:
    """PLY bytes of ``model`` in mm with vertex normals, and UVs pointing at ``texture_file`` (a
    texture shared by the variants of one object) or its vertex colours."""
    normals = model.vertex_normals
    if model.has_texture and texture_file:
        source, faces, uv = split_uv_seams(model.faces, model.corner_uv)
        return ply_bytes(model.vertices[source] * 1000.0, faces, normals=normals[source], uv=uv,
                         texture_file=texture_file)
    return ply_bytes(model.vertices * 1000.0, model.faces, normals=normals, colors=model.vertex_colors)


def read_models_tables(root: Path) -> Tuple[dict, dict, dict]:
    """(models_info, variants, xyz_normalisation) of an existing dataset, int keys; empty when absent."""
    out = []
    for rel in (MODELS_INFO, VARIANTS_JSON, XYZ_NORMALISATION):
        path = root / rel
        out.append(int_keys(read_json(path), str(path)) if path.is_file() else {})
    return out[0], out[1], out[2]


def write_models(root: Path, canonical: Mapping[int, ObjectModel], variant_vertices, entries: Sequence[ModelEntry],
                 *, xyz: bool = True) -> List[int]:
    """Add the models of ``entries`` to ``root/models`` (those not there yet) and rewrite the tables.

    canonical : base obj_id -> canonical ObjectModel (metres).  variant_vertices(obj_id, variant_id)
    -> (V, 3) float64 metres.  The canonical model of every base object is written too (its
    bbox normalises the xyz maps; its symmetries are the object's). Returns the ids written now.
    """
    root = Path(root)
    models = root / MODELS_DIR
    info, variants, norm = read_models_tables(root)
    wanted = {e.bop_id: e for e in entries}
    for base in sorted({e.base_obj_id for e in entries}):
        wanted.setdefault(base, ModelEntry(base, base, -1, canonical[base].name))
    written = []
    for bop_id, entry in sorted(wanted.items()):
        base = canonical[entry.base_obj_id]
        texture = f"obj_{entry.base_obj_id:06d}.png" if base.has_texture else None
        if texture and not (models / texture).is_file():
            write_atomic(models / texture, encode_image(base.texture, ".png"))
        ply = models / f"obj_{bop_id:06d}.ply"
        if not (ply.is_file() and bop_id in info and bop_id in variants):
            model = base if entry.variant_id < 0 else base.with_vertices(
                variant_vertices(entry.base_obj_id, entry.variant_id))
            write_atomic(ply, model_ply(model, texture))
            info[bop_id] = model_info_record(model, with_symmetries=entry.variant_id < 0)
            variants[bop_id] = {"base_obj_id": entry.base_obj_id, "variant_id": entry.variant_id, "name": entry.name}
            written.append(bop_id)
        if xyz:
            lo, size = base.info.min * 1000.0, base.info.size * 1000.0
            norm[entry.base_obj_id] = {"min": [float(v) for v in lo], "size": [float(v) for v in size]}
    write_bop_json(root / MODELS_INFO, info)
    write_bop_json(root / VARIANTS_JSON, variants)
    if xyz:
        write_bop_json(root / XYZ_NORMALISATION, norm)
    return written


def model_entry(obj_id: int, variant_id: int, name: str) -> ModelEntry:
    label = name if variant_id < 0 else f"{name}/variant_{variant_id:03d}"
    return ModelEntry(bop_obj_id(obj_id, variant_id), obj_id, variant_id, label)


def write_camera(root: Path, K: np.ndarray, width: int, height: int, depth_scale: float = DEPTH_SCALE) -> None:
    """``camera.json``: the intrinsics of the dataset (per-image ``cam_K`` in scene_camera.json rules)."""
    K = np.asarray(K, np.float64)
    write_bop_json(Path(root) / "camera.json", {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": float(depth_scale),
                                                "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": int(height),
                                                "width": int(width)})


# ---------------------------------------------------------------------------------------------
# Scenes

def scene_dir(root: Path, split: str, scene_id: int) -> Path:
    return Path(root) / split / f"{scene_id:06d}"


def scene_done(folder: Path, shard_record: dict) -> bool:
    """Is ``folder`` a complete export of the committed shard whose commit record is ``shard_record``?"""
    path = Path(folder) / EXPORT_RECORD
    if not path.is_file():
        return False
    try:
        record = read_json(path)
    except ValueError:
        return False
    return record.get("shard_id") == shard_record["shard_id"] and record.get("checksums") == shard_record["checksums"]


def frame_targets(gts: Sequence[InstanceGT]) -> List[InstanceGT]:
    """The instances of a frame that are objects of the dataset, in gt order (by instance id)."""
    return sorted((g for g in gts if g.is_target), key=lambda g: g.instance_id)


def target_models(reader) -> set:
    """{(obj_id, variant_id)} of the targets in a shard (from its instance table, no image read)."""
    t = reader.instances
    keep = t["is_target"].astype(bool)
    return {(int(o), int(v)) for o, v in zip(t["obj_id"][keep], t["variant_id"][keep])}


def _coco_header(config: BopExportConfig, dataset_name: str, date: str, obj_ids: Sequence[int]) -> dict:
    year = int(date[:4]) if date[:4].isdigit() else 0
    return {"info": {"description": f"{dataset_name}_{config.split}", "url": "", "version": "0.1.0", "year": year,
                     "contributor": "poseforge", "date_created": date},
            "licenses": [], "categories": [{"id": int(i), "name": str(i), "supercategory": dataset_name} for i in obj_ids],
            "images": [], "annotations": []}


def bop_file_name(channel: schema.Channel, im_id: int, gt_id: Optional[int] = None, ext: str = "png") -> str:
    """The file of ``channel`` (a ``schema.BOP_CHANNELS`` entry) for image ``im_id`` (and gt ``gt_id``);
    ``ext``: the rgb format (every other file is a PNG)."""
    if channel.bop.per == "gt":
        return mask_name(channel.bop.folder, im_id, gt_id)
    return f"{channel.bop.folder}/{im_id:06d}.{ext if channel.bop.content == 'rgb' else 'png'}"


def gt_window(gt: InstanceGT) -> Tuple[slice, slice]:
    """The (rows, columns) of gt's ``bbox_visib`` (``h + 1`` x ``w + 1`` pixels), the crop of its coded files."""
    x, y, w, h = gt.bbox_visib
    return slice(y, y + h + 1), slice(x, x + w + 1)


def gt_context(owner: np.ndarray, normalisation: Optional[Mapping[int, dict]], obj_id: int) -> schema.GtContext:
    """A coded file's context: the owned pixels of its crop and the base object's xyz normalisation (mm)."""
    norm = (normalisation or {}).get(obj_id)
    if norm is None:
        return schema.GtContext(owner)
    return schema.GtContext(owner, np.asarray(norm["min"], np.float64), np.asarray(norm["size"], np.float64))


def _image_file(channel: schema.Channel, value: np.ndarray, config: BopExportConfig) -> bytes:
    """Bytes of a per-image file: rgb as the export's format, depth (stored 0.1 mm) as a 16-bit PNG."""
    if channel.bop.content == "rgb":
        return encode_image(value, f".{config.rgb_format}", jpeg_quality=config.jpeg_quality)
    return encode_image(value, ".png")


def export_shard(root: Path, reader, config: BopExportConfig, *, dataset_name: str, date: str,
                 normalisation: Optional[Mapping[int, dict]] = None) -> dict:
    """Write the committed shard of ``reader`` (a ``storage.shards.ShardReader``) as scene folder
    ``split/<shard_id:06d>`` of the BOP dataset at ``root``; returns its export record.

    Every channel of ``schema.BOP_CHANNELS`` is written: per-image files from the stored arrays
    (depth is the stored uint16 as is: 0.1 mm steps = BOP's PBR depth_scale), gt masks from the
    stored bit planes, coded files (xyz/) by their channel's kernel; gt_info is the store's table
    (computed once, at render time). The scene is assembled in ``root/.partial`` and renamed into
    place whole. ``normalisation``: base obj_id -> {"min", "size"} mm (``models/xyz_normalisation.json``),
    needed when ``config.xyz``.
    """
    root = Path(root)
    shard_id = int(reader.shard_id)
    if config.xyz and normalisation is None:
        raise ValueError("export_shard: config.xyz needs the models' xyz normalisation (write the models first)")
    work = root / PARTIAL_DIR / f"{config.split}-{shard_id:06d}-{uuid.uuid4().hex[:12]}"
    channels = [c for c in schema.BOP_CHANNELS if config.xyz or c.bop.content != "coded"]
    for channel in channels:
        (work / channel.bop.folder).mkdir(parents=True, exist_ok=True)
    per_image = [c for c in channels if c.bop.per == "image"]
    masks = [c for c in channels if c.bop.content == "mask"]
    coded = [c for c in channels if c.bop.content == "coded"]
    silhouette = next(c for c in masks if c.check == "mask")
    visible = next(c for c in masks if c.check == "mask_visib")
    ext = config.rgb_format
    scene_camera, scene_gt, scene_gt_info = {}, {}, {}
    coco_images, coco_annotations, used = [], [], set()
    n_gt = 0
    for im_id, stored in enumerate(reader.stored_frames()):
        height, width = stored["instance"].shape
        for channel in per_image:
            (work / bop_file_name(channel, im_id, ext=ext)).write_bytes(_image_file(channel, stored[channel.name], config))
        decoded = {c.name: stored[c.name] if c.from_store is None else c.from_store(stored[c.name], schema.FrameContext(
            f"shard {shard_id} frame {im_id}", stored["instance"])) for c in coded}
        gts = frame_targets(reader.instance_gts(im_id))
        if len(gts) > MAX_INSTANCES:
            raise ValueError(f"shard {shard_id} frame {im_id}: {len(gts)} targets exceed {MAX_INSTANCES}")
        coco_images.append({"id": im_id, "file_name": rgb_name(im_id, ext), "width": int(width), "height": int(height),
                            "date_captured": date, "license": 1, "coco_url": "", "flickr_url": ""})
        records = []
        for gt_id, g in enumerate(gts):
            bop_id = bop_obj_id(g.obj_id, g.variant_id)
            used.add(bop_id)
            records.append(gt_record(bop_id, g.T_m2c))
            planes = {c.name: gt_mask(stored[c.name], g) for c in masks}
            for channel in masks:
                (work / bop_file_name(channel, im_id, gt_id)).write_bytes(mask_png(planes[channel.name]))
            if g.bbox_visib[2] >= 0:
                window = gt_window(g)
                context = gt_context(stored["instance"][window] == g.instance_id, normalisation, g.obj_id)
                for channel in coded:
                    values = channel.to_bop(decoded[channel.name][window], context)
                    (work / bop_file_name(channel, im_id, gt_id)).write_bytes(encode_image(values, ".png"))
            full, seen = planes[silhouette.name], planes[visible.name]
            if config.coco and seen.any() and full.any():
                coco_annotations.append({"id": len(coco_annotations) + 1, "image_id": im_id, "category_id": bop_id,
                                         "iscrowd": 0, "area": int(seen.sum()), "bbox": coco_bbox(full),
                                         "segmentation": mask_rle(seen), "width": int(width), "height": int(height),
                                         "ignore": bool(g.visib_fract < VISIB_FRACT_IGNORE)})
        n_gt += len(gts)
        scene_camera[im_id] = camera_record(stored["K"], stored["T_w2c"])
        scene_gt[im_id] = records
        scene_gt_info[im_id] = [gt_info_record(g) for g in gts]
    write_bop_json(work / "scene_camera.json", scene_camera)
    write_bop_json(work / "scene_gt.json", scene_gt)
    write_bop_json(work / "scene_gt_info.json", scene_gt_info)
    if config.coco:
        coco = _coco_header(config, dataset_name, date, sorted(used))
        coco["images"], coco["annotations"] = coco_images, coco_annotations
        (work / "scene_gt_coco.json").write_text(json.dumps(coco))
    record = {"format": "poseforge-bop-scene", "format_version": 1, "shard_id": shard_id,
              "checksums": reader.record["checksums"], "n_images": len(reader), "n_gt": n_gt,
              "options": config.identity(), "obj_ids": sorted(used),
              "scene_index": [reader.scene_index(i) for i in range(len(reader))],
              "view_index": [reader.view_index(i) for i in range(len(reader))]}
    write_bop_json(work / EXPORT_RECORD, record)
    final = scene_dir(root, config.split, shard_id)
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():
        shutil.rmtree(final)
    os.rename(work, final)
    return record


# ---------------------------------------------------------------------------------------------
# The dataset as a whole

def check_or_write_export_json(root: Path, identity: dict) -> None:
    """Record what makes this dataset (run, its config hash, export options) or refuse a mismatch."""
    path = Path(root) / EXPORT_JSON
    if path.is_file():
        held = read_json(path)
        if held.get("run_config_hash") != identity["run_config_hash"] or held.get("options") != identity["options"]:
            diff = config_diff({k: held.get(k) for k in ("run_config_hash", "options")},
                               {k: identity[k] for k in ("run_config_hash", "options")})
            raise ValueError(f"{root} was exported from another run or with other options; refusing to mix them "
                             f"(export.json -> this command):\n  " + "\n  ".join(diff)
                             + "\nUse a new out_dir, or repeat the original command to resume.")
        return
    write_bop_json(path, identity)


def clear_partials(root: Path, only_empty: bool = False) -> int:
    """Delete the half-written scenes (``root/.partial``) of an interrupted export; returns how many.
    ``only_empty``: remove the folder only if nothing is left in it (the end of a clean export)."""
    partial = Path(root) / PARTIAL_DIR
    if not partial.is_dir():
        return 0
    entries = list(partial.iterdir())
    if only_empty and entries:
        return 0
    shutil.rmtree(partial)
    return len(entries)


class ExportLock:
    """One exporter per dataset folder: ``root/.export.lock`` (host, pid); a dead holder's lock is taken over."""

    def __init__(self, root: Path):
        self.path = Path(root) / ".export.lock"

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = {"host": socket.gethostname(), "pid": os.getpid()}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    held = json.loads(self.path.read_text())
                except (OSError, json.JSONDecodeError):
                    held = {}
                if held.get("host") == me["host"] and not pid_alive(int(held.get("pid", -1))):
                    self.path.unlink(missing_ok=True)
                    continue
                raise RuntimeError(f"{self.path.parent} is being exported by pid {held.get('pid')} on "
                                   f"{held.get('host')}; one exporter per dataset folder. If that process is gone, "
                                   f"delete {self.path}.") from None
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            return self
        raise RuntimeError(f"{self.path}: could not take the export lock")

    def __exit__(self, *exc):
        self.path.unlink(missing_ok=True)


def utc_date(text: str) -> str:
    """A run's ``created`` stamp (``%Y-%m-%dT%H:%M:%S%z``) as COCO's ``YYYY-MM-DD HH:MM:SS``; '' if unparsable."""
    try:
        return datetime.datetime.strptime(text, "%Y-%m-%dT%H:%M:%S%z").strftime("%Y-%m-%d %H:%M:%S")
    except (TypeError, ValueError):
        return ""


@dataclass
class ExportPlan:
    """What an export run does: shards to write, shards already exported, shards left out and why,
    and the models the scenes to write need."""

    todo: List[int]
    done: List[int]
    left: Dict[int, str]
    models: List[ModelEntry]
    frames: int = 0


def plan_export(store, root: Path, config: BopExportConfig) -> ExportPlan:
    """Committed shards without a complete scene folder are to do; failed and pending shards are
    left out (with the failure's reason). ``store``: a ``storage.runstore.RunStore``."""
    todo, done, left, pairs, frames = [], [], {}, set(), 0
    for state in store.shard_states():
        if state.state != "committed":
            left[state.shard_id] = ("failed: " + str(state.record.get("error", "")) if state.state == "failed"
                                    else "pending (not committed yet)")
            continue
        if scene_done(scene_dir(root, config.split, state.shard_id), state.record):
            done.append(state.shard_id)
            continue
        reader = ShardReader(store.location, state.shard_id)
        pairs |= target_models(reader)
        frames += len(reader)
        todo.append(state.shard_id)
    names = {obj_id: StoredObject(store.location, obj_id).model.name for obj_id in {o for o, _ in pairs}}
    models = [model_entry(o, v, names[o]) for o, v in sorted(pairs)]
    return ExportPlan(todo, done, left, models, frames)


def prepare_dataset(store, root: Path, config: BopExportConfig, plan: ExportPlan) -> Optional[Dict[int, dict]]:
    """Before any scene: ``export.json`` (checked against an earlier export), ``camera.json`` (from
    the first shard to export, if there is none yet) and the models the plan needs. Returns the
    xyz normalisation (base obj_id -> {"min", "size"} mm) or None without xyz maps."""
    root = Path(root)
    manifest = store.manifest()
    check_or_write_export_json(root, {"format": "poseforge-bop", "format_version": 1, "run": store.url,
                                      "run_config_hash": manifest["config_hash"], "options": config.identity()})
    if plan.todo and not (root / "camera.json").is_file():
        reader = ShardReader(store.location, plan.todo[0])
        write_camera(root, reader.stored(0)["K"], reader.width, reader.height)
    stored = {}

    def stored_object(obj_id: int):
        if obj_id not in stored:
            stored[obj_id] = StoredObject(store.location, obj_id)
        return stored[obj_id]

    canonical = {e.base_obj_id: stored_object(e.base_obj_id).model for e in plan.models}
    write_models(root, canonical, lambda o, v: stored_object(o).variant_vertices(v), plan.models, xyz=config.xyz)
    if not config.xyz:
        return None
    path = root / XYZ_NORMALISATION
    return int_keys(read_json(path), str(path)) if path.is_file() else {}


def export_shard_from(run_url: str, root: Path, shard_id: int, config: BopExportConfig, *, dataset_name: str,
                      date: str) -> dict:
    """Export one committed shard of the run at ``run_url`` (a unit of work: skips a complete scene)."""
    root = Path(root)
    reader = ShardReader(Location(run_url), shard_id)
    if scene_done(scene_dir(root, config.split, shard_id), reader.record):
        return {"shard_id": shard_id, "skipped": True, "n_images": len(reader)}
    normalisation = None
    if config.xyz:
        path = root / XYZ_NORMALISATION
        normalisation = int_keys(read_json(path), str(path))
    record = export_shard(root, reader, config, dataset_name=dataset_name, date=date, normalisation=normalisation)
    return {"shard_id": shard_id, "skipped": False, "n_images": record["n_images"], "n_gt": record["n_gt"]}


# ---------------------------------------------------------------------------------------------
# Reader

def read_image_file(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    return decode_image(path.read_bytes(), str(path))


PLY_CLASSIC_TYPES = {"char", "uchar", "short", "ushort", "int", "uint", "float", "double"}


def ply_header(path: Path) -> Tuple[List[str], int]:
    """Header lines of a PLY file (up to ``end_header``) and the byte offset of its body."""
    with Path(path).open("rb") as fh:
        head = fh.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    body = head.index(b"\n", end) + 1
    return head[:end].decode("ascii", errors="replace").splitlines(), body


def read_ply_mesh(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of a PLY model, in the file's units (BOP: mm)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: model file not found")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False, maintain_order=True, skip_materials=True)
    except Exception as exc:  # trimesh raises many types for a broken file
        raise ValueError(f"{path}: unreadable PLY ({type(exc).__name__}: {exc})") from exc
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def find_rgb(scene: Path, im_id: int) -> Optional[Path]:
    for ext in ("jpg", "png", "jpeg", "tif"):
        path = scene / rgb_name(im_id, ext)
        if path.is_file():
            return path
    gray = scene / f"gray/{im_id:06d}.tif"
    return gray if gray.is_file() else None


@dataclass
class _Scene:
    camera: Dict[int, dict]
    gt: Dict[int, list]
    gt_info: Optional[Dict[int, list]]
    record: Optional[dict]


class BopDataset:
    """The images of one split of a BOP dataset as a ``factory.train.dataset.FrameSource``.

    Frames are rebuilt from the files: rgb, depth (z, metres), amodal and visible masks as bit
    planes (instance k = gt index k - 1 of the image), canonical xyz from ``xyz/`` where the
    dataset has it (zeros otherwise), K and T_w2c (identity when scene_camera has no
    cam_R_w2c). With ``models/variants.json`` (a poseforge export), an instance of a variant
    obj_id reports its base obj_id and variant id, and ``objects`` holds the base objects; other
    datasets have each obj_id as its own rigid model (variant -1).

    Index order: scenes by id, images by id. Picklable; JSON is read lazily per process.
    """

    def __init__(self, root: Path, split: str = DEFAULT_SPLIT, scene_ids: Optional[Sequence[int]] = None):
        self.root, self.split = Path(root), split
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise FileNotFoundError(f"{self.split_dir}: no such split folder in the BOP dataset {self.root}")
        if scene_ids is None:
            scene_ids = sorted(int(p.name) for p in self.split_dir.iterdir()
                               if p.is_dir() and SCENE_RE.match(p.name) and (p / "scene_gt.json").is_file())
        self.scene_ids = list(scene_ids)
        self._scenes: Dict[int, _Scene] = {}
        self.index: List[Tuple[int, int]] = []
        for scene_id in self.scene_ids:
            self.index += [(scene_id, im_id) for im_id in sorted(self._scene(scene_id).gt)]
        _, self.variants, self.normalisation = read_models_tables(self.root)
        self._objects = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_scenes"] = {}
        return state

    def __len__(self) -> int:
        return len(self.index)

    def __repr__(self) -> str:
        return f"BopDataset({str(self.root)!r}, split={self.split!r}: {len(self.scene_ids)} scenes, {len(self)} images)"

    def scene_path(self, scene_id: int) -> Path:
        return scene_dir(self.root, self.split, scene_id)

    def _scene(self, scene_id: int) -> _Scene:
        if scene_id not in self._scenes:
            folder = self.scene_path(scene_id)
            gt = int_keys(read_json(folder / "scene_gt.json"), str(folder / "scene_gt.json"))
            camera = int_keys(read_json(folder / "scene_camera.json"), str(folder / "scene_camera.json"))
            info_path = folder / "scene_gt_info.json"
            info = int_keys(read_json(info_path), str(info_path)) if info_path.is_file() else None
            record = read_json(folder / EXPORT_RECORD) if (folder / EXPORT_RECORD).is_file() else None
            self._scenes[scene_id] = _Scene(camera, gt, info, record)
        return self._scenes[scene_id]

    def _locate(self, index: int) -> Tuple[int, int, _Scene]:
        if not 0 <= index < len(self.index):
            raise IndexError(f"{self.split_dir} has {len(self.index)} images, asked for {index}")
        scene_id, im_id = self.index[index]
        return scene_id, im_id, self._scene(scene_id)

    def base_of(self, bop_id: int) -> Tuple[int, int]:
        """(base obj_id, variant_id) of a BOP obj_id (itself and -1 without variants.json)."""
        entry = self.variants.get(int(bop_id))
        if entry is None:
            return int(bop_id), -1
        return int(entry["base_obj_id"]), int(entry["variant_id"])

    def scene_key(self, index: int):
        """(scene_id, scene index within the shard) for a poseforge export, else the scene id."""
        scene_id, im_id, scene = self._locate(index)
        if scene.record and "scene_index" in scene.record and im_id < len(scene.record["scene_index"]):
            return (scene_id, int(scene.record["scene_index"][im_id]))
        return scene_id

    def image_id(self, index: int) -> Tuple[int, int]:
        """(scene_id, im_id) of frame ``index``."""
        return self.index[index]

    def _gt_info(self, scene_id: int, im_id: int, scene: _Scene) -> list:
        if scene.gt_info is not None and im_id in scene.gt_info:
            return scene.gt_info[im_id]
        folder = self.scene_path(scene_id)
        out = []
        for gt_id in range(len(scene.gt[im_id])):
            full = read_image_file(folder / mask_name("mask", im_id, gt_id)) > 0
            seen = read_image_file(folder / mask_name("mask_visib", im_id, gt_id)) > 0
            out.append({"bbox_obj": list(bbox_from_mask(full)), "bbox_visib": list(bbox_from_mask(seen)),
                        "px_count_all": int(full.sum()), "px_count_valid": int(full.sum()),
                        "px_count_visib": int(seen.sum()),
                        "visib_fract": float(seen.sum()) / float(full.sum()) if full.any() else 0.0})
        return out

    def instances(self, index: int) -> List[InstanceGT]:
        """The GT of image ``index`` from the JSON files (instance_id = gt index + 1, is_target True)."""
        scene_id, im_id, scene = self._locate(index)
        gts = scene.gt[im_id]
        if len(gts) > MAX_INSTANCES:
            raise ValueError(f"{self.scene_path(scene_id)}: image {im_id} has {len(gts)} gts, more than the "
                             f"{MAX_INSTANCES} a Frame holds")
        infos = self._gt_info(scene_id, im_id, scene)
        out = []
        for gt_id, (gt, info) in enumerate(zip(gts, infos)):
            T = np.eye(4)
            T[:3, :3] = np.asarray(gt["cam_R_m2c"], np.float64).reshape(3, 3)
            T[:3, 3] = np.asarray(gt["cam_t_m2c"], np.float64).reshape(3) / 1000.0
            base, variant = self.base_of(gt["obj_id"])
            out.append(InstanceGT(instance_id=gt_id + 1, obj_id=base, variant_id=variant, is_target=True, T_m2c=T,
                                  bbox_obj=tuple(int(v) for v in info["bbox_obj"]),
                                  bbox_visib=tuple(int(v) for v in info["bbox_visib"]),
                                  px_count_all=int(info["px_count_all"]), px_count_valid=int(info["px_count_valid"]),
                                  px_count_visib=int(info["px_count_visib"]), visib_fract=float(info["visib_fract"])))
        return out

    def camera(self, index: int) -> Tuple[np.ndarray, np.ndarray, float]:
        """(K (3, 3), T_w2c (4, 4) metres, depth_scale mm per unit) of image ``index``."""
        _, im_id, scene = self._locate(index)
        cam = scene.camera[im_id]
        K = np.asarray(cam["cam_K"], np.float64).reshape(3, 3)
        T = np.eye(4)
        if "cam_R_w2c" in cam and "cam_t_w2c" in cam:
            T[:3, :3] = np.asarray(cam["cam_R_w2c"], np.float64).reshape(3, 3)
            T[:3, 3] = np.asarray(cam["cam_t_w2c"], np.float64).reshape(3) / 1000.0
        return K, T, float(cam.get("depth_scale", 1.0))

    def frame(self, index: int) -> Frame:
        """Image ``index`` as a ``Frame``: each channel of ``schema.BOP_CHANNELS`` from its files
        (zeros where the dataset has none), the instance map from the coded files' owned pixels
        (else the visible masks, first gt first), K and T_w2c from scene_camera.json."""
        scene_id, im_id, scene = self._locate(index)
        folder = self.scene_path(scene_id)
        K, T_w2c, depth_scale = self.camera(index)
        fields = {}
        for channel in schema.BOP_CHANNELS:
            if channel.bop.per == "image":
                fields[channel.field] = self._image(channel, folder, im_id, depth_scale)
        height, width = next(v for v in fields.values() if v is not None).shape[:2]
        fields = {k: np.zeros((height, width), np.float32) if v is None else v for k, v in fields.items()}
        gts = self.instances(index)
        instance = np.zeros((height, width), np.uint16)
        for channel in schema.BOP_CHANNELS:
            if channel.bop.content == "mask":
                bits = fields[channel.field] = np.zeros((height, width), np.uint64)
                for gt_id, g in enumerate(gts):
                    set_bit_plane(bits, g.instance_id, read_image_file(folder / bop_file_name(channel, im_id, gt_id)) > 0)
            elif channel.bop.content == "coded":
                values = fields[channel.field] = np.zeros((height, width, channel.bop.channels), np.float32)
                for gt_id, g in enumerate(gts):
                    decoded = self._coded(channel, folder, im_id, gt_id, g)
                    if decoded is not None:
                        window = gt_window(g)
                        values[window][decoded[1]] = decoded[0][decoded[1]]
                        instance[window][decoded[1]] = g.instance_id
        if not instance.any():  # no coded files say which surface is seen: the first gt whose visible mask holds it
            visible = next(c for c in schema.BOP_CHANNELS if c.check == "mask_visib")
            for g in gts:
                instance[bit_plane(fields[visible.field], g.instance_id) & (instance == 0)] = g.instance_id
        return Frame(**fields, instance=instance, K=K, T_w2c=T_w2c, instances=gts)

    def _image(self, channel: schema.Channel, folder: Path, im_id: int, depth_scale: float) -> np.ndarray:
        """A per-image channel from its file: rgb as (H, W, 3) uint8, depth as float32 metres (zeros if absent)."""
        if channel.bop.content == "rgb":
            path = find_rgb(folder, im_id)
            if path is None:
                raise FileNotFoundError(f"{folder / rgb_name(im_id, 'jpg')}: no rgb image (jpg or png) for image {im_id}")
            rgb = read_image_file(path)
            if rgb.ndim == 2:
                rgb = np.repeat(rgb[..., None], 3, axis=2)
            rgb = rgb[..., :3]
            if rgb.dtype != np.uint8:
                rgb = (rgb.astype(np.float64) * (255.0 / max(float(rgb.max()), 1.0))).astype(np.uint8)
            return rgb
        path = folder / bop_file_name(channel, im_id)
        if not path.is_file():
            return None
        return (read_image_file(path).astype(np.float64) * (depth_scale / 1000.0)).astype(np.float32)

    def _coded(self, channel: schema.Channel, folder: Path, im_id: int, gt_id: int, gt: InstanceGT):
        """(values (h, w, c), has (h, w)) of a gt's coded file over its bbox_visib, or None when the
        dataset has no such file (or no normalisation for it)."""
        path = folder / bop_file_name(channel, im_id, gt_id)
        x, y, w, h = gt.bbox_visib
        if w < 0 or not path.is_file():
            return None
        coded = read_image_file(path)
        if coded.shape[:2] != (h + 1, w + 1) or coded.ndim != 3:
            raise ValueError(f"{path}: shape {coded.shape}, expected ({h + 1}, {w + 1}, {channel.bop.channels}) "
                             f"(bbox_visib)")
        return channel.from_bop(coded, gt_context(None, self.normalisation, gt.obj_id))

    @property
    def objects(self) -> Dict[int, Any]:
        """obj_id -> ``factory.train.dataset.ObjectEntry`` (base objects of a poseforge export; every
        obj_id of models_info otherwise). Points: up to 2000 model vertices, metres."""
        if self._objects is None:
            self._objects = load_objects(self.root, self.variants)
        return self._objects


def load_objects(root: Path, variants: Mapping[int, dict], max_points: int = 2000) -> Dict[int, Any]:
    """``ObjectEntry`` per object of ``root/models`` (base objects only when ``variants`` maps ids)."""
    from factory.train.dataset import ObjectEntry  # imports torch: only when a trainer asks for the objects

    path = Path(root) / MODELS_INFO
    infos = int_keys(read_json(path), str(path))
    out = {}
    for bop_id, info in sorted(infos.items()):
        if bop_id in variants and int(variants[bop_id]["variant_id"]) >= 0:
            continue
        vertices, _ = read_ply_mesh(Path(root) / MODELS_DIR / f"obj_{bop_id:06d}.ply")
        step = max(1, len(vertices) // max_points)
        try:
            lo = np.array([info["min_x"], info["min_y"], info["min_z"]], np.float64) / 1000.0
            size = np.array([info["size_x"], info["size_y"], info["size_z"]], np.float64) / 1000.0
            discrete = np.array([np.asarray(s, np.float64).reshape(4, 4) for s in info.get("symmetries_discrete", [])])
            discrete = discrete.reshape(-1, 4, 4)
            discrete[:, :3, 3] /= 1000.0
            continuous = tuple({"axis": np.asarray(s["axis"], np.float64),
                                "offset": np.asarray(s.get("offset", [0, 0, 0]), np.float64) / 1000.0}
                               for s in info.get("symmetries_continuous", []))
            dia = float(info["diameter"]) / 1000.0
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(f"{path}: entry {bop_id} is malformed ({type(exc).__name__}: {exc})") from None
        name = str(variants.get(bop_id, {}).get("name", f"obj_{bop_id:06d}"))
        out[bop_id] = ObjectEntry(obj_id=bop_id, bbox_min=lo, bbox_size=size, diameter=dia,
                                  points=vertices[::step] / 1000.0, symmetries_discrete=discrete,
                                  symmetries_continuous=continuous, name=name)
    return out


def open_bop(path, split: str = DEFAULT_SPLIT) -> BopDataset:
    """The frames of a BOP dataset folder (``DATASET`` + ``split``), a split folder
    (``DATASET/train_pbr``) or one scene folder (``DATASET/train_pbr/000003``)."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such BOP folder")
    if (path / "scene_gt.json").is_file():
        if not SCENE_RE.match(path.name):
            raise ValueError(f"{path}: a BOP scene folder is named by a 6-digit scene id")
        return BopDataset(path.parent.parent, path.parent.name, scene_ids=[int(path.name)])
    if not (path / split).is_dir() and any(path.glob("[0-9][0-9][0-9][0-9][0-9][0-9]/scene_gt.json")):
        return BopDataset(path.parent, path.name)
    return BopDataset(path, split)


# ---------------------------------------------------------------------------------------------
# Checker

@dataclass(frozen=True)
class CheckLimits:
    """Tolerances of the geometry checks (pixels, mm, fractions)."""

    point_tolerance_px: float = 1.5  # a projected model point this close to a mask pixel is inside
    points_outside: float = 0.01  # fraction of in-image model points allowed beyond the tolerance
    silhouette_mismatch: float = 0.02  # (extra + missing pixels beyond a 1-px band) / mask area
    depth_median_mm: float = 1.0  # median |depth - model surface| at visible pixels
    xyz_median_mm: float = 0.5  # median |decoded xyz - canonical coordinates of the surface seen|
    visib_hit_fraction: float = 0.95  # visible pixels whose ray must hit the model
    min_pixels: int = 20  # geometry checks skip gts with fewer visible pixels
    visib_fract_abs: float = 1e-6
    model_mm: float = 0.01  # models_info min/size/diameter against the PLY's vertices


@dataclass(frozen=True)
class Violation:
    """One failed check. ``where``: 'scene 000001 image 000004 gt 2', 'models', 'dataset', ...;
    ``path``: the file concerned, relative to the dataset root."""

    where: str
    path: str
    check: str
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.path}: [{self.check}] {self.message}"


@dataclass
class CheckReport:
    root: str
    split: str
    n_scenes: int = 0
    n_images: int = 0
    n_gts: int = 0
    n_geometry: int = 0
    violations: List[Violation] = field(default_factory=list)
    truncated: bool = False

    @property
    def ok(self) -> bool:
        return not self.violations

    def summary(self) -> str:
        head = (f"{self.root} [{self.split}]: {self.n_scenes} scenes, {self.n_images} images, {self.n_gts} gts "
                f"({self.n_geometry} checked against their models)")
        if self.ok:
            return head + ": OK"
        by_check: Dict[str, int] = {}
        for v in self.violations:
            by_check[v.check] = by_check.get(v.check, 0) + 1
        counts = ", ".join(f"{k} {n}" for k, n in sorted(by_check.items()))
        more = " (stopped at the limit)" if self.truncated else ""
        return head + f": {len(self.violations)} violations{more} ({counts})"


class _Stop(Exception):
    pass


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)


def _numbers(v, n: int) -> bool:
    return isinstance(v, list) and len(v) == n and all(_is_num(x) for x in v)


def _ints(v, n: int) -> bool:
    return isinstance(v, list) and len(v) == n and all(_is_int(x) for x in v)


class _Checker:
    def __init__(self, root: Path, split: str, limits: CheckLimits, geometry: bool, every: int, max_violations: int,
                 progress=None):
        self.root, self.split, self.limits, self.progress = root, split, limits, progress
        self.geometry, self.every, self.max_violations = geometry, every, max_violations
        self.report = CheckReport(str(root), split)
        self.models: Dict[int, Tuple[np.ndarray, Any]] = {}  # bop id -> (points mm, RayScene) or absent
        self.meshes: Dict[int, Tuple[np.ndarray, np.ndarray]] = {}  # bop id -> (vertices mm, faces)
        self.model_ids: set = set()
        self.bases: Dict[int, int] = {}  # bop id -> base obj id (variants.json)
        self.normalisation: Dict[int, dict] = {}

    def fail(self, where: str, path, check: str, message: str) -> None:
        rel = str(path.relative_to(self.root)) if isinstance(path, Path) and path.is_relative_to(self.root) else str(path)
        self.report.violations.append(Violation(where, rel, check, message))
        if len(self.report.violations) >= self.max_violations:
            self.report.truncated = True
            raise _Stop()

    # -- dataset level ------------------------------------------------------------------------
    def run(self) -> CheckReport:
        try:
            if not self.root.is_dir():
                self.fail("dataset", self.root, "layout", "no such folder")
                return self.report
            self.check_camera()
            self.check_models()
            self.check_split()
        except _Stop:
            pass
        return self.report

    def load_json(self, where: str, path: Path, check: str = "layout"):
        if not path.is_file():
            self.fail(where, path, check, "missing")
            return None
        try:
            return json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            self.fail(where, path, "json", f"invalid JSON ({exc})")
            return None

    def check_camera(self) -> None:
        path = self.root / "camera.json"
        cam = self.load_json("dataset", path)
        if cam is None:
            return
        if not isinstance(cam, dict):
            self.fail("dataset", path, "json", "expected an object")
            return
        for key in ("fx", "fy", "cx", "cy"):
            if not _is_num(cam.get(key)):
                self.fail("dataset", path, "json", f"'{key}' must be a number, got {cam.get(key)!r}")
        for key in ("width", "height"):
            if not (_is_int(cam.get(key)) and cam.get(key) > 0):
                self.fail("dataset", path, "json", f"'{key}' must be a positive integer, got {cam.get(key)!r}")
        if "depth_scale" in cam and not (_is_num(cam["depth_scale"]) and cam["depth_scale"] > 0):
            self.fail("dataset", path, "json", f"'depth_scale' must be a positive number, got {cam['depth_scale']!r}")

    def check_models(self) -> None:
        path = self.root / MODELS_INFO
        infos = self.load_json("models", path)
        if not isinstance(infos, dict):
            if infos is not None:
                self.fail("models", path, "json", "expected an object keyed by obj_id")
            return
        keys = ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z")
        for key, info in sorted(infos.items(), key=lambda kv: (len(kv[0]), kv[0])):
            if not key.isdigit():
                self.fail("models", path, "json", f"key {key!r} is not an obj_id")
                continue
            obj_id = int(key)
            where = f"model {obj_id}"
            bad = [k for k in keys if not _is_num(info.get(k))] if isinstance(info, dict) else list(keys)
            if bad:
                self.fail(where, path, "json", f"missing or non-numeric {list(bad)}")
                continue
            for sym in info.get("symmetries_discrete", []):
                if not _numbers(sym, 16):
                    self.fail(where, path, "json", "symmetries_discrete entries must be 16 numbers (a 4x4 matrix, mm)")
                    break
            for sym in info.get("symmetries_continuous", []):
                if not (isinstance(sym, dict) and _numbers(sym.get("axis"), 3) and _numbers(sym.get("offset"), 3)):
                    self.fail(where, path, "json", "symmetries_continuous entries need 'axis' and 'offset' (3 numbers)")
                    break
            ply = self.root / MODELS_DIR / f"obj_{obj_id:06d}.ply"
            if not ply.is_file():
                self.fail(where, ply, "layout", "missing (listed in models_info.json)")
                continue
            self.model_ids.add(obj_id)
            n_faces = self.check_ply_header(where, ply)
            if n_faces is None:
                continue
            try:
                vertices, faces = read_ply_mesh(ply)
            except ValueError as exc:
                self.fail(where, ply, "model", str(exc))
                continue
            if len(faces) != n_faces:
                self.fail(where, ply, "model", f"{n_faces} faces in the header but {len(faces)} triangles: "
                                               f"faces must be triangles")
                continue
            lo, hi = vertices.min(axis=0), vertices.max(axis=0)
            tol = self.limits.model_mm
            stated_lo = np.array([info["min_x"], info["min_y"], info["min_z"]], float)
            stated_size = np.array([info["size_x"], info["size_y"], info["size_z"]], float)
            if np.abs(stated_lo - lo).max() > tol or np.abs(stated_size - (hi - lo)).max() > tol:
                self.fail(where, path, "model",
                          f"min/size {stated_lo.round(3).tolist()}/{stated_size.round(3).tolist()} disagree with the "
                          f"PLY's vertices {lo.round(3).tolist()}/{(hi - lo).round(3).tolist()}")
            dia = diameter(vertices)
            if abs(float(info["diameter"]) - dia) > max(tol, 1e-4 * dia):
                self.fail(where, path, "model", f"diameter {info['diameter']:.3f} mm, the PLY's vertices give {dia:.3f} mm")
            if self.geometry:
                step = max(1, len(vertices) // 4000)
                self.models[obj_id] = (vertices[::step], RayScene([(vertices, faces)]))
                self.meshes[obj_id] = (vertices, faces)
        self.check_variants()

    def check_ply_header(self, where: str, ply: Path) -> Optional[int]:
        """Check the header's type names and properties; returns its face count (None: unusable)."""
        try:
            lines, _ = ply_header(ply)
        except ValueError as exc:
            self.fail(where, ply, "model", str(exc))
            return None
        props: Dict[str, List[str]] = {}
        counts: Dict[str, int] = {}
        element, ok = None, True
        for line in lines:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "element" and len(parts) == 3:
                element = parts[1]
                props[element], counts[element] = [], int(parts[2]) if parts[2].isdigit() else -1
            elif parts[0] == "property" and element:
                types = parts[2:-1] if parts[1] == "list" else [parts[1]]
                bad = [t for t in types if t not in PLY_CLASSIC_TYPES]
                if bad:
                    self.fail(where, ply, "model", f"property '{parts[-1]}' uses type name(s) {bad}; bop_toolkit's "
                                                   f"loader reads only {sorted(PLY_CLASSIC_TYPES)}")
                    ok = False
                props[element].append(parts[-1])
            elif parts[0] == "comment" and len(parts) >= 3 and parts[1] == "TextureFile":
                if not (ply.parent / parts[2]).is_file():
                    self.fail(where, ply, "model", f"texture '{parts[2]}' named in the header does not exist")
        missing = [n for n in ("x", "y", "z", "nx", "ny", "nz") if n not in props.get("vertex", [])]
        if missing:
            self.fail(where, ply, "model", f"vertex properties {missing} missing (BOP models carry x y z nx ny nz)")
        if "face" not in props:
            self.fail(where, ply, "model", "no face element (BOP models are triangle meshes)")
            return None
        return counts["face"] if ok and not missing else None

    def check_variants(self) -> None:
        path = self.root / VARIANTS_JSON
        if not path.is_file():
            return
        variants = self.load_json("models", path)
        if not isinstance(variants, dict):
            return
        norm_path = self.root / XYZ_NORMALISATION
        norm = self.load_json("models", norm_path) if norm_path.is_file() else None
        if isinstance(norm, dict):
            self.normalisation = {int(k): v for k, v in norm.items() if k.isdigit() and isinstance(v, dict)
                                  and _numbers(v.get("min"), 3) and _numbers(v.get("size"), 3)}
        for key, entry in variants.items():
            where = f"model {key}"
            if not (isinstance(entry, dict) and _is_int(entry.get("base_obj_id")) and _is_int(entry.get("variant_id"))):
                self.fail(where, path, "json", "entries need integer 'base_obj_id' and 'variant_id'")
                continue
            if not key.isdigit() or int(key) not in self.model_ids:
                self.fail(where, path, "layout", "not a model of models_info.json")
                continue
            if bop_obj_id(entry["base_obj_id"], entry["variant_id"]) != int(key):
                self.fail(where, path, "json", f"id {key} does not match (base {entry['base_obj_id']}, variant "
                                               f"{entry['variant_id']}) under the 1000 * base + variant + 1 scheme")
            if entry["base_obj_id"] not in self.model_ids:
                self.fail(where, path, "layout", f"base object {entry['base_obj_id']} has no model")
            else:
                self.bases[int(key)] = int(entry["base_obj_id"])
            if norm is not None and str(entry["base_obj_id"]) not in norm:
                self.fail(where, norm_path, "json", f"no normalisation for base object {entry['base_obj_id']}")

    # -- scenes -------------------------------------------------------------------------------
    def check_split(self) -> None:
        split_dir = self.root / self.split
        if not split_dir.is_dir():
            self.fail("dataset", split_dir, "layout", f"no split folder '{self.split}'")
            return
        entries = [e for e in sorted(split_dir.iterdir()) if not e.name.startswith(".")]
        for done, entry in enumerate(entries, start=1):
            if not (entry.is_dir() and SCENE_RE.match(entry.name)):
                self.fail("dataset", entry, "layout", "unexpected entry in the split folder (scene folders are named "
                                                      "by 6-digit scene ids)")
            else:
                self.check_scene(int(entry.name), entry)
            if self.progress is not None:
                self.progress(done, len(entries))

    def check_scene(self, scene_id: int, folder: Path) -> None:
        where = f"scene {scene_id:06d}"
        self.report.n_scenes += 1
        tables = {}
        for name in SCENE_FILES:
            content = self.load_json(where, folder / name)
            if content is not None and not isinstance(content, dict):
                self.fail(where, folder / name, "json", "expected an object keyed by image id")
                content = None
            tables[name] = content
        camera, gts, infos = (tables[n] for n in SCENE_FILES)
        if camera is None or gts is None:
            return
        for name, table in tables.items():
            if table is not None:
                bad = [k for k in table if not k.isdigit()]
                if bad:
                    self.fail(where, folder / name, "json", f"keys {bad[:5]} are not image ids")
        if set(camera) != set(gts):
            self.fail(where, folder / "scene_gt.json", "json",
                      f"image ids differ from scene_camera.json's (only in one of them: "
                      f"{sorted(set(camera) ^ set(gts), key=lambda k: (len(k), k))[:10]})")
        if infos is not None and set(infos) != set(gts):
            self.fail(where, folder / "scene_gt_info.json", "json", "image ids differ from scene_gt.json's")
        expected = {c.bop.folder: set() for c in schema.BOP_CHANNELS}
        im_ids = sorted(int(k) for k in gts if k.isdigit())
        for n, im_id in enumerate(im_ids):
            key = str(im_id)
            n_gt = len(gts[key]) if isinstance(gts[key], list) else 0
            for channel in schema.BOP_CHANNELS:
                names = expected[channel.bop.folder]
                if channel.bop.content == "rgb":
                    rgb = find_rgb(folder, im_id)
                    names.add(rgb.name if rgb else "")
                elif channel.bop.per == "image":
                    names.add(Path(bop_file_name(channel, im_id)).name)
                else:
                    names.update(Path(bop_file_name(channel, im_id, gt_id)).name for gt_id in range(n_gt))
            if n % self.every == 0 and key in camera:
                self.check_image(scene_id, im_id, folder, camera[key], gts[key],
                                 infos.get(key) if isinstance(infos, dict) else None)
        for sub, names in expected.items():
            sub_dir = folder / sub
            if not sub_dir.is_dir():
                continue
            for path in sorted(sub_dir.iterdir()):
                if path.name not in names and not path.name.startswith("."):
                    self.fail(where, path, "layout", f"unexpected file (no such image or gt in scene_gt.json)")

    def check_image(self, scene_id: int, im_id: int, folder: Path, cam, gts, infos) -> None:
        where = f"scene {scene_id:06d} image {im_id:06d}"
        self.report.n_images += 1
        cam_path, gt_path, info_path = (folder / n for n in SCENE_FILES)
        if not isinstance(cam, dict) or not _numbers(cam.get("cam_K"), 9):
            self.fail(where, cam_path, "json", "'cam_K' must be 9 numbers (row-major 3x3)")
            return
        K = np.asarray(cam["cam_K"], np.float64).reshape(3, 3)
        if np.abs(K[2] - [0, 0, 1]).max() > 1e-9 or K[0, 1] != 0 or K[1, 0] != 0:
            self.fail(where, cam_path, "json", f"cam_K {cam['cam_K']} is not a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1]")
        depth_scale = cam.get("depth_scale", 1.0)
        if not (_is_num(depth_scale) and depth_scale > 0):
            self.fail(where, cam_path, "json", f"'depth_scale' must be a positive number, got {depth_scale!r}")
            depth_scale = 1.0
        if ("cam_R_w2c" in cam) != ("cam_t_w2c" in cam):
            self.fail(where, cam_path, "json", "cam_R_w2c and cam_t_w2c come together")
        if "cam_R_w2c" in cam:
            if not _numbers(cam["cam_R_w2c"], 9) or not _numbers(cam.get("cam_t_w2c"), 3):
                self.fail(where, cam_path, "json", "cam_R_w2c must be 9 numbers and cam_t_w2c 3 (mm)")
            elif rotation_err(cam["cam_R_w2c"]) > 1e-5:
                self.fail(where, cam_path, "json", "cam_R_w2c is not a rotation matrix")
        if not isinstance(gts, list):
            self.fail(where, gt_path, "json", "the entry of an image must be a list of gts")
            return
        if infos is not None and (not isinstance(infos, list) or len(infos) != len(gts)):
            self.fail(where, info_path, "json", f"{len(infos) if isinstance(infos, list) else 'no'} entries for "
                                                f"{len(gts)} gts in scene_gt.json")
            infos = None
        images, shape = {}, None
        for channel in schema.BOP_CHANNELS:
            if channel.bop.per == "image":
                images[channel.check], shape = self.check_image_file(where, channel, folder, im_id, shape)
        depth = images.get("depth")
        for gt_id, gt in enumerate(gts):
            self.report.n_gts += 1
            self.check_gt(scene_id, im_id, gt_id, folder, K, float(depth_scale), gt,
                          infos[gt_id] if infos is not None else None, depth, shape)

    def check_image_file(self, where: str, channel: schema.Channel, folder: Path, im_id: int, shape):
        """A per-image file of ``channel``: (its pixels or None, the image size known so far)."""
        if channel.bop.content == "rgb":
            path = find_rgb(folder, im_id)
            if path is None:
                self.fail(where, folder / rgb_name(im_id, "jpg"), "layout", "missing (no rgb/ jpg or png for this image)")
                return None, shape
        else:
            path = folder / bop_file_name(channel, im_id)
            if not path.is_file():
                self.fail(where, path, "layout", "missing")
                return None, shape
        pixels = self.image(where, path)
        if pixels is None:
            return None, shape
        return getattr(self, CHECKS[channel.check])(where, path, pixels, shape)

    def image_pixels(self, where: str, path: Path, rgb: np.ndarray, shape):
        """A colour image: readable (its size is the image's)."""
        return rgb, rgb.shape[:2] if shape is None else shape

    def depth_pixels(self, where: str, path: Path, depth: np.ndarray, shape):
        """A depth image: single-channel uint16 of the image's size."""
        if depth.dtype != np.uint16 or depth.ndim != 2:
            self.fail(where, path, "depth", f"must be a single-channel uint16 PNG, got {depth.dtype} "
                                            f"with shape {depth.shape}")
            return None, shape
        if shape is not None and depth.shape != shape:
            self.fail(where, path, "depth", f"size {depth.shape[::-1]} differs from the rgb's {shape[::-1]}")
            return None, shape
        return depth, depth.shape if shape is None else shape

    def image(self, where: str, path: Path) -> Optional[np.ndarray]:
        try:
            return decode_image(path.read_bytes(), str(path))
        except ValueError:
            self.fail(where, path, "layout", "not a readable image")
            return None

    def load_mask(self, where: str, path: Path, shape) -> Optional[np.ndarray]:
        if not path.is_file():
            self.fail(where, path, "layout", "missing")
            return None
        mask = self.image(where, path)
        if mask is None:
            return None
        if mask.dtype != np.uint8 or mask.ndim != 2:
            self.fail(where, path, "mask", f"must be a single-channel 8-bit PNG, got {mask.dtype} with shape {mask.shape}")
            return None
        if shape is not None and mask.shape != shape:
            self.fail(where, path, "mask", f"size {mask.shape[::-1]} differs from the image's {shape[::-1]}")
            return None
        values = np.unique(mask)
        if not set(values.tolist()) <= {0, 255}:
            self.fail(where, path, "mask", f"values must be 0/255, found {values[:6].tolist()}")
        return mask > 0

    def check_gt(self, scene_id, im_id, gt_id, folder, K, depth_scale, gt, info, depth, shape) -> None:
        where = f"scene {scene_id:06d} image {im_id:06d} gt {gt_id}"
        gt_path, info_path = folder / "scene_gt.json", folder / "scene_gt_info.json"
        pose_ok = isinstance(gt, dict) and _is_int(gt.get("obj_id")) and _numbers(gt.get("cam_R_m2c"), 9) \
            and _numbers(gt.get("cam_t_m2c"), 3)
        if not pose_ok:
            self.fail(where, gt_path, "json", "needs an integer 'obj_id', 'cam_R_m2c' (9 numbers) and 'cam_t_m2c' (3, mm)")
        elif rotation_err(gt["cam_R_m2c"]) > 1e-5:
            self.fail(where, gt_path, "json", "cam_R_m2c is not a rotation matrix")
            pose_ok = False
        if pose_ok and self.model_ids and gt["obj_id"] not in self.model_ids:
            self.fail(where, gt_path, "json", f"obj_id {gt['obj_id']} has no model in models_info.json")
        planes = {c.check: self.load_mask(where, folder / bop_file_name(c, im_id, gt_id), shape)
                  for c in schema.BOP_CHANNELS if c.bop.content == "mask"}
        full, seen = planes["mask"], planes["mask_visib"]
        if shape is None and full is not None:
            shape = full.shape
        if info is not None:
            self.check_info(where, info_path, folder, im_id, gt_id, info, full, seen, depth, shape)
        coded = {}
        for channel in schema.BOP_CHANNELS:
            if channel.bop.content == "coded":
                path = folder / bop_file_name(channel, im_id, gt_id)
                coded[channel.name] = path, self.check_coded(where, channel, path, info, seen)
        if not (self.geometry and pose_ok and full is not None and seen is not None and gt["obj_id"] in self.models):
            return
        if seen.sum() < self.limits.min_pixels:
            return
        self.report.n_geometry += 1
        points, scene = self.models[gt["obj_id"]]
        R = np.asarray(gt["cam_R_m2c"], np.float64).reshape(3, 3)
        t = np.asarray(gt["cam_t_m2c"], np.float64)
        lim = self.limits
        inside = bop_checks.points_in_mask(points, R, t, K, full, lim.point_tolerance_px)
        if inside.fraction_outside > lim.points_outside:
            self.fail(where, gt_path, "geometry",
                      f"{inside.n_outside} of {inside.n_in_image} model points of obj {gt['obj_id']} project more than "
                      f"{lim.point_tolerance_px} px outside {mask_name('mask', im_id, gt_id)} (up to "
                      f"{inside.worst_px:.1f} px): pose, mask or model disagree")
        height, width = shape
        uv, z = bop_checks.project(points, R, t, K)
        front = (z > 0) & np.isfinite(uv).all(axis=1)
        box = bop_checks.bbox_from_mask(full)
        if front.any():
            lo, hi = np.floor(uv[front].min(axis=0)), np.ceil(uv[front].max(axis=0))
            box = _union(box, (int(lo[0]), int(lo[1]), int(hi[0] - lo[0]), int(hi[1] - lo[1])))
        box = bop_checks.clip_bbox(_expand(box, 3), width, height)
        rendered = bop_checks.silhouette(scene, K, R, t, box, shape)
        agree = bop_checks.silhouette_agreement(rendered, full)
        if agree.fraction > lim.silhouette_mismatch:
            self.fail(where, gt_path, "geometry",
                      f"the model of obj {gt['obj_id']} rendered at this pose differs from "
                      f"{mask_name('mask', im_id, gt_id)} beyond a 1-px band: {agree.extra} extra, {agree.missing} "
                      f"missing pixels of {agree.area} ({100 * agree.fraction:.1f}%)")
        for channel in schema.BOP_CHANNELS:
            path, values = coded.get(channel.name, (None, None))
            if values is not None:
                getattr(self, CHECKS[channel.check])(where, channel, path, values, gt["obj_id"], info["bbox_visib"],
                                                     K, R, t)
        if depth is None:
            return
        result = bop_checks.depth_agreement(scene, K, R, t, seen, depth.astype(np.float64) * depth_scale)
        if result.n_hits < lim.visib_hit_fraction * result.n_pixels:
            self.fail(where, gt_path, "geometry",
                      f"only {result.n_hits} of {result.n_pixels} pixels of {mask_name('mask_visib', im_id, gt_id)} "
                      f"see the model of obj {gt['obj_id']} at this pose")
        if result.n_compared and result.median_abs_mm > lim.depth_median_mm:
            hint = result.units_hint(depth_scale)
            self.fail(where, folder / depth_name(im_id), "depth",
                      f"median |depth - model surface| {result.median_abs_mm:.2f} mm at the {result.n_compared} visible "
                      f"pixels of gt {gt_id} (limit {lim.depth_median_mm} mm); depth x depth_scale is "
                      f"{result.ratio:.3f} x the model's depth" + (f": wrong units? {hint}" if hint else ""))

    def xyz_geometry(self, where, channel, path, coded, obj_id, bbox_visib, K, R, t) -> None:
        """The decoded xyz map against the canonical coordinates the posed model (its own, possibly
        deformed mesh) shows at each pixel: median difference under ``xyz_median_mm``."""
        base = self.bases.get(obj_id)
        if base is None or base not in self.normalisation or base not in self.meshes:
            return
        vertices, faces = self.meshes[obj_id]
        canonical, canonical_faces = self.meshes[base]
        if canonical.shape != vertices.shape or not np.array_equal(canonical_faces, faces):
            self.fail(where, self.root / MODELS_DIR / f"obj_{obj_id:06d}.ply", "model",
                      f"obj {obj_id} is a variant of {base} (variants.json) but its mesh has another topology")
            return
        norm = self.normalisation[base]
        values, has = channel.from_bop(coded, schema.GtContext(None, np.asarray(norm["min"], np.float64),
                                                               np.asarray(norm["size"], np.float64)))
        ys, xs = np.nonzero(has)
        if len(ys) < self.limits.min_pixels:
            return
        x, y = bbox_visib[:2]
        expected = bop_checks.canonical_coordinates(self.models[obj_id][1], canonical, faces, K, R, t, ys + y, xs + x)
        hit = np.isfinite(expected).all(axis=1)
        if hit.sum() < self.limits.visib_hit_fraction * len(ys):
            self.fail(where, path, "xyz", f"only {int(hit.sum())} of {len(ys)} pixels with coordinates see the model of "
                                          f"obj {obj_id} at this pose")
            return
        error = np.linalg.norm(values[ys[hit], xs[hit]].astype(np.float64) * 1000.0 - expected[hit], axis=1)
        if np.median(error) > self.limits.xyz_median_mm:
            self.fail(where, path, "xyz", f"median |xyz - canonical coordinates of the surface seen| {np.median(error):.2f} "
                                          f"mm over {int(hit.sum())} pixels (limit {self.limits.xyz_median_mm} mm)")

    def check_info(self, where, info_path, folder, im_id, gt_id, info, full, seen, depth, shape) -> None:
        if not isinstance(info, dict):
            self.fail(where, info_path, "json", "entry must be an object")
            return
        bad = [k for k in ("bbox_obj", "bbox_visib") if not _ints(info.get(k), 4)]
        bad += [k for k in ("px_count_all", "px_count_valid", "px_count_visib")
                if not (_is_int(info.get(k)) and info.get(k) >= 0)]
        if not (_is_num(info.get("visib_fract")) and 0.0 <= info.get("visib_fract") <= 1.0):
            bad.append("visib_fract")
        if bad:
            self.fail(where, info_path, "json", f"{bad}: bboxes are 4 integers, px_count_* non-negative integers, "
                                                f"visib_fract a number in [0, 1]")
            return
        expected_fract = info["px_count_visib"] / info["px_count_all"] if info["px_count_all"] > 0 else 0.0
        if abs(info["visib_fract"] - expected_fract) > self.limits.visib_fract_abs:
            self.fail(where, info_path, "gt_info", f"visib_fract {info['visib_fract']:.4f} but px_count_visib / "
                                                   f"px_count_all = {info['px_count_visib']} / {info['px_count_all']} "
                                                   f"= {expected_fract:.4f}")
        if full is None or seen is None:
            return
        stats = bop_checks.mask_stats(full, seen, depth if depth is not None else np.ones(full.shape))
        mask_file, visib_file = mask_name("mask", im_id, gt_id), mask_name("mask_visib", im_id, gt_id)
        if stats.px_count_visib != info["px_count_visib"]:
            self.fail(where, folder / visib_file, "gt_info", f"{stats.px_count_visib} pixels, but px_count_visib is "
                                                             f"{info['px_count_visib']}")
        if depth is not None and stats.px_count_valid != info["px_count_valid"]:
            self.fail(where, folder / mask_file, "gt_info", f"{stats.px_count_valid} pixels with depth, but "
                                                            f"px_count_valid is {info['px_count_valid']}")
        if stats.count_mask > info["px_count_all"]:
            self.fail(where, folder / mask_file, "gt_info", f"{stats.count_mask} pixels, more than px_count_all "
                                                            f"{info['px_count_all']}")
        height, width = full.shape
        x, y, w, h = info["bbox_obj"]
        inside = w >= 0 and x >= 0 and y >= 0 and x + w < width and y + h < height
        if inside and stats.count_mask != info["px_count_all"]:
            self.fail(where, folder / mask_file, "gt_info", f"{stats.count_mask} pixels, but px_count_all is "
                                                            f"{info['px_count_all']} with bbox_obj inside the image")
        clipped = bop_checks.clip_bbox(info["bbox_obj"], width, height)
        # A truncated silhouette's in-image part can be narrower than bbox_obj cut to the image
        # (the object may reach a row only outside the image), so then only containment holds.
        mx, my, mw, mh = stats.bbox_mask
        cx, cy, cw, ch = clipped
        contained = mw < 0 or (cw >= 0 and mx >= cx and my >= cy and mx + mw <= cx + cw and my + mh <= cy + ch)
        if (inside and tuple(stats.bbox_mask) != tuple(clipped)) or not contained:
            self.fail(where, folder / mask_file, "gt_info", f"bbox {list(stats.bbox_mask)}, but bbox_obj "
                                                            f"{info['bbox_obj']} cut to the image is {list(clipped)}")
        if tuple(stats.bbox_visib) != tuple(info["bbox_visib"]):
            self.fail(where, folder / visib_file, "gt_info", f"bbox {list(stats.bbox_visib)}, but bbox_visib is "
                                                             f"{info['bbox_visib']}")
        if stats.visib_outside:
            self.fail(where, folder / visib_file, "mask", f"{stats.visib_outside} visible pixels lie outside {mask_file}")

    def check_coded(self, where, channel: schema.Channel, path: Path, info, seen) -> Optional[np.ndarray]:
        """A gt's coded file (xyz/ ...), if there is one: 16-bit with the channel's channels, the size
        of bbox_visib, no value outside mask_visib. Returns its values (None: absent or unusable)."""
        if not path.is_file():
            return None
        coded = self.image(where, path)
        if coded is None:
            return None
        n = channel.bop.channels
        if coded.dtype != np.uint16 or coded.ndim != 3 or coded.shape[2] != n:
            self.fail(where, path, channel.check, f"must be a {n}-channel uint16 PNG, got {coded.dtype} with shape "
                                                  f"{coded.shape}")
            return None
        if info is None or not _ints(info.get("bbox_visib"), 4) or info["bbox_visib"][2] < 0:
            self.fail(where, path, channel.check, f"a {channel.bop.folder}/ map needs the gt's bbox_visib "
                                                  f"(scene_gt_info.json)")
            return None
        x, y, w, h = info["bbox_visib"]
        if coded.shape[:2] != (h + 1, w + 1):
            self.fail(where, path, channel.check, f"size {coded.shape[1]}x{coded.shape[0]}, but bbox_visib "
                                                  f"{info['bbox_visib']} is {w + 1}x{h + 1}")
            return None
        if seen is not None:
            stray = coded.any(axis=-1) & ~seen[y:y + h + 1, x:x + w + 1]
            if stray.any():
                self.fail(where, path, channel.check, f"{int(stray.sum())} pixels hold values outside the gt's "
                                                      f"mask_visib")
                return None
        return coded


# What the checker runs for each channel's ``check`` key (schema.FRAME_CHANNELS): per-image files
# -> a method (where, path, pixels, shape) -> (pixels or None, shape); masks are loaded as 0/255
# masks and checked against gt_info and the model's silhouette; coded files -> a method (where,
# channel, path, coded, obj_id, bbox_visib, K, R, t) comparing them with the posed model.
CHECKS = {"image": "image_pixels", "depth": "depth_pixels", "mask": "load_mask", "mask_visib": "load_mask",
          "xyz": "xyz_geometry"}


def _union(a, b):
    if a[2] < 0:
        return b
    if b[2] < 0:
        return a
    x0, y0 = min(a[0], b[0]), min(a[1], b[1])
    x1, y1 = max(a[0] + a[2], b[0] + b[2]), max(a[1] + a[3], b[1] + b[3])
    return (x0, y0, x1 - x0, y1 - y0)


def _expand(bbox, margin: int):
    x, y, w, h = bbox
    if w < 0:
        return bbox
    return (x - margin, y - margin, w + 2 * margin, h + 2 * margin)


def rotation_err(values) -> float:
    return bop_checks.rotation_error(np.asarray(values, np.float64).reshape(3, 3))


def check_bop(path, split: str = DEFAULT_SPLIT, *, geometry: bool = True, every: int = 1,
              max_violations: int = 1000, limits: CheckLimits = CheckLimits(), progress=None) -> CheckReport:
    """Validate the BOP dataset at ``path`` (its ``split``): layout and names, JSON keys and types,
    masks (0/255, image size), gt_info against the masks, and (``geometry``) each gt's model at its
    pose against its masks and the depth image. ``every``: check every n-th image of a scene;
    ``progress(scenes_done, n_scenes)`` is called after each scene."""
    require(every >= 1, "every", f"must be >= 1, got {every}")
    return _Checker(Path(path), split, limits, geometry, every, max_violations, progress).run()
