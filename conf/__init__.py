"""Hydra YAML shipped with the package (installed as ``jobs.conf``)."""
