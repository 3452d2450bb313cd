"""The Cycles RGB backend (render=cycles) on the embedded default, next to our renderer in the same run.

- ms per 640 x 480 frame at the default (8), 16, 64 and 256 samples with OpenImageDenoise (adaptive sampling,
  few bounces, persistent data between the views of a scene), the 7+6 scene; baseline: our
  renderer's full-GT frame on the same views.
- noise left: PSNR of each setting against a 1024-sample, undenoised reference of the same
  scene and view, both at a reduced resolution (BENCH_CYCLES_REF, default 128 x 96: 1024
  samples at 640 x 480 take many minutes on this CPU).
- the BOP'20 recipe (scene=bop_pbr: 20 + 10 objects, 25 views a scene, render=cycles
  defaults): frames/s from a few views plus the scene build, projected to 50 K frames.
- memory: resident set size over BENCH_CYCLES_SCENES (200) tiny scenes in one process (each a
  new CyclesRenderer: Blender's data reset, bpy imported once).
Threads: BENCH_CYCLES_THREADS (default 2, this machine's cores).
"""
import dataclasses
import os
import resource
import time

import numpy as np

from benchmarks.bench_render import sources
from factory.cameras import CameraConfig
from factory.cycles import CyclesConfig, CyclesRenderer
from factory.objects.distractors import distractor_objects
from factory.render import RenderConfig
from factory.rng import derive_rng
from factory.scene import SceneConfig, build_scene

THREADS = int(os.environ.get("BENCH_CYCLES_THREADS", "2"))
REF_WIDTH = int(os.environ.get("BENCH_CYCLES_REF", "128"))
N_SCENES = int(os.environ.get("BENCH_CYCLES_SCENES", "200"))
SAMPLES = tuple(sorted({CyclesConfig().samples, 16, 64, 256}))
BLENDERPROC_GPU_S = (1.0, 4.0)  # BlenderProc's published seconds per BOP image on a GPU


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def rss_mb() -> float:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def scene_for(targets, distractors, scene_cfg: SceneConfig, n_views: int, seed: int):
    camera = CameraConfig(n_views=n_views)
    render = RenderConfig(backend="cycles", cycles=CyclesConfig(threads=THREADS))
    start = time.perf_counter()
    scene = build_scene(targets, distractors, scene_cfg, camera, render, rng=derive_rng(seed, "bench-cycles", 0))
    return scene, camera, time.perf_counter() - start


def timed(fn) -> tuple[float, float]:
    """(wall ms, CPU ms of all this process's threads) of ``fn()``: on a shared machine the CPU time
    is the steadier figure (wall time / threads on an idle machine)."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return (time.perf_counter() - wall) * 1000, (time.process_time() - cpu) * 1000


def ours_ms(scene, camera) -> tuple[float, float]:
    """Our renderer's full-GT frame (its own RGB with shadow rays) after a warm-up view: (wall, CPU) ms."""
    renderer = scene.renderer
    renderer.cfg = dataclasses.replace(renderer.cfg, shadows=True)
    rng = np.random.default_rng(0)
    renderer.render(scene.K, scene.views[0], camera.width, camera.height, rng=rng)
    wall, cpu = timed(lambda: [renderer.render(scene.K, T, camera.width, camera.height, rng=rng) for T in scene.views])
    return wall / len(scene.views), cpu / len(scene.views)


def cycles_ms(cycles: CyclesRenderer, scene, camera, samples: int) -> tuple[float, float]:
    """(wall, CPU) ms of one later view at ``samples`` (the scene is synced and its BVH built already)."""
    cycles.scene.cycles.samples = samples
    return timed(lambda: cycles.render(scene.K, scene.views[-1], camera.width, camera.height,
                                       rng=np.random.default_rng(0)))


def noise_left(cycles: CyclesRenderer, scene, camera) -> dict:
    """PSNR (dB) of each sample count against 1024 undenoised samples, at REF_WIDTH, first view."""
    scale = REF_WIDTH / camera.width
    K = scene.K * np.array([[scale], [scale], [1.0]])
    K[:2, 2] = (scene.K[:2, 2] + 0.5) * scale - 0.5
    width, height = REF_WIDTH, int(round(camera.height * scale))
    c = cycles.scene.cycles
    c.samples, c.use_adaptive_sampling, c.use_denoising = 1024, False, False
    start = time.perf_counter()
    reference = cycles.render(K, scene.views[0], width, height, rng=np.random.default_rng(1))
    reference_s = time.perf_counter() - start
    c.use_adaptive_sampling, c.use_denoising = cycles.cfg.adaptive_threshold > 0, True
    out = {"reference_s": reference_s, "size": (width, height)}
    for samples in SAMPLES:
        c.samples = samples
        out[samples] = psnr(cycles.render(K, scene.views[0], width, height, rng=np.random.default_rng(0)), reference)
    c.use_denoising = False
    c.samples = SAMPLES[0]
    out["raw"] = psnr(cycles.render(K, scene.views[0], width, height, rng=np.random.default_rng(0)), reference)
    c.samples, c.use_denoising = cycles.cfg.samples, cycles.cfg.denoiser == "oidn"
    return out


def memory(scene) -> list[tuple[int, float]]:
    """RSS (MB) after 1, 10, 50, ... N_SCENES tiny Cycles scenes (floor, walls, two objects; 64 x 48,
    1 sample), one process."""
    surfaces = [p.surface for p in scene.renderer.placed][:7]
    K = scene.K * np.array([[0.1], [0.1], [1.0]])
    cfg = CyclesConfig(samples=1, denoiser="none", threads=THREADS)
    marks, out = {1, 10, 50, 100, N_SCENES}, []
    for index in range(1, N_SCENES + 1):
        rng = derive_rng(0, "bench-cycles-memory", index)
        cycles = CyclesRenderer(surfaces, scene.renderer.lights, cfg, rng=rng, focus=np.zeros(3))
        cycles.render(K, scene.views[0], 64, 48, rng=rng)
        if index in marks:
            out.append((index, rss_mb()))
    return out


def main() -> None:
    import cv2
    cv2.setNumThreads(1)
    targets = sources()
    distractors = distractor_objects(n_random_urdfs=40)
    print(f"Cycles (bpy) on {THREADS} threads, CPU; no GPU lent to this machine, so no GPU figures")
    scene, camera, build_s = scene_for(targets, distractors, SceneConfig(), 2, seed=1)
    cycles = scene.cycles
    base_wall, base_cpu = ours_ms(scene, camera)
    print(f"\n7 targets + 6 distractors, 640 x 480 (scene build incl. Blender's copy {build_s:.1f} s):")
    print(f"  baseline, our renderer's full-GT frame (shadow rays, one thread): {base_wall:.0f} ms/frame wall, "
          f"{base_cpu:.0f} ms CPU")
    cfg = cycles.cfg
    print(f"  Cycles: OpenImageDenoise ({cfg.denoise_quality}), adaptive threshold {cfg.adaptive_threshold}, "
          f"max bounces {cfg.max_bounces}, persistent data; wall and CPU ms of a frame (CPU / {THREADS} = wall on "
          f"an idle machine)")
    first, _ = timed(lambda: cycles.render(scene.K, scene.views[0], camera.width, camera.height,
                                           rng=np.random.default_rng(0)))
    print(f"  first view of the scene at {cfg.samples} samples (Blender's scene sync, BVH): {first:.0f} ms wall")
    for samples in SAMPLES:
        wall, cpu = cycles_ms(cycles, scene, camera, samples)
        print(f"  {samples:4d} samples: {wall:7.0f} ms/frame wall, {cpu:7.0f} ms CPU ({cpu / base_cpu:.0f}x ours in CPU)")
    cycles.scene.cycles.samples = cfg.samples
    noise = noise_left(cycles, scene, camera)
    w, h = noise["size"]
    print(f"  noise left, PSNR against 1024 undenoised samples at {w} x {h} (reference {noise['reference_s']:.0f} s): "
          + ", ".join(f"{s} spp {noise[s]:.1f} dB" for s in SAMPLES) + f"; {SAMPLES[0]} spp undenoised {noise['raw']:.1f} dB")
    views = 3
    bop, bop_camera, bop_build = scene_for(targets, distractors, SceneConfig(n_targets=20, n_distractors=10), views, 2)
    wall, cpu = timed(lambda: list(bop.frames(rng=np.random.default_rng(0))))
    per_view, per_view_cpu = wall / 1000 / views, cpu / 1000 / views
    per_frame = per_view + bop_build / 25
    print(f"\nBOP'20 recipe (scene=bop_pbr camera.n_views=25 render=cycles, {bop.cycles.cfg.samples} samples), "
          f"measured on {views} views: {per_view:.1f} s/view wall, {per_view_cpu:.1f} s CPU (GT + Cycles) "
          f"+ scene build {bop_build:.1f} s / 25 views")
    print(f"  {1 / per_frame:.3f} frames/s on this {THREADS}-core CPU; 50 K frames: {50000 * per_frame / 3600:.0f} hours "
          f"(at CPU / {THREADS}, an idle machine: {50000 * (per_view_cpu / THREADS + bop_build / 25) / 3600:.0f} hours; "
          f"BlenderProc, published, on a GPU: {BLENDERPROC_GPU_S[0]:.0f}-{BLENDERPROC_GPU_S[1]:.0f} s/image -> "
          f"{50000 * BLENDERPROC_GPU_S[0] / 3600:.0f}-{50000 * BLENDERPROC_GPU_S[1] / 3600:.0f} hours)")
    marks = memory(scene)
    print(f"\nmemory over {N_SCENES} tiny Cycles scenes in one process (64 x 48, 1 sample): "
          + ", ".join(f"after {i}: {mb:.0f} MB" for i, mb in marks)
          + f"; growth from 10 to {N_SCENES}: {marks[-1][1] - marks[1][1]:+.0f} MB "
          f"(peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3:.0f} MB)")


if __name__ == "__main__":
    main()
