"""Overload, heavy work and memory, against real servers on 127.0.0.1 (the default settings):

- admission: with the plan queue kept full (``--queue-size 4``, slow plans from 16 clients that
  back off 50 ms when refused), how fast a plan with PNG frames (``examples/highway-dense``) gets
  its 429, at the client and in the server's Server-Timing;

- the heavy burst: ``--heavy`` surprise requests with ``--counterfactuals`` each arrive together,
  and light plans with a 2 s deadline arrive every 0.25 s behind them; how many plans meet their
  deadline, what the surprises get, the server's RSS at its peak and once idle again;
- the soak: ``--soak`` seconds of mixed plan / imagine / surprise load at concurrency 4, the RSS
  sampled every second, its mean over the last minute against the first, and the answers of
  every minute (a server slowing down over the run shows there).

    python benchmarks/overload.py [--checkpoint checkpoints/default] [--soak 600]

Prints tables and writes benchmarks/results/overload.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import platform
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import write_results  # noqa: E402
from benchmarks.service import Server, sample_rss  # noqa: E402
from service.loadclient import Client, HTTPError  # noqa: E402
from service.loadtest import run_load, synthetic_bodies  # noqa: E402

FILLER_BACKOFF_S = 0.05  # a filler refused waits this long before it tries again
MODE_FLAGS = {"thread": (), "process": ("--model-process",)}  # the model on the server's thread, or not
ADMISSION = {"thread": "admission", "process": "admission_model_process"}  # their keys in the results


def _fill(url: str, body: dict, clients: int, stop) -> None:
    """In a process of its own: ``clients`` closed-loop clients sending ``body`` until ``stop`` is
    set, each backing off ``FILLER_BACKOFF_S`` on a 429, as a client told to retry later would."""

    async def run() -> None:
        data = json.dumps(body).encode()
        async with Client(url, timeout=120) as c:

            async def filler():
                while not stop.is_set():
                    try:
                        refused = (await c.post("/v1/plan", data)).status == 429
                    except HTTPError:
                        refused = True
                    if refused:
                        await asyncio.sleep(FILLER_BACKOFF_S)

            await asyncio.gather(*(filler() for _ in range(clients)))

    asyncio.run(run())


async def admission(url: str, probes: int) -> dict:
    """Keep the plan queue full with slow plans from 16 clients; time ``probes`` PNG-frame plans
    (client-side, and the server's own ``total`` from Server-Timing). The fillers run in a process
    of their own and back off ``FILLER_BACKOFF_S`` on a 429: sharing the probe's event loop, their
    large answers would be parsed between the probe's send and its receive, and retrying in a busy
    loop they would keep the server answering their own refusals; the probe's figure would measure
    them."""
    body = json.loads((ROOT / "examples" / "highway-dense" / "plan.json").read_text())
    slow = {**body, "options": {"rounds": 10, "n_samples": 16}}
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    fillers = ctx.Process(target=_fill, args=(url, slow, 16, stop), daemon=True)
    fillers.start()
    try:
        await asyncio.sleep(5.0)
        refused, server_ms, answered = [], [], 0
        data = json.dumps(body).encode()
        async with Client(url, timeout=120) as probe:
            for _ in range(probes):
                t = time.perf_counter()
                r = await probe.post("/v1/plan", data)
                if r.status == 429:
                    refused.append(time.perf_counter() - t)
                    server_ms.append(server_total_ms(r.headers.get("server-timing", "")))
                else:
                    answered += 1
                await asyncio.sleep(0.02)
    finally:
        stop.set()
        fillers.join(timeout=150)
        if fillers.is_alive():
            fillers.terminate()
    ms = np.array(refused) * 1e3
    return {
        "probes": probes,
        "refused": len(refused),
        "answered": answered,
        "p50_ms": float(np.percentile(ms, 50)) if len(ms) else None,
        "p99_ms": float(np.percentile(ms, 99)) if len(ms) else None,
        "server_p99_ms": float(np.percentile(server_ms, 99)) if server_ms else None,
        "filler_backoff_s": FILLER_BACKOFF_S,
        "fillers": "16 clients in a process of their own",
    }


def server_total_ms(header: str) -> float:
    """The ``total`` of a Server-Timing header (ms): the server's own time on the request."""
    for part in header.split(","):
        name, _, dur = part.strip().partition(";dur=")
        if name == "total":
            return float(dur)
    return float("nan")


def _by_status(answers: list[tuple[int, float]]) -> dict[str, int]:
    """How many of (status, seconds) answers had each status."""
    return {str(s): n for s, n in sorted(Counter(status for status, _ in answers).items())}


async def heavy_burst(url: str, heavy: int, counterfactuals: int, plans: int) -> dict:
    """``heavy`` surprises at once, then a light plan (deadline 2 s) every 0.25 s."""
    async with Client(url, timeout=120) as c:
        bodies = synthetic_bodies((await c.get("/v1/model")).json())
        offsets = np.linspace(-3.0, 3.0, counterfactuals).round(3).tolist()
        surprise = json.dumps({**bodies["surprise"], "lateral_offsets": offsets}).encode()
        plan = json.dumps({**bodies["plan"], "deadline_ms": 2000}).encode()

        async def timed(route: str, data: bytes) -> tuple[int, float]:
            t = time.perf_counter()
            r = await c.post(f"/v1/{route}", data)
            return r.status, time.perf_counter() - t

        heavy_tasks = [asyncio.create_task(timed("surprise", surprise)) for _ in range(heavy)]
        plan_tasks = []
        for _ in range(plans):
            await asyncio.sleep(0.25)
            plan_tasks.append(asyncio.create_task(timed("plan", plan)))
        h = await asyncio.gather(*heavy_tasks)
        p = await asyncio.gather(*plan_tasks)
    return {
        "heavy": heavy,
        "counterfactuals": counterfactuals,
        "heavy_status": _by_status(h),
        "heavy_seconds_max": max(t for _, t in h),
        "plans": plans,
        "plans_ok": sum(1 for s, _ in p if s == 200),
        "plan_status": _by_status(p),
        "plan_p50_ms": float(np.median([t for _, t in p]) * 1e3),
        "plan_max_ms": float(max(t for _, t in p) * 1e3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "default"))
    ap.add_argument("--heavy", type=int, default=8, help="surprise requests in the burst")
    ap.add_argument("--counterfactuals", type=int, default=32, help="lateral offsets per surprise")
    ap.add_argument("--plans", type=int, default=40, help="light plans behind the burst, one every 0.25 s")
    ap.add_argument("--soak", type=float, default=300.0, help="seconds of mixed load at concurrency 4")
    ap.add_argument("--probes", type=int, default=200, help="plans sent to the full queue")
    ap.add_argument(
        "--admission-only", action="store_true", help="the admission part alone (to overload-admission.json)"
    )
    ap.add_argument(
        "--modes",
        nargs="+",
        default=["thread"],
        choices=["thread", "process"],
        help="admission against each: the model on a thread of the server, or in a worker process",
    )
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "overload.json"))
    args = ap.parse_args()
    result: dict = {
        "hardware": {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "checkpoint": args.checkpoint,
    }
    for mode in args.modes:
        full = Server(args.checkpoint, "--queue-size", "4", *MODE_FLAGS[mode])
        try:
            result[ADMISSION[mode]] = asyncio.run(admission(full.url, args.probes))
        finally:
            full.stop()
    if args.admission_only:
        write_results(Path(args.out).with_name("overload-admission.json"), result)
        for mode in args.modes:
            a = result[ADMISSION[mode]]
            print(
                f"admission ({mode}): p50 {a['p50_ms']:.1f} ms, p99 {a['p99_ms']:.1f} ms, "
                f"server p99 {a['server_p99_ms']:.2f} ms"
            )
        return
    if "thread" not in args.modes:
        raise SystemExit("the burst and the soak run on the default server: give --modes thread too")
    srv = Server(args.checkpoint)
    rss: list = []
    stop = threading.Event()
    sampler = threading.Thread(target=sample_rss, args=(srv, stop, rss, 0.25), daemon=True)
    sampler.start()
    try:
        time.sleep(3.0)
        idle_before = srv.rss_mib()
        t0 = len(rss)
        burst = asyncio.run(heavy_burst(srv.url, args.heavy, args.counterfactuals, args.plans))
        burst["rss_peak_mib"] = max(r for _, r in rss[t0:])
        time.sleep(5.0)  # idle: past idle_trim_s
        burst["rss_idle_before_mib"], burst["rss_idle_after_mib"] = idle_before, srv.rss_mib()
        result["burst"] = burst
        if args.soak > 0:
            t0 = len(rss)
            res = asyncio.run(run_load(srv.url, "mixed", args.soak, concurrency=4))
            per_s = [r for _, r in rss[t0:]][::4]
            result["soak"] = {
                "seconds": args.soak,
                "routes": res["routes"],
                "ok_per_minute": res["ok_per_minute"],
                "rss_first_min_mib": float(np.mean(per_s[:60])),
                "rss_last_min_mib": float(np.mean(per_s[-60:])),
                "rss_max_mib": float(max(per_s)),
                "rss_every_minute_mib": [float(np.mean(per_s[k : k + 60])) for k in range(0, len(per_s), 60)],
            }
            result["soak"]["last_over_first"] = result["soak"]["rss_last_min_mib"] / result["soak"]["rss_first_min_mib"]
    finally:
        stop.set()
        sampler.join()
        srv.stop()
    a = result["admission"]
    print(
        f"\nadmission, the plan queue full: {a['refused']} of {a['probes']} PNG-frame plans refused (429), "
        f"p50 {a['p50_ms']:.1f} ms, p99 {a['p99_ms']:.1f} ms (server-side p99 {a['server_p99_ms']:.2f} ms); "
        f"{a['answered']} answered"
    )
    b = result["burst"]
    print(f"\nheavy burst: {b['heavy']} surprises x {b['counterfactuals']} counterfactuals, {b['plans']} plans behind")
    print(f"  surprises: {b['heavy_status']}, the last answered after {b['heavy_seconds_max']:.1f} s")
    print(
        f"  plans (2 s deadline): {b['plans_ok']} of {b['plans']} answered ({b['plan_status']}), "
        f"p50 {b['plan_p50_ms']:.0f} ms, max {b['plan_max_ms']:.0f} ms"
    )
    print(
        f"  RSS idle {b['rss_idle_before_mib']:.0f} MiB, peak {b['rss_peak_mib']:.0f} MiB, "
        f"idle again {b['rss_idle_after_mib']:.0f} MiB"
    )
    if "soak" in result:
        s = result["soak"]
        print(f"\nmixed soak {s['seconds']:.0f} s at concurrency 4:")
        print(f"{'route':9} {'ok':>6} {'req/s':>7} {'p50 ms':>8} {'p99 ms':>8}  errors")
        for route, v in s["routes"].items():
            print(
                f"{route:9} {v['ok']:6d} {v['throughput_rps']:7.2f} {v['p50_ms'] or 0:8.0f} "
                f"{v['p99_ms'] or 0:8.0f}  {v['errors'] or '-'}"
            )
        print(f"  answers per minute: {', '.join(str(n) for n in s['ok_per_minute'])}")
        minutes = ", ".join(f"{m:.0f}" for m in s["rss_every_minute_mib"])
        print(
            f"  RSS per minute (MiB): {minutes}; last / first minute {s['last_over_first']:.3f}, "
            f"max {s['rss_max_mib']:.0f} MiB"
        )
    write_results(args.out, result)


if __name__ == "__main__":
    main()
