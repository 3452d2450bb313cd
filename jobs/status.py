"""``forge-status RUN``: committed / failed (with reasons) / pending shards, frames, bytes, throughput."""
from __future__ import annotations

import argparse
import json
import sys

from storage.runstore import RunStore


def format_status(status: dict) -> str:
    lines = [f"run {status['run']}",
             f"  shards     {status['committed']}/{status['shards']} committed, {len(status['failed'])} failed, "
             f"{len(status['pending'])} pending",
             f"  frames     {status['frames']}",
             f"  bytes      {status['bytes'] / 1e6:.1f} MB ({status['bytes'] / max(status['frames'], 1) / 1e6:.2f} MB/frame)",
             f"  throughput {status['frames_per_task_second']:.2f} frames per task-second"]
    for shard_id, reason in sorted(status["failed"].items()):
        lines.append(f"  failed shard {shard_id}: {reason}")
    if status["pending"]:
        shown = ", ".join(str(s) for s in status["pending"][:20])
        lines.append(f"  pending: {shown}{' ...' if len(status['pending']) > 20 else ''}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="forge-status", description=__doc__)
    parser.add_argument("run", help="run directory (path or fsspec URL)")
    parser.add_argument("--json", action="store_true", help="print the status as JSON")
    args = parser.parse_args(argv)
    store = RunStore(args.run)
    try:
        status = store.status()
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps(status, indent=1) if args.json else format_status(status))
    sys.exit(1 if status["failed"] else 0)


if __name__ == "__main__":
    main()
