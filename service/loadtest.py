"""Load test against a running server: closed loop (fixed concurrency) or open loop (fixed
arrival rate), per-route throughput and p50/p95/p99, errors by status; stops by itself.

    dwam loadtest --url http://127.0.0.1:8000 --concurrency 8 --duration 30 [--route plan]
    dwam loadtest --url http://127.0.0.1:8000 --rate 20 --duration 30 --out results.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from .loadclient import Client, HTTPError

ROUTES = ("plan", "imagine", "surprise")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--route", default="plan", choices=[*ROUTES, "mixed"])
    p.add_argument("--concurrency", type=int, default=8, help="closed loop: requests kept in flight")
    p.add_argument("--rate", type=float, default=None, help="open loop: requests per second (overrides concurrency)")
    p.add_argument("--duration", type=float, default=20.0, help="seconds")
    p.add_argument("--body", default=None, help="request body JSON for the route (default: a synthetic scene)")
    p.add_argument("--api-key", default=None)
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--out", default=None, help="write the results as JSON")


def synthetic_bodies(model: dict) -> dict[str, dict]:
    cfg = model["config"]
    rng = np.random.default_rng(0)
    tokens = rng.integers(
        0,
        cfg["codebook_size"],
        (cfg["n_context_frames"], cfg["image_height"] // cfg["patch_size"] * (cfg["image_width"] // cfg["patch_size"])),
    ).tolist()
    scene = {
        "frame_tokens": tokens,
        "ego": {"velocity": [12.0, 0.0], "acceleration": [0.2, 0.0]},
        "command": "straight",
    }
    return {
        "plan": {"scene": scene, "options": {"rounds": 3}},
        "imagine": {
            "scene": scene,
            "actions": {"accelerations": [[0.0, 0.0]] * cfg["n_action_tokens"]},
            "return_frames": False,
            "return_tokens": True,
        },
        "surprise": {
            "scene": scene,
            "factual": {"accelerations": [[0.0, 0.0]] * cfg["n_action_tokens"]},
            "lateral_offsets": [-2.0, 2.0],
        },
    }


class Recorder:
    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.latency: dict[str, list[float]] = defaultdict(list)
        self.status: dict[str, Counter] = defaultdict(Counter)
        self.server: dict[str, list[float]] = defaultdict(list)
        self.answered_at: list[float] = []  # seconds from the start at which each 200 came back

    def add(self, route: str, status: int, seconds: float, server_timing: str | None) -> None:
        self.status[route][status] += 1
        if status == 200:
            self.latency[route].append(seconds)
            self.answered_at.append(time.perf_counter() - self.start)
            for part in (server_timing or "").split(","):
                name, _, dur = part.strip().partition(";dur=")
                if name == "compute" and dur:
                    self.server[route].append(float(dur) / 1e3)

    def summary(self, elapsed: float) -> dict:
        out = {}
        for route in sorted(self.status):
            lat = np.array(self.latency[route]) * 1e3
            ok = len(lat)
            out[route] = {
                "requests": int(sum(self.status[route].values())),
                "ok": ok,
                "throughput_rps": ok / elapsed,
                "p50_ms": float(np.percentile(lat, 50)) if ok else None,
                "p95_ms": float(np.percentile(lat, 95)) if ok else None,
                "p99_ms": float(np.percentile(lat, 99)) if ok else None,
                "server_compute_p50_ms": float(np.median(self.server[route]) * 1e3) if self.server[route] else None,
                "errors": {str(k): v for k, v in self.status[route].items() if k != 200},
            }
        return out

    def ok_per_minute(self, elapsed: float) -> list[int]:
        """Answers (200) in each minute of the run, every route together; a last part-minute is
        left out. A server that slows down over a long run shows it here."""
        counts = np.bincount(np.asarray(self.answered_at, dtype=np.int64) // 60, minlength=int(elapsed // 60))
        return counts[: int(elapsed // 60)].tolist()


async def _one(client: Client, route: str, body: bytes, rec: Recorder) -> None:
    t = time.perf_counter()
    try:
        r = await client.post(f"/v1/{route}", body)
        rec.add(route, r.status, time.perf_counter() - t, r.headers.get("server-timing"))
    except HTTPError as e:
        rec.add(route, -1, time.perf_counter() - t, None)
        rec.status[route][type(e.__cause__ or e).__name__] += 1
        rec.status[route][-1] -= 1


async def run_load(
    url: str,
    route: str,
    duration: float,
    concurrency: int = 8,
    rate: float | None = None,
    body: dict | None = None,
    api_key: str | None = None,
    timeout: float = 60.0,
    progress: bool = False,
) -> dict:
    """Run the load for ``duration`` s; with ``progress`` a live line on stderr (``Progress``).
    Each route's body is encoded once; requests go over ``service.loadclient``'s keep-alive
    connections, so the generator's own cost stays small beside the server's."""
    headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    async with Client(url, headers, timeout) as client:
        if body is not None:
            bodies = {route: body}
        else:
            bodies = synthetic_bodies((await client.get("/v1/model")).json())
        encoded = {r: json.dumps(b).encode() for r, b in bodies.items()}
        routes = list(ROUTES) if route == "mixed" else [route]
        rec = Recorder()
        rnd = random.Random(0)
        start = rec.start
        end = start + duration
        reporter = asyncio.create_task(Progress(rec, start, duration).run()) if progress else None
        if rate is None:

            async def worker():
                while time.perf_counter() < end:
                    r = rnd.choice(routes)
                    await _one(client, r, encoded[r], rec)

            await asyncio.gather(*(worker() for _ in range(concurrency)))
        else:
            tasks = set()
            t_next = start
            while t_next < end:
                await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
                r = rnd.choice(routes)
                task = asyncio.create_task(_one(client, r, encoded[r], rec))
                tasks.add(task)
                task.add_done_callback(tasks.discard)
                t_next += rnd.expovariate(rate)
            if tasks:
                await asyncio.gather(*tasks)
        elapsed = time.perf_counter() - start
        if reporter is not None:
            reporter.cancel()
            Progress(rec, start, duration).line(final=True)
    return {
        "url": url,
        "mode": "open" if rate else "closed",
        "concurrency": None if rate else concurrency,
        "rate": rate,
        "duration_s": elapsed,
        "routes": rec.summary(elapsed),
        "ok_per_minute": rec.ok_per_minute(elapsed),
    }


class Progress:
    """A live line on stderr: elapsed, requests done, req/s, errors; redrawn in place on a
    terminal every 0.5 s, else a line every 5 s (a log file stays readable)."""

    def __init__(self, rec: Recorder, start: float, duration: float) -> None:
        self.rec, self.start, self.duration = rec, start, duration
        self.tty = sys.stderr.isatty()

    def line(self, final: bool = False) -> None:
        elapsed = time.perf_counter() - self.start
        done = sum(sum(c.values()) for c in self.rec.status.values())
        errors = sum(n for c in self.rec.status.values() for k, n in c.items() if k != 200)
        text = (
            f"{min(elapsed, self.duration):5.1f}/{self.duration:.0f} s  {done} requests  "
            f"{done / max(elapsed, 1e-9):.1f} req/s  {errors} errors"
        )
        end = "\n" if final or not self.tty else ""
        print(("\r" if self.tty else "") + text, end=end, file=sys.stderr, flush=True)

    async def run(self) -> None:
        while True:
            await asyncio.sleep(0.5 if self.tty else 5.0)
            self.line()


def print_summary(res: dict) -> None:
    mode = f"rate {res['rate']}/s" if res["mode"] == "open" else f"concurrency {res['concurrency']}"
    print(f"{res['url']}  {mode}  {res['duration_s']:.1f} s")
    print(f"{'route':10} {'ok':>6} {'req/s':>8} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8}  errors")
    for route, v in res["routes"].items():
        f = lambda x: f"{x:8.1f}" if x is not None else "       -"  # noqa: E731
        print(
            f"{route:10} {v['ok']:6d} {v['throughput_rps']:8.1f} {f(v['p50_ms'])} {f(v['p95_ms'])} "
            f"{f(v['p99_ms'])}  {v['errors'] or '-'}"
        )
    if len(res.get("ok_per_minute", [])) > 1:
        print(f"answers per minute: {', '.join(str(n) for n in res['ok_per_minute'])}")


async def main(args) -> int:
    if args.body and args.route == "mixed":
        print("dwam loadtest: --body is one route's body; give --route plan, imagine or surprise", file=sys.stderr)
        return 2
    body = json.loads(Path(args.body).read_text()) if args.body else None
    res = await run_load(
        args.url, args.route, args.duration, args.concurrency, args.rate, body, args.api_key, args.timeout, True
    )
    print_summary(res)
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1))
    return 0
