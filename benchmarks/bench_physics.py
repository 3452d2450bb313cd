"""Physics time per scene: 7 targets + 6 distractors and 20 targets + 10 distractors.

Targets: the household set, drawn with replacement; distractors: pybullet_data meshes and
primitives, rescaled to a 6-15 cm diameter. Each scene is dropped twice, identically: with a
cold ``ShapeCache`` (collision geometry computed from the meshes, the first scene of a task:
the baseline) and with a warm one (every later scene of a task). Target: < 2 s per scene.
The 20 + 10 piles (BENCH_PHYSICS_PILES, default 10) print the distribution of steps and
seconds, and are dropped again with a lower step cap (BENCH_PHYSICS_CAP, default 1200 of
2400): which rest states it would change and how many bodies it would drop as not settled.
"""
from __future__ import annotations

import os
import time

import numpy as np

from factory.objects.distractors import distractor_objects
from factory.objects.household import household_objects
from factory.physics import BodySpec, PhysicsConfig, ShapeCache, drop
from factory.rng import derive_rng

N_PILES = int(os.environ.get("BENCH_PHYSICS_PILES", "10"))  # 20 + 10 scenes, with and without the recipe's cap
LOWER_CAP = int(os.environ.get("BENCH_PHYSICS_CAP", "1200"))  # a lower physics.max_steps, to see what it would change


def scene_bodies(targets, distractors, n_targets: int, n_distractors: int, *, rng: np.random.Generator) -> list[BodySpec]:
    bodies = []
    for index in rng.integers(len(targets), size=n_targets):
        model = targets[index]
        bodies.append(BodySpec((model.obj_id, -1), model.vertices, model.faces, is_target=True))
    for index in rng.choice(len(distractors), size=n_distractors, replace=False):
        model = distractors[index]
        scale = rng.uniform(0.06, 0.15) / model.info.diameter
        bodies.append(BodySpec((model.obj_id, -1), model.vertices, model.faces, scale=scale, is_target=False))
    return bodies


def run_case(targets, distractors, n_targets: int, n_distractors: int, cfg: PhysicsConfig, n_scenes: int) -> list:
    """Drop ``n_scenes`` scenes cold and warm; prints the figures, returns the warm results."""
    warm_cache = ShapeCache()
    cold_s, warm_s, geometry_s, results = [], [], [], []
    for scene in range(n_scenes):
        bodies = scene_bodies(targets, distractors, n_targets, n_distractors,
                              rng=derive_rng(0, "bench-physics-scene", n_targets, n_distractors, scene))
        cold_cache = ShapeCache()
        start = time.perf_counter()
        for body in bodies:
            cold_cache.geometry(body, cfg)
        geometry_s.append(time.perf_counter() - start)
        for body in bodies:
            warm_cache.geometry(body, cfg)

        seed = derive_rng(0, "bench-physics-drop", n_targets, n_distractors, scene).bit_generator.state
        start = time.perf_counter()
        cold = drop(bodies, cfg, rng=_generator(seed), cache=ShapeCache())
        cold_s.append(time.perf_counter() - start)
        runs_before = warm_cache.hull_builds + warm_cache.vhacd_runs
        start = time.perf_counter()
        warm = drop(bodies, cfg, rng=_generator(seed), cache=warm_cache)
        warm_s.append(time.perf_counter() - start)
        assert warm_cache.hull_builds + warm_cache.vhacd_runs == runs_before, "warm cache recomputed geometry"
        assert np.array_equal(cold.poses, warm.poses), "cache changed the result"
        results.append(warm)
    cold_med, warm_med = float(np.median(cold_s)), float(np.median(warm_s))
    steps = [r.steps for r in results]
    label = f"{n_targets} targets + {n_distractors} distractors, collision={cfg.collision}, max_steps={cfg.max_steps}"
    print(f"{label}: cold cache {cold_med:.2f} s/scene (baseline) | warm cache {warm_med:.2f} s/scene "
          f"(mean {np.mean(warm_s):.2f}, p90 {np.percentile(warm_s, 90):.2f}, max {max(warm_s):.2f}) | "
          f"cold/warm {cold_med / warm_med:.2f}x | target < 2 s: {'met' if warm_med < 2.0 else 'MISSED'} "
          f"(median of {n_scenes} scenes)", flush=True)
    print(f"    geometry from meshes {np.median(geometry_s):.2f} s/scene; simulation "
          f"{1000 * sum(warm_s) / sum(steps):.2f} ms/step; steps median {int(np.median(steps))}, "
          f"p90 {int(np.percentile(steps, 90))}, max {max(steps)}", flush=True)
    for result in results:
        print(f"    {result.summary()}", flush=True)
    return results


def compare_rest_states(full: list, capped: list, cap: int) -> None:
    """Which scenes a lower step cap changed: those that had not settled by it; the rest are byte-identical."""
    same = [np.array_equal(a.poses, b.poses) and np.array_equal(a.kept, b.kept) for a, b in zip(full, capped)]
    later = [a.steps > cap for a in full]
    print(f"    max_steps={cap}: {sum(same)} of {len(same)} scenes byte-identical (rest poses and kept bodies); "
          f"the {len(same) - sum(same)} changed are those needing more than {cap} steps: {same == [not x for x in later]}; "
          f"bodies they drop as not settled: {sum(int(b.kept.sum() < a.kept.sum()) for a, b in zip(full, capped))} scenes "
          f"lose {sum(int(a.kept.sum() - b.kept.sum()) for a, b in zip(full, capped))} bodies", flush=True)


def _generator(state: dict) -> np.random.Generator:
    generator = np.random.Generator(np.random.PCG64())
    generator.bit_generator.state = state
    return generator


def main() -> None:
    start = time.perf_counter()
    targets = household_objects()
    distractors = distractor_objects(n_random_urdfs=10)
    print(f"loaded {len(targets)} targets, {len(distractors)} distractors in {time.perf_counter() - start:.1f} s", flush=True)
    run_case(targets, distractors, 7, 6, PhysicsConfig(), 5)
    full = run_case(targets, distractors, 20, 10, PhysicsConfig(), N_PILES)
    compare_rest_states(full, run_case(targets, distractors, 20, 10, PhysicsConfig(max_steps=LOWER_CAP), N_PILES),
                        LOWER_CAP)
    run_case(targets, distractors, 7, 6, PhysicsConfig(collision="vhacd"), 2)


if __name__ == "__main__":
    main()
