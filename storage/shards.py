"""Shards of frames in zarr v3: a writer that commits last, and a reader that sees only commits.

A shard is written by one task: image arrays one frame per chunk as frames stream in, small
per-frame arrays and the per-instance table at the end, then the commit record (frame count,
per-array checksums of the decoded bytes, seed, timings) as a separate object, atomically.
Checksums are over decoded array bytes, so they compare runs independently of compression.
"""
from __future__ import annotations

import time
import zlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import zarr

from factory.frame import Frame, InstanceGT
from storage import schema
from storage.location import Location


class Checksum:
    """CRC-32 of a byte stream plus its length (``crc32:<hex>:<bytes>``): ~10x faster than a
    cryptographic hash on 10 MB frames; it detects accidental differences, not tampering."""

    def __init__(self):
        self.crc, self.size = 0, 0

    def update(self, data: np.ndarray) -> None:
        """Add a C-contiguous array's bytes (read in place, no copy)."""
        self.crc = zlib.crc32(data, self.crc)
        self.size += data.nbytes

    def hexdigest(self) -> str:
        return f"crc32:{self.crc:08x}:{self.size}"


def array_checksum(values: np.ndarray) -> str:
    checksum = Checksum()
    checksum.update(np.ascontiguousarray(values))
    return checksum.hexdigest()


class ShardWriter:
    """Writes one shard; anything already at its path (an earlier, uncommitted attempt) is removed."""

    def __init__(self, location: Location, shard_id: int, n_frames: int, height: int, width: int,
                 attrs: dict[str, Any] | None = None, codec: str = schema.DEFAULT_CODEC,
                 clevel: int = schema.DEFAULT_CLEVEL):
        self.location, self.shard_id, self.n_frames = location, shard_id, n_frames
        self.height, self.width, self.codec, self.clevel = height, width, codec, clevel
        self.path = schema.shard_group(shard_id)
        location.remove(schema.shard_commit(shard_id))
        location.remove(self.path)
        self.group = zarr.open_group(location.zarr_store(self.path), mode="w")
        self.group.attrs.update({"format_version": schema.FORMAT_VERSION, "shard_id": shard_id,
                                 "n_frames": n_frames, "height": height, "width": width,
                                 "depth_scale_mm": schema.DEPTH_SCALE_MM, **(attrs or {})})
        self.images = {}
        self.hashers = {}
        for name, spec in schema.FRAME_ARRAYS.items():
            if spec.per_frame_chunk:
                shape = spec.frame_shape(height, width)
                self.images[name] = self.group.create_array(
                    name, shape=(n_frames, *shape), chunks=(1, *shape), dtype=spec.dtype,
                    compressors=schema.compressor(codec, clevel), fill_value=0, config=schema.WRITE_CONFIG,
                    attributes={"unit": spec.unit})
                self.hashers[name] = Checksum()
        self.small: dict[str, list] = {name: [] for name, spec in schema.FRAME_ARRAYS.items() if not spec.per_frame_chunk}
        self.rows: dict[str, list] = {name: [] for name in schema.INSTANCE_ARRAYS}
        self.count = 0
        self.write_seconds = 0.0

    def add(self, frame: Frame, *, scene_index: int, view_index: int) -> None:
        if self.count >= self.n_frames:
            raise ValueError(f"shard {self.shard_id}: more than the planned {self.n_frames} frames")
        if frame.shape != (self.height, self.width):
            raise ValueError(f"shard {self.shard_id}: frame of shape {frame.shape}, planned {(self.height, self.width)}")
        start = time.perf_counter()
        values = {
            "rgb": frame.rgb, "depth": schema.depth_to_stored(frame.depth, f"shard {self.shard_id} frame {self.count}"),
            "instance": frame.instance, "xyz": frame.xyz,
            "amodal_bits": frame.amodal_bits, "visib_bits": frame.visib_bits,
        }
        for name, array in self.images.items():
            data = np.ascontiguousarray(values[name], dtype=array.dtype)
            array[self.count] = data
            self.hashers[name].update(data)
        self.small["K"].append(frame.K)
        self.small["T_w2c"].append(frame.T_w2c)
        self.small["scene_index"].append(scene_index)
        self.small["view_index"].append(view_index)
        for gt in frame.instances:
            row = {"frame": self.count, "instance_id": gt.instance_id, "obj_id": gt.obj_id, "variant_id": gt.variant_id,
                   "is_target": gt.is_target, "T_m2c": gt.T_m2c, "bbox_obj": gt.bbox_obj, "bbox_visib": gt.bbox_visib,
                   "px_count_all": gt.px_count_all, "px_count_valid": gt.px_count_valid,
                   "px_count_visib": gt.px_count_visib, "visib_fract": gt.visib_fract}
            for name, value in row.items():
                self.rows[name].append(value)
        self.count += 1
        self.write_seconds += time.perf_counter() - start

    def commit(self, *, seed: int, timings: dict[str, float] | None = None, extra: dict | None = None) -> dict:
        """Write the tables and then the commit record; returns the record (the task's manifest)."""
        if self.count != self.n_frames:
            raise ValueError(f"shard {self.shard_id}: {self.count} frames written, {self.n_frames} planned")
        start = time.perf_counter()
        checksums = {name: hasher.hexdigest() for name, hasher in self.hashers.items()}
        tables = [(name, spec, self.small[name]) for name, spec in schema.FRAME_ARRAYS.items() if not spec.per_frame_chunk]
        tables += [(f"instances/{name}", spec, self.rows[name]) for name, spec in schema.INSTANCE_ARRAYS.items()]
        for name, spec, values in tables:
            data = np.asarray(values, dtype=spec.dtype).reshape(len(values), *spec.shape)
            array = self.group.create_array(name, shape=data.shape, chunks=data.shape if data.size else None,
                                            dtype=spec.dtype, compressors=schema.compressor(self.codec, self.clevel),
                                            fill_value=0, attributes={"unit": spec.unit})
            if data.size:
                array[...] = data
            checksums[name] = array_checksum(data)
        self.write_seconds += time.perf_counter() - start
        record = {"shard_id": self.shard_id, "format_version": schema.FORMAT_VERSION, "n_frames": self.count,
                  "n_instances": len(self.rows["frame"]), "checksums": checksums, "seed": seed,
                  "timings": {**(timings or {}), "write": self.write_seconds}, **(extra or {})}
        self.location.remove(schema.shard_failure(self.shard_id))
        self.location.write_json(schema.shard_commit(self.shard_id), record)
        return record


class ShardReader:
    """Random access to the frames and GT of one committed shard."""

    def __init__(self, location: Location, shard_id: int):
        commit = schema.shard_commit(shard_id)
        if not location.exists(commit):
            raise FileNotFoundError(f"{location.url_of(schema.shard_group(shard_id))}: shard {shard_id} is not committed")
        self.record = location.read_json(commit)
        self.group = zarr.open_group(location.zarr_store(schema.shard_group(shard_id), read_only=True), mode="r")
        version = self.group.attrs.get("format_version")
        if version != schema.FORMAT_VERSION:
            raise ValueError(f"{location.url_of(schema.shard_group(shard_id))}: format version {version}, "
                             f"this reader reads {schema.FORMAT_VERSION}")
        self.shard_id = shard_id
        self.n_frames = int(self.record["n_frames"])
        self._small = {name: self.group[name][...] for name, spec in schema.FRAME_ARRAYS.items() if not spec.per_frame_chunk}
        self.instances = {name: self.group[f"instances/{name}"][...] for name in schema.INSTANCE_ARRAYS}
        self._rows_of_frame = np.searchsorted(self.instances["frame"], np.arange(self.n_frames + 1))

    def __len__(self) -> int:
        return self.n_frames

    def scene_index(self, index: int) -> int:
        return int(self._small["scene_index"][index])

    def view_index(self, index: int) -> int:
        return int(self._small["view_index"][index])

    def array(self, name: str, index: int) -> np.ndarray:
        """One frame of one image array, as stored (depth in 0.1 mm)."""
        return self.group[name][index]

    def instance_gts(self, index: int) -> list[InstanceGT]:
        lo, hi = self._rows_of_frame[index], self._rows_of_frame[index + 1]
        t = self.instances
        return [InstanceGT(instance_id=int(t["instance_id"][r]), obj_id=int(t["obj_id"][r]),
                           variant_id=int(t["variant_id"][r]), is_target=bool(t["is_target"][r]),
                           T_m2c=t["T_m2c"][r].copy(), bbox_obj=tuple(int(x) for x in t["bbox_obj"][r]),
                           bbox_visib=tuple(int(x) for x in t["bbox_visib"][r]),
                           px_count_all=int(t["px_count_all"][r]), px_count_valid=int(t["px_count_valid"][r]),
                           px_count_visib=int(t["px_count_visib"][r]), visib_fract=float(t["visib_fract"][r]))
                for r in range(lo, hi)]

    def frame(self, index: int) -> Frame:
        if not 0 <= index < self.n_frames:
            raise IndexError(f"shard {self.shard_id} has {self.n_frames} frames, asked for {index}")
        g = self.group
        return Frame(rgb=g["rgb"][index], depth=schema.depth_from_stored(g["depth"][index]),
                     instance=g["instance"][index], xyz=g["xyz"][index], amodal_bits=g["amodal_bits"][index],
                     visib_bits=g["visib_bits"][index], K=self._small["K"][index].copy(),
                     T_w2c=self._small["T_w2c"][index].copy(), instances=self.instance_gts(index))

    def frames(self) -> Iterator[Frame]:
        for index in range(self.n_frames):
            yield self.frame(index)

    def checksums(self) -> dict[str, str]:
        """Recompute every array's checksum from the stored data (to verify the record)."""
        out = {}
        for name in self.record["checksums"]:
            array = self.group[name]
            if array.shape and array.shape[0] > 0 and schema.FRAME_ARRAYS.get(name, None) is not None \
                    and schema.FRAME_ARRAYS[name].per_frame_chunk:
                hasher = Checksum()
                for index in range(array.shape[0]):
                    hasher.update(np.ascontiguousarray(array[index]))
                out[name] = hasher.hexdigest()
            else:
                out[name] = array_checksum(array[...])
        return out


class RunFrames:
    """The committed frames of a run as one indexable sequence (the training ``FrameSource``).

    Index order: committed shards by id, frames in shard order. Picklable: shard readers are
    opened lazily in each process (DataLoader workers open their own).
    """

    def __init__(self, url: str):
        from storage.runstore import RunStore

        self.url = url
        store = RunStore(url)
        self.location = store.location
        self.shard_ids = store.committed_shards()
        counts = [int(store.shard_state(s).record["n_frames"]) for s in self.shard_ids]
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._readers: dict[int, ShardReader] = {}
        self._pid = None
        self._objects = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state.update(_readers={}, _pid=None)
        return state

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def _locate(self, index: int) -> tuple[ShardReader, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"{self.url} has {len(self)} committed frames, asked for {index}")
        import os

        if self._pid != os.getpid():
            self._readers, self._pid = {}, os.getpid()
        slot = int(np.searchsorted(self._offsets, index, side="right") - 1)
        shard_id = self.shard_ids[slot]
        if shard_id not in self._readers:
            self._readers[shard_id] = ShardReader(self.location, shard_id)
        return self._readers[shard_id], index - int(self._offsets[slot])

    def frame(self, index: int) -> Frame:
        reader, local = self._locate(index)
        return reader.frame(local)

    def instances(self, index: int) -> list[InstanceGT]:
        reader, local = self._locate(index)
        return reader.instance_gts(local)

    def scene_key(self, index: int) -> tuple[int, int]:
        reader, local = self._locate(index)
        return (reader.shard_id, reader.scene_index(local))

    @property
    def objects(self) -> dict:
        """obj_id -> ``factory.train.dataset.ObjectEntry`` of every target object of the run."""
        if self._objects is None:
            from factory.train.dataset import ObjectEntry
            from storage.objects_store import StoredObject, stored_object_ids

            self._objects = {obj_id: ObjectEntry.from_model(StoredObject(self.location, obj_id).model)
                             for obj_id in stored_object_ids(self.location)}
        return self._objects


def open_run(url: str) -> RunFrames:
    """Frames and GT of the committed shards of the run at ``url``."""
    return RunFrames(url)
