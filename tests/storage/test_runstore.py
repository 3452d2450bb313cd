import os
import subprocess
import sys

import pytest

from storage.runstore import RunConfigMismatch, RunLocked, RunStore, config_diff


def test_config_drift_is_refused_with_the_keys_named(tmp_path):
    store = RunStore(str(tmp_path / "run"))
    config = {"camera": {"width": 640, "n_views": 25}, "scene": {"n_targets": 7}}
    store.create_or_check(config, seed=1, plan={"n_shards": 2}, package_version="0")
    assert store.create_or_check(config, seed=1, plan={"n_shards": 2}, package_version="0")["seed"] == 1
    drift = {"camera": {"width": 320, "n_views": 25}, "scene": {"n_targets": 7, "n_distractors": 3}}
    with pytest.raises(RunConfigMismatch) as info:
        store.create_or_check(drift, seed=1, plan={"n_shards": 2}, package_version="0")
    message = str(info.value)
    assert "camera.width: 640 -> 320" in message and "scene.n_distractors: (absent) -> 3" in message


def test_run_made_with_retired_keys_resumes(tmp_path):
    store = RunStore(str(tmp_path / "run"))
    config = {"render": {"shadows": True}, "scene": {"n_targets": 7}}
    old = {"render": {"shadows": True, "specular": [0.0, 0.5], "shininess": [8.0, 64.0], "normals": False},
           "scene": {"n_targets": 7}}
    store.create_or_check(old, seed=1, plan={"n_shards": 2}, package_version="0")
    assert store.create_or_check(config, seed=1, plan={"n_shards": 2}, package_version="0")["seed"] == 1
    with pytest.raises(RunConfigMismatch, match="render.shadows: true -> false"):
        store.create_or_check({**config, "render": {"shadows": False}}, seed=1, plan={"n_shards": 2}, package_version="0")


def test_config_diff_nested():
    assert config_diff({"a": {"b": 1}}, {"a": {"b": 1}}) == []
    assert config_diff({"a": [1, 2]}, {"a": [1, 3]}) == ["a: [1, 2] -> [1, 3]"]


def test_second_driver_refused_and_dead_lock_taken_over(tmp_path):
    store = RunStore(str(tmp_path))
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        store.location.write_json("driver.lock", {"host": os.uname().nodename, "pid": holder.pid,
                                                  "started": 0.0, "heartbeat": 0.0})
        with pytest.raises(RunLocked, match=f"pid {holder.pid}"):
            store.acquire_lock()
    finally:
        holder.kill()
        holder.wait()
    lock = store.acquire_lock()  # the holder died: its lock is stale
    assert lock["pid"] == os.getpid()
    store.release_lock(lock)
    assert not store.location.exists("driver.lock")


def test_lock_is_held_only_by_its_live_driver(tmp_path):
    store = RunStore(str(tmp_path))
    lock = store.acquire_lock()
    assert store.holds_lock(lock)
    store.heartbeat(dict(lock))  # a heartbeat keeps the holder
    assert store.holds_lock(lock)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    orphaned = {**lock, "pid": dead.pid}
    store.location.write_json("driver.lock", orphaned)
    assert not store.holds_lock(orphaned)  # its driver died: a worker must not commit for it
    assert not store.holds_lock(lock)  # another driver's lock is in the file
    store.location.remove("driver.lock")
    assert not store.holds_lock(lock)


def test_status_counts_states(tmp_path):
    store = RunStore(str(tmp_path))
    store.create_or_check({"x": 1}, seed=0, plan={"n_shards": 3}, package_version="0")
    store.location.write_json("shards/000000.commit.json", {"n_frames": 10, "timings": {"total": 2.0}})
    store.record_failure(2, "ValueError: broken mesh", "Traceback ...", 0.5)
    status = store.status()
    assert status["committed"] == 1 and status["failed"] == {2: "ValueError: broken mesh"}
    assert status["pending"] == [1] and status["frames"] == 10 and status["frames_per_task_second"] == 5.0
