"""The layer rule: ray only in jobs/, zarr only in storage/, factory/ free of both (and of hydra);
Blender's modules only in the Cycles adapter."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "factory": {"ray", "zarr", "hydra", "omegaconf", "fsspec", "storage", "jobs"},
    "storage": {"ray", "hydra", "jobs"},
    "jobs": {"zarr"},
}


def imported_roots(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    roots = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in ("import_module", "__import__"):
            if node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                roots.add(node.args[0].value.split(".")[0])
    return roots


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layer_imports(layer):
    offenders = []
    for path in sorted((ROOT / layer).rglob("*.py")):
        bad = imported_roots(path) & FORBIDDEN[layer]
        if bad:
            offenders.append(f"{path.relative_to(ROOT)} imports {sorted(bad)}")
    assert not offenders, "layer rule broken:\n" + "\n".join(offenders)


def test_ray_and_zarr_confined_everywhere():
    """Outside jobs/ nothing imports ray; outside storage/ nothing imports zarr (tests aside)."""
    offenders = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[0] in (".venv", "tests", "build") or rel.parts[0].startswith("."):
            continue
        roots = imported_roots(path)
        if "ray" in roots and rel.parts[0] != "jobs":
            offenders.append(f"{rel} imports ray")
        if "zarr" in roots and rel.parts[0] != "storage":
            offenders.append(f"{rel} imports zarr")
    assert not offenders, "\n".join(offenders)


def test_blender_confined_to_the_cycles_adapter():
    """bpy holds process-wide state: one adapter (factory/cycles.py) owns it, imported lazily there."""
    offenders = []
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if rel.parts[0] in (".venv", "build") or rel.parts[0].startswith("."):
            continue
        if imported_roots(path) & {"bpy", "mathutils"} and rel.as_posix() != "factory/cycles.py":
            offenders.append(f"{rel} imports Blender's modules")
    assert not offenders, "\n".join(offenders)


def test_checker_sees_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("import ray.util\nfrom zarr.codecs import BloscCodec\nimport importlib\nimportlib.import_module('hydra')\n")
    assert {"ray", "zarr", "hydra"} <= imported_roots(probe)


def test_every_package_is_declared():
    """Each package directory is listed in pyproject.toml, so a built wheel has it."""
    import tomllib
    declared = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for layer in ("factory", "storage", "jobs")
             for p in (ROOT / layer).rglob("__init__.py")}
    assert found - declared == set(), f"packages missing from pyproject.toml: {sorted(found - declared)}"
