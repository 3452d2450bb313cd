import subprocess
import sys

import trimesh

from storage.images import read_image


def run_job(*args, cwd):
    return subprocess.run([sys.executable, "-m", "jobs.objects", *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_forge_objects_lists_rejects_and_exits_nonzero(tmp_path):
    trimesh.creation.box((0.1, 0.05, 0.02)).export(tmp_path / "box.ply")
    (tmp_path / "broken.obj").write_text("v 0 0 0\nv 1 0 0\n")
    sheet = tmp_path / "sheet.png"
    result = run_job("objects=files", f"objects.glob={tmp_path}/*.*", f"out={sheet}", cwd=tmp_path)
    assert result.returncode == 1, result.stderr
    assert "box" in result.stdout and "100.0 50.0 20.0" in result.stdout
    assert "broken.obj" in result.stdout and "no faces" in result.stdout
    assert read_image(sheet).shape[2] == 3


def test_forge_objects_household_sheet(tmp_path):
    result = run_job(f"out={tmp_path}/h.png", "tile=64", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    for name in ("chips", "juice", "paste", "pringles", "shampoo", "teabox", "pastry"):
        assert name in result.stdout
    assert not (tmp_path / "outputs").exists()


def test_forge_objects_bad_key_names_it(tmp_path):
    result = run_job("objects.units=furlongs", cwd=tmp_path)
    assert result.returncode == 2
    assert "objects.units" in result.stderr and "furlongs" in result.stderr
    result = run_job("objects=files", cwd=tmp_path)
    assert result.returncode == 2 and "objects.glob" in result.stderr
