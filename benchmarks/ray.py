"""Ray Serve against the single-process service: throughput and p50/p99 of plan requests (frame
tokens, 3 rounds) at concurrency 1, 8 and 32 for ``dwam serve``, ``dwam serve --ray --replicas 1``
and ``--replicas 2`` (torch threads shared out so the replicas do not oversubscribe the cores),
one after the other in one run on 127.0.0.1; the latency Ray adds at concurrency 1.

    python benchmarks/ray.py [--checkpoint checkpoints/default] [--seconds 15]

Prints a table and writes benchmarks/results/ray.json.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import write_results  # noqa: E402
from benchmarks.service import Server  # noqa: E402
from service.loadtest import run_load  # noqa: E402

CONCURRENCY = (1, 8, 32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "default"))
    ap.add_argument("--seconds", type=float, default=15.0, help="per load point")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "ray.json"))
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    batching = ("--max-batch-size", "32", "--max-wait-ms", "5", "--queue-size", "256")
    setups = {
        "single process": batching,
        "ray, 1 replica": (*batching, "--ray", "--replicas", "1", "--threads-per-replica", str(cores)),
        "ray, 2 replicas": (*batching, "--ray", "--replicas", "2", "--threads-per-replica", str(max(1, cores // 2))),
    }
    result: dict = {
        "hardware": {"machine": platform.machine(), "cpus": cores, "python": platform.python_version()},
        "checkpoint": args.checkpoint,
        "seconds_per_point": args.seconds,
        "load": {},
    }
    for name, flags in setups.items():
        srv = Server(args.checkpoint, *flags, ready_timeout=300)
        try:
            asyncio.run(run_load(srv.url, "plan", 3.0, concurrency=8))  # warm
            for conc in CONCURRENCY:
                res = asyncio.run(run_load(srv.url, "plan", args.seconds, concurrency=conc))
                result["load"][f"{name} @ {conc}"] = res["routes"]["plan"]
        finally:
            srv.stop()
    load = result["load"]
    result["ray_1_over_single_at_32"] = (
        load["ray, 1 replica @ 32"]["throughput_rps"] / load["single process @ 32"]["throughput_rps"]
    )
    result["ray_2_over_ray_1_at_32"] = (
        load["ray, 2 replicas @ 32"]["throughput_rps"] / load["ray, 1 replica @ 32"]["throughput_rps"]
    )
    result["ray_added_p50_ms_at_1"] = load["ray, 1 replica @ 1"]["p50_ms"] - load["single process @ 1"]["p50_ms"]
    print(f"\n{'setup':18} {'conc':>5} {'req/s':>8} {'p50 ms':>8} {'p99 ms':>8}  errors")
    for key, v in load.items():
        name, conc = key.split(" @ ")
        print(
            f"{name:18} {conc:>5} {v['throughput_rps']:8.1f} {v['p50_ms']:8.1f} {v['p99_ms']:8.1f}  "
            f"{v['errors'] or '-'}"
        )
    print(
        f"\nRay with 1 replica / single process at concurrency 32: {result['ray_1_over_single_at_32']:.2f}x; "
        f"2 replicas / 1: {result['ray_2_over_ray_1_at_32']:.2f}x; "
        f"Ray adds {result['ray_added_p50_ms_at_1']:.1f} ms p50 at concurrency 1"
    )
    write_results(args.out, result)


if __name__ == "__main__":
    main()
