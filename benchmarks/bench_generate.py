"""forge-generate at scale: 1 vs 2 workers on one workload, bytes per frame against BOP files,
the share of shard time spent writing, memory of a worker over a long shard, driver overhead.

Sizes: BENCH_GEN_VIEWS (default 10 views per scene) and BENCH_GEN_SHARDS (default 8 shards of
1 scene; 640 x 480) and
BENCH_MEMORY_FRAMES (default 1000 frames in one shard, render=fast, 3 targets + 2 distractors).
"""
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

from hydra import compose, initialize_config_dir

from jobs.common import CONF_DIR

VIEWS = int(os.environ.get("BENCH_GEN_VIEWS", "10"))
SHARDS = int(os.environ.get("BENCH_GEN_SHARDS", "8"))
MEMORY_FRAMES = int(os.environ.get("BENCH_MEMORY_FRAMES", "1000"))


def settings_for(run_dir: str, *overrides: str):
    from jobs.generate import settings_from

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="generate", overrides=[f"run_dir={run_dir}", *overrides])
    return settings_from(cfg)


def timed_run(run_dir: str, workers: int) -> dict:
    from jobs.generate import generate

    settings, cluster = settings_for(run_dir, f"run.n_shards={SHARDS}", "run.scenes_per_shard=1", f"camera.n_views={VIEWS}",
                                     "run.n_variants=2", "run.variant_chunk=2", f"cluster.num_cpus={workers}")
    return generate(settings, cluster)


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def bop_bytes_per_frame(run_dir: str, tmp: Path) -> float:
    from jobs.export_bop import export
    from jobs.fanout import ClusterConfig
    from storage.bop import BopExportConfig

    out = tmp / "bop"
    export(run_dir, str(out), BopExportConfig(), ClusterConfig(mode="serial"))
    frames = sum(1 for _ in (out / "train_pbr").glob("*/rgb/*"))
    return folder_bytes(out / "train_pbr") / max(frames, 1)


MEMORY_SCRIPT = textwrap.dedent("""
    import json, resource, sys, time
    from hydra import compose, initialize_config_dir
    from jobs.common import CONF_DIR
    import jobs.generate as gen
    from storage.shards import ShardWriter

    run_dir, frames = sys.argv[1], int(sys.argv[2])
    views = 25
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose(config_name="generate", overrides=[f"run_dir={run_dir}", "render=fast", "scene.n_targets=3",
                      "scene.n_distractors=2", "run.n_shards=1", f"run.scenes_per_shard={max(1, frames // views)}",
                      f"camera.n_views={views}", "run.n_variants=1", "run.variant_chunk=1"])
    settings, _ = gen.settings_from(cfg)
    store = gen.RunStore(run_dir)
    store.create_or_check(settings.identity(), seed=0, plan={"n_shards": 1}, package_version="bench")
    for model in gen.load_targets(settings.objects).models:
        gen.prepare_object_task(settings, model)
        gen.variant_chunk_task(settings, model.obj_id, 0)
    samples = []
    add = ShardWriter.add
    def traced(self, frame, **kw):
        add(self, frame, **kw)
        if self.count % 50 == 0:
            samples.append((self.count, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))
    ShardWriter.add = traced
    start = time.perf_counter()
    result = gen.shard_task(settings, 0)
    print(json.dumps({"samples": samples, "seconds": time.perf_counter() - start, "result": result}))
""")


def memory_over_shard(tmp: Path) -> dict:
    out = subprocess.run([sys.executable, "-c", MEMORY_SCRIPT, str(tmp / "memory_run"), str(MEMORY_FRAMES)],
                         capture_output=True, text=True, check=True, cwd=str(Path(__file__).resolve().parents[1]))
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        one = timed_run(str(tmp / "one"), 1)
        two = timed_run(str(tmp / "two"), 2)
        fps1 = one["frames_this_run"] / one["seconds"]
        fps2 = two["frames_this_run"] / two["seconds"]
        print(f"\nshards stage, {two['frames_this_run']} frames at 640 x 480 ({VIEWS} views per scene, 7 + 6 objects):")
        print(f"  1 worker: {fps1:.2f} frames/s   2 workers: {fps2:.2f} frames/s   scaling {fps2 / fps1:.2f}x (target >= 1.8x)")
        sums = {name: [json.loads((tmp / name / "shards" / f"{i:06d}.commit.json").read_text())["checksums"]
                       for i in range(SHARDS)] for name in ("one", "two")}
        print(f"  1-worker and 2-worker runs byte-identical (all array checksums): {sums['one'] == sums['two']}")
        records = [json.loads(p.read_text()) for p in (tmp / "two" / "shards").glob("*.commit.json")]
        write = sum(r["timings"]["write"] for r in records)
        total = sum(r["timings"]["total"] for r in records)
        print(f"  writing: {write / total * 100:.1f} % of shard time (target < 10 %); "
              f"{write / two['frames_this_run'] * 1000:.1f} ms/frame")
        ours = two["bytes"] / two["frames"]
        bop = bop_bytes_per_frame(str(tmp / "two"), tmp)
        print(f"  bytes on disk: {ours / 1e6:.2f} MB/frame in the run store (lossless, float32 xyz, bit-plane masks) "
              f"vs {bop / 1e6:.2f} MB/frame as BOP files (JPEG rgb, PNG depth/masks/xyz) -> {ours / bop:.2f}x")
        memory = memory_over_shard(tmp)
        samples = memory["samples"]
        print(f"\none worker, one shard of {samples[-1][0] if samples else 0} frames (render=fast, 3 + 2 objects, 640 x 480): "
              f"{memory['seconds']:.0f} s")
        shown = ", ".join(f"{count}: {mb:.0f}" for count, mb in samples[:: max(1, len(samples) // 8)])
        print(f"  peak RSS (MB) after N frames: {shown}; last {samples[-1][1]:.0f} MB (target flat, < 2048)")
        from jobs.fanout import task_overhead_seconds
        overhead = task_overhead_seconds(200)
        print(f"\ndriver overhead: {overhead * 1000:.1f} ms per task (no-op tasks through the same bounded ray.wait loop)")
