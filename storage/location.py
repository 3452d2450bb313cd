"""Where bytes live: a local path or any fsspec URL (``file://``, ``s3://``, ``gs://``, ``memory://``).

A ``Location`` hands out zarr stores and small JSON records. Records are written atomically:
locally by temp file + rename, on object stores by a single PUT (objects appear whole).
"""
from __future__ import annotations

import json
import os
import uuid
from pathlib import Path
from typing import Any

import fsspec
import zarr
from fsspec.implementations.local import LocalFileSystem


def write_atomic(path: str | Path, data: bytes) -> None:
    """Write a local file whole or not at all: a uniquely named temp file in the same folder,
    fsynced, then renamed over ``path`` (readers and concurrent writers never see a partial file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


class Location:
    """A directory-like root; paths below it are '/'-separated relative strings."""

    def __init__(self, url: str):
        self.url = str(url)
        self.fs, self.root = fsspec.core.url_to_fs(self.url)
        self.root = self.root.rstrip("/") or "/"
        self.is_local = isinstance(self.fs, LocalFileSystem)

    def __repr__(self) -> str:
        return f"Location({self.url!r})"

    @property
    def shared(self) -> bool:
        """Can workers on other machines reach it? (memory:// and local paths cannot, by default.)"""
        return not self.is_local and self.fs.protocol not in ("memory", ("memory",))

    def path(self, relative: str = "") -> str:
        return f"{self.root}/{relative}".rstrip("/") if relative else self.root

    def url_of(self, relative: str) -> str:
        if self.is_local:
            return self.path(relative)
        protocol = self.fs.protocol if isinstance(self.fs.protocol, str) else self.fs.protocol[0]
        return f"{protocol}://{self.path(relative).lstrip('/')}"

    def exists(self, relative: str) -> bool:
        return self.fs.exists(self.path(relative))

    def listdir(self, relative: str = "") -> list[str]:
        """Names (not paths) directly below ``relative``; empty when it does not exist."""
        path = self.path(relative)
        if not self.fs.exists(path):
            return []
        return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(path, detail=False))

    def makedirs(self, relative: str = "") -> None:
        self.fs.makedirs(self.path(relative), exist_ok=True)

    def remove(self, relative: str) -> None:
        path = self.path(relative)
        if self.fs.exists(path):
            self.fs.rm(path, recursive=True)

    def read_bytes(self, relative: str) -> bytes:
        return self.fs.cat_file(self.path(relative))

    def write_bytes(self, relative: str, data: bytes) -> None:
        """Write a whole object atomically (readers never see a partial file)."""
        path = self.path(relative)
        if self.is_local:
            write_atomic(path, data)
        else:
            self.fs.pipe_file(path, data)

    def read_json(self, relative: str) -> Any:
        data = self.read_bytes(relative)
        try:
            return json.loads(data)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{self.url_of(relative)}: invalid JSON ({exc})") from exc

    def write_json(self, relative: str, value: Any) -> None:
        self.write_bytes(relative, (json.dumps(value, indent=1, sort_keys=True) + "\n").encode())

    def zarr_store(self, relative: str, *, read_only: bool = False):
        """A zarr v3 store rooted at ``relative``."""
        if self.is_local:
            return zarr.storage.LocalStore(self.path(relative), read_only=read_only)
        return zarr.storage.FsspecStore.from_url(self.url_of(relative), read_only=read_only)

    def size_of(self, relative: str) -> int:
        """Total bytes below ``relative`` (0 when missing)."""
        path = self.path(relative)
        if not self.fs.exists(path):
            return 0
        return int(self.fs.du(path, total=True))
