"""Bytes at rest: run manifests, zarr shards, BOP folders, images, meshes, fsspec URLs."""
