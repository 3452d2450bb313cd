"""``forge-export``: the committed shards of a run -> a BOP dataset folder (one scene per shard).

    forge-export run_dir=PATH_OR_URL out_dir=DIR
    forge-export run_dir=s3://bucket/run out_dir=/data/bop/mydataset bop.rgb_format=png bop.xyz=false
    forge-export run_dir=... out_dir=... cluster.mode=ray     # a Ray cluster; out_dir on a shared filesystem

Only committed shards are exported, so it can run while generation goes on; run it again
later and only the shards committed since are written (a complete scene folder is skipped,
a half-written one redone). Failed and pending shards are listed as left out. Exit code 1
only when a scene could not be exported; 2 for a bad config.
"""
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig
from tqdm import tqdm

from factory.config import require, require_choice
from jobs.common import CONF_DIR, JobFailed, entry_point, stage_config
from storage.bop import (BopExportConfig, ExportLock, clear_partials, export_shard_from, plan_export,
                         prepare_dataset, utc_date)
from storage.runstore import RunStore
from storage.schema import use_codec_threads



@dataclass
class ExportCluster:
    """Where scene tasks run: ``local`` starts Ray here, ``ray`` joins a cluster at ``address``,
    ``serial`` runs them in this process (no Ray; debugging and small runs)."""

    mode: str = "local"
    address: str = "auto"
    num_cpus: Optional[int] = None  # local: cores to use (default: all)
    max_in_flight: int = 0  # tasks submitted at once (0: twice the cluster's CPUs)
    max_retries: int = 2  # retries of a task whose worker died

    def __post_init__(self):
        require_choice(self.mode, "mode", ["local", "ray", "serial"])
        require(self.num_cpus is None or self.num_cpus >= 1, "num_cpus", f"must be >= 1, got {self.num_cpus}")
        require(self.max_in_flight >= 0, "max_in_flight", f"must be >= 0, got {self.max_in_flight}")
        require(self.max_retries >= 0, "max_retries", f"must be >= 0, got {self.max_retries}")


@dataclass
class ExportJob:
    run_dir: str = MISSING
    out_dir: str = MISSING
    bop: BopExportConfig = field(default_factory=BopExportConfig)
    cluster: ExportCluster = field(default_factory=ExportCluster)


ConfigStore.instance().store(name="export_schema", node=ExportJob)


def _run_serial(fn, args_list, bar, on_result):
    for args in args_list:
        try:
            result = fn(*args)
        except Exception as exc:  # a scene that cannot be written: report it, go on with the others
            result = {"shard_id": args[2], "error": f"{type(exc).__name__}: {exc}"}
        on_result(result)
        bar.update(1)


def _run_ray(fn, args_list, bar, on_result, cluster: ExportCluster):
    import ray

    if cluster.mode == "ray":
        ray.init(address=cluster.address, ignore_reinit_error=True, log_to_driver=False)
    else:
        ray.init(num_cpus=cluster.num_cpus, ignore_reinit_error=True, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    try:
        remote = ray.remote(max_retries=cluster.max_retries)(fn)
        in_flight = cluster.max_in_flight or 2 * int(ray.cluster_resources().get("CPU", 1))
        queue, pending = list(args_list), {}
        while queue or pending:
            while queue and len(pending) < in_flight:
                args = queue.pop(0)
                pending[remote.remote(*args)] = args[2]
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                shard_id = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # RayTaskError wraps the worker's exception
                    cause = getattr(exc, "cause", None) or exc
                    result = {"shard_id": shard_id, "error": f"{type(cause).__name__}: {cause}"}
                on_result(result)
                bar.update(1)
    finally:
        ray.shutdown()


def export(run_dir: str, out_dir: str, config: BopExportConfig, cluster: ExportCluster) -> dict:
    """Export (or continue exporting) the committed shards of ``run_dir`` into ``out_dir``; the summary."""
    store = RunStore(run_dir)
    try:
        manifest = store.manifest()
    except (FileNotFoundError, ValueError) as exc:
        raise JobFailed(str(exc)) from None
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    try:
        lock = ExportLock(root)
        lock.__enter__()
    except RuntimeError as exc:
        raise JobFailed(str(exc)) from None
    try:
        cleared = clear_partials(root)
        plan = plan_export(store, root, config)
        try:
            prepare_dataset(store, root, config, plan)
        except (ValueError, FileNotFoundError) as exc:  # another run's dataset; a variant not committed
            raise JobFailed(str(exc)) from None
        dataset_name = config.dataset_name or root.resolve().name
        date = utc_date(manifest.get("created", ""))
        args_list = [(store.url, str(root), shard_id, config, dataset_name, date) for shard_id in plan.todo]
        results, counters = [], {"frames": 0}

        def on_result(result):
            results.append(result)
            if "error" in result:
                tqdm.write(f"scene of shard {result['shard_id']} failed: {result['error']}")
            else:
                counters["frames"] += result["n_images"]

        with tqdm(total=len(args_list), desc="scenes", unit="scene", dynamic_ncols=True, mininterval=1.0) as bar:
            if cluster.mode == "serial" or not args_list:
                _run_serial(export_scene_task, args_list, bar, on_result)
            else:
                _run_ray(export_scene_task, args_list, bar, on_result, cluster)
        clear_partials(root, only_empty=True)
    finally:
        lock.__exit__(None, None, None)
    seconds = time.perf_counter() - start
    return {"out_dir": str(root), "exported": [r["shard_id"] for r in results if "error" not in r],
            "errors": {r["shard_id"]: r["error"] for r in results if "error" in r}, "already": plan.done,
            "left": plan.left, "frames": counters["frames"], "seconds": seconds, "cleared_partials": cleared,
            "models": len(plan.models)}


def export_scene_task(run_url: str, root: str, shard_id: int, config: BopExportConfig, dataset_name: str,
                      date: str) -> dict:
    """The unit of work (a Ray task, or called in-process): one committed shard -> one scene folder."""
    use_codec_threads(1)  # one task per core already
    return export_shard_from(run_url, Path(root), shard_id, config, dataset_name=dataset_name, date=date)


def summary_text(summary: dict) -> str:
    lines = [f"{summary['out_dir']}: exported {len(summary['exported'])} scene(s), {summary['frames']} frames in "
             f"{summary['seconds']:.1f} s; {len(summary['already'])} already complete"]
    if summary["cleared_partials"]:
        lines.append(f"removed {summary['cleared_partials']} half-written scene(s) of an interrupted export")
    if summary["left"]:
        lines.append(f"left out {len(summary['left'])} shard(s) not committed:")
        lines += [f"  shard {shard_id}: {why}" for shard_id, why in sorted(summary["left"].items())]
    return "\n".join(lines)


@hydra.main(config_path=CONF_DIR, config_name="export", version_base="1.3")
@entry_point
def main(cfg: DictConfig) -> None:
    config = stage_config(cfg, "bop", BopExportConfig)
    cluster = stage_config(cfg, "cluster", ExportCluster)
    summary = export(str(cfg.run_dir), str(cfg.out_dir), config, cluster)
    print(summary_text(summary))
    if summary["errors"]:
        lines = "\n".join(f"  shard {k}: {v}" for k, v in sorted(summary["errors"].items()))
        raise JobFailed(f"{len(summary['errors'])} scene(s) could not be exported (re-run to retry):\n{lines}")


if __name__ == "__main__":
    main()
