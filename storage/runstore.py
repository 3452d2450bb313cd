"""The run directory: its manifest (``run.json``), the driver lock, shard states and status.

``run.json`` holds the resolved config, its hash, the seed, the shard plan and the versions.
Opening an existing run with a different config is refused with a readable diff; a second
live driver is refused by the lock; committed shards are those with a commit record.
"""
from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from dataclasses import dataclass
from typing import Any

from storage import schema
from storage.location import Location

LOCK_STALE_SECONDS = 300.0  # a lock from another host without a heartbeat for this long is stale


class RunConfigMismatch(RuntimeError):
    """The run directory was made with another config."""


class RunLocked(RuntimeError):
    """Another live driver holds the run directory."""


RETIRED_KEYS = ("render.specular", "render.shininess", "render.normals")  # removed config keys that never changed a frame


def config_hash(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:16]


def without_retired(config: dict) -> dict:
    """``config`` less the ``RETIRED_KEYS`` (dotted paths): how a stored run.json is compared on
    resume, so a run made while those keys existed (with any value) resumes under the same hash."""
    out = dict(config)
    for path in RETIRED_KEYS:
        section, key = path.split(".")
        if isinstance(out.get(section), dict) and key in out[section]:
            out[section] = {k: v for k, v in out[section].items() if k != key}
    return out


def config_diff(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Readable differences between two nested configs: ``key: old -> new``."""
    if isinstance(old, dict) and isinstance(new, dict):
        lines = []
        for key in sorted(set(old) | set(new)):
            path = f"{prefix}.{key}" if prefix else str(key)
            if key not in old:
                lines.append(f"{path}: (absent) -> {json.dumps(new[key])}")
            elif key not in new:
                lines.append(f"{path}: {json.dumps(old[key])} -> (absent)")
            else:
                lines += config_diff(old[key], new[key], path)
        return lines
    return [] if old == new else [f"{prefix}: {json.dumps(old)} -> {json.dumps(new)}"]


def pid_alive(pid: int) -> bool:
    """Is process ``pid`` alive on this host? (Locks of dead processes on this host are stale.)"""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass
class ShardState:
    shard_id: int
    state: str  # committed | failed | pending
    record: dict | None = None


class RunStore:
    """A run directory at ``url`` (local path or fsspec URL)."""

    def __init__(self, url: str):
        self.location = Location(url)
        self.url = url

    # -- manifest ---------------------------------------------------------------------------
    def exists(self) -> bool:
        return self.location.exists(schema.RUN_JSON)

    def manifest(self) -> dict:
        if not self.exists():
            raise FileNotFoundError(f"{self.location.url_of(schema.RUN_JSON)}: not a run directory (no run.json)")
        manifest = self.location.read_json(schema.RUN_JSON)
        if manifest.get("format_version") != schema.FORMAT_VERSION:
            raise ValueError(f"{self.url}: run format version {manifest.get('format_version')}, "
                             f"this code reads {schema.FORMAT_VERSION}")
        return manifest

    def create_or_check(self, config: dict, *, seed: int, plan: dict, package_version: str) -> dict:
        """Write ``run.json`` for a new run, or check that an existing one has the same config."""
        digest = config_hash(config)
        if self.exists():
            manifest = self.manifest()
            stored = without_retired(manifest["config"])
            if config_hash(stored) != digest:
                diff = config_diff(stored, config)
                raise RunConfigMismatch(
                    f"{self.url} was created with a different config; refusing to mix them. Differences "
                    f"(run.json -> this command):\n  " + "\n  ".join(diff or ["(hash differs)"])
                    + "\nUse a new run_dir, or repeat the original command to resume.")
            return manifest
        manifest = {"format_version": schema.FORMAT_VERSION, "package_version": package_version,
                    "config": config, "config_hash": digest, "seed": seed, "plan": plan,
                    "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        self.location.makedirs()
        self.location.write_json(schema.RUN_JSON, manifest)
        return manifest

    def grow_plan(self, n_shards: int) -> dict:
        """Raise the run's shard count to ``n_shards`` (shards are only ever added); the manifest."""
        manifest = self.manifest()
        planned = int(manifest["plan"]["n_shards"])
        if n_shards < planned:
            raise ValueError(f"run.n_shards={n_shards} is smaller than the run's {planned}; shards are only ever added")
        if n_shards > planned:
            manifest["plan"]["n_shards"] = n_shards
            self.location.write_json(schema.RUN_JSON, manifest)
        return manifest

    # -- driver lock ------------------------------------------------------------------------
    def acquire_lock(self) -> dict:
        """Take the driver lock, or raise ``RunLocked`` naming the live holder."""
        me = {"host": socket.gethostname(), "pid": os.getpid(), "started": time.time(), "heartbeat": time.time()}
        if self.location.exists(schema.LOCK):
            try:
                held = self.location.read_json(schema.LOCK)
            except (ValueError, OSError):
                held = None
            if held and self._lock_live(held):
                raise RunLocked(f"{self.url} is being run by pid {held['pid']} on {held['host']} "
                                f"(since {time.ctime(held['started'])}); a second driver is refused. "
                                f"If that process is gone, delete {self.location.url_of(schema.LOCK)}.")
        self.location.write_json(schema.LOCK, me)
        return me

    def _lock_live(self, held: dict) -> bool:
        if held.get("host") == socket.gethostname():
            return held.get("pid") != os.getpid() and pid_alive(int(held.get("pid", -1)))
        return time.time() - float(held.get("heartbeat", 0)) < LOCK_STALE_SECONDS

    def holds_lock(self, lock: dict) -> bool:
        """Whether the driver that took ``lock`` still holds it: the lock file names it and, on this
        host, its process lives. A worker orphaned by a killed driver checks this before committing."""
        try:
            held = self.location.read_json(schema.LOCK)
        except (FileNotFoundError, ValueError, OSError):
            return False
        if any(held.get(key) != lock[key] for key in ("host", "pid", "started")):
            return False
        return lock["host"] != socket.gethostname() or pid_alive(int(lock["pid"]))

    def heartbeat(self, lock: dict) -> None:
        lock["heartbeat"] = time.time()
        self.location.write_json(schema.LOCK, lock)

    def release_lock(self, lock: dict) -> None:
        try:
            held = self.location.read_json(schema.LOCK)
        except (FileNotFoundError, ValueError, OSError):
            return
        if held.get("pid") == lock["pid"] and held.get("host") == lock["host"]:
            self.location.remove(schema.LOCK)

    # -- shard states -----------------------------------------------------------------------
    def shard_state(self, shard_id: int) -> ShardState:
        if self.location.exists(schema.shard_commit(shard_id)):
            return ShardState(shard_id, "committed", self.location.read_json(schema.shard_commit(shard_id)))
        if self.location.exists(schema.shard_failure(shard_id)):
            return ShardState(shard_id, "failed", self.location.read_json(schema.shard_failure(shard_id)))
        return ShardState(shard_id, "pending")

    def shard_states(self) -> list[ShardState]:
        n_shards = int(self.manifest()["plan"]["n_shards"])
        names = set(self.location.listdir("shards"))
        states = []
        for shard_id in range(n_shards):
            commit, failed = schema.shard_commit(shard_id), schema.shard_failure(shard_id)
            if commit.rsplit("/", 1)[-1] in names:
                states.append(ShardState(shard_id, "committed", self.location.read_json(commit)))
            elif failed.rsplit("/", 1)[-1] in names:
                states.append(ShardState(shard_id, "failed", self.location.read_json(failed)))
            else:
                states.append(ShardState(shard_id, "pending"))
        return states

    def committed_shards(self) -> list[int]:
        return [s.shard_id for s in self.shard_states() if s.state == "committed"]

    def record_failure(self, shard_id: int, error: str, traceback_text: str, attempt_seconds: float) -> None:
        self.location.write_json(schema.shard_failure(shard_id), {
            "shard_id": shard_id, "error": error, "traceback": traceback_text,
            "seconds": attempt_seconds, "when": time.strftime("%Y-%m-%dT%H:%M:%S%z")})

    def status(self) -> dict:
        """Committed / failed / pending shards, frames, bytes and throughput so far."""
        states = self.shard_states()
        committed = [s for s in states if s.state == "committed"]
        frames = sum(int(s.record["n_frames"]) for s in committed)
        seconds = sum(float(s.record.get("timings", {}).get("total", 0.0)) for s in committed)
        return {
            "run": self.url,
            "shards": len(states),
            "committed": len(committed),
            "failed": {s.shard_id: s.record.get("error", "") for s in states if s.state == "failed"},
            "pending": [s.shard_id for s in states if s.state == "pending"],
            "frames": frames,
            "bytes": self.location.size_of("shards"),
            "task_seconds": seconds,
            "frames_per_task_second": frames / seconds if seconds else 0.0,
        }
