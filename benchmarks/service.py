"""Service benchmark: direct engine call against HTTP at batch 1, and dynamic batching on against
off at concurrency 1, 8 and 32, all in one run against real servers on 127.0.0.1; the server's
RSS is sampled throughout (a long mixed soak is ``benchmarks/overload.py``), and its processes' CPU
time per answered request is taken at each load point (what the serving layer costs on top of the
model, against the LitServe wrapper's with ``--peer``).

    python benchmarks/service.py [--checkpoint checkpoints/default] [--seconds 15] [--peer]

Prints tables and writes benchmarks/results/service.json.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import write_results  # noqa: E402
from model_core.checkpoint import read_config  # noqa: E402
from service.loadclient import Client  # noqa: E402
from service.loadtest import run_load, synthetic_bodies  # noqa: E402


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Server:
    """``dwam serve`` (or, with ``script``, another server taking --checkpoint and --port) in a
    subprocess on 127.0.0.1, once its /readyz answers 200."""

    def __init__(self, checkpoint: str, *flags: str, ready_timeout: float = 120.0, script: str | None = None) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        head = (
            [sys.executable, script]
            if script
            else [sys.executable, "-m", "service.cli", "serve", "--log-level", "warning"]
        )
        cmd = [*head, "--checkpoint", checkpoint, "--port", str(self.port), *flags]
        # its own process group: stop() also ends what it spawned (LitServe's workers, Ray's processes)
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
        )
        deadline = time.time() + ready_timeout
        while time.time() < deadline:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError("server did not become ready")

    def _group(self) -> list[list[str]]:
        """The /proc stat fields of the server's processes (its process group: a model worker,
        LitServe's API and worker processes, Ray's)."""
        out = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:  # a process that ended meanwhile
                continue
            if int(fields[2]) == self.proc.pid:  # pgrp: the session's leader started it
                out.append(fields)
        return out

    def rss_mib(self) -> float:
        """The resident memory of the server's processes together."""
        pages = sum(int(f[21]) for f in self._group())  # rss, in pages
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20 if pages else float("nan")

    def cpu_s(self) -> float:
        """CPU seconds (user + system) of the server's processes so far."""
        return sum(int(f[11]) + int(f[12]) for f in self._group()) / os.sysconf("SC_CLK_TCK")

    def load(self, conc: int, seconds: float, body: dict | None = None) -> dict:
        """A closed-loop plan load at this concurrency; the route's figures with the server's CPU
        milliseconds per answered request."""
        cpu = self.cpu_s()
        res = asyncio.run(run_load(self.url, "plan", seconds, concurrency=conc, body=body))["routes"]["plan"]
        return {**res, "server_cpu_ms_per_request": (self.cpu_s() - cpu) * 1e3 / max(1, res["ok"])}

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)  # anything of its group still running
        except ProcessLookupError:
            pass
        self.proc.wait()


def direct_vs_http(checkpoint: str, server: Server, n: int) -> dict:
    from model_core import PlanOptions, Scene, load_checkpoint

    body = synthetic_bodies(httpx.get(server.url + "/v1/model").json())["plan"]
    eng = load_checkpoint(checkpoint)
    s = body["scene"]
    scene = Scene(
        velocity=tuple(s["ego"]["velocity"]),
        acceleration=tuple(s["ego"]["acceleration"]),
        command=s["command"],
        frame_tokens=np.array(s["frame_tokens"]),
    )
    opts = PlanOptions(rounds=body["options"]["rounds"])
    for _ in range(3):
        eng.plan([scene], opts)
    direct = []
    for _ in range(n):
        t = time.perf_counter()
        eng.plan([scene], opts)
        direct.append(time.perf_counter() - t)
    batch32 = []  # the engine's own throughput on the same request at the batch the server forms at 32
    for _ in range(5):
        t = time.perf_counter()
        eng.plan([scene] * 32, [opts] * 32)
        batch32.append(32 / (time.perf_counter() - t))
    del eng
    http = asyncio.run(sequential_plans(server.url, json.dumps(body).encode(), n))
    d, h = 1e3 * np.median(direct), 1e3 * np.median(http)
    return {
        "direct_p50_ms": d,
        "http_p50_ms": h,
        "http_overhead_ms": h - d,
        "requests": n,
        "engine_batch32_rps": float(np.median(batch32)),
    }


async def sequential_plans(url: str, body: bytes, n: int) -> list[float]:
    """Seconds of each of ``n`` plans sent one after the other (after 3 not timed)."""
    times = []
    async with Client(url, timeout=60) as c:
        for i in range(n + 3):
            t = time.perf_counter()
            r = await c.post("/v1/plan", body)
            assert r.status == 200, r.status
            if i >= 3:
                times.append(time.perf_counter() - t)
    return times


def sample_rss(server: Server, stop: threading.Event, out: list, every: float = 1.0) -> None:
    while not stop.is_set():
        out.append((time.time(), server.rss_mib()))
        stop.wait(every)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "default"))
    ap.add_argument("--seconds", type=float, default=15.0, help="per load point")
    ap.add_argument("--requests", type=int, default=40, help="sequential requests for direct vs HTTP")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "service.json"))
    ap.add_argument("--peer", action="store_true", help="also the LitServe wrapper (the bench extra)")
    args = ap.parse_args()
    result: dict = {
        "hardware": {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "checkpoint": args.checkpoint,
    }
    # "on": the peer's batching (32 scenes, 5 ms); "defaults": the service's own settings (16 scenes:
    # at concurrency 32 one batch runs while the callers of the last one come back); "off": none
    servers = {
        "on": ("--max-batch-size", "32", "--max-wait-ms", "5", "--queue-size", "256"),
        "defaults": ("--queue-size", "256"),
        "process": ("--queue-size", "256", "--model-process"),  # the defaults, the model in a worker process
        "off": ("--no-batching", "--queue-size", "256"),
    }
    load: dict = {}
    if args.peer:  # the LitServe wrapper of our engine, the same load, in this run
        peer = Server(args.checkpoint, script=str(ROOT / "benchmarks" / "litserve_peer.py"), ready_timeout=300)
        body = synthetic_bodies({"config": read_config(args.checkpoint)[0].to_dict()})["plan"]  # no /v1/model there
        try:
            for conc in (1, 8, 32):
                load[f"litserve-{conc}"] = peer.load(conc, args.seconds, body)
        finally:
            peer.stop()
    for mode, flags in servers.items():
        srv = Server(args.checkpoint, *flags)
        rss: list = []
        stop = threading.Event()
        sampler = threading.Thread(target=sample_rss, args=(srv, stop, rss), daemon=True)
        sampler.start()
        try:
            if mode == "on":
                result["direct_vs_http"] = direct_vs_http(args.checkpoint, srv, args.requests)
            for conc in (1, 8, 32):
                load[f"{mode}-{conc}"] = srv.load(conc, args.seconds)
        finally:
            stop.set()
            sampler.join()
            srv.stop()
        result[f"rss_batching_{mode}_max_mib"] = max(r for _, r in rss)
    result["load"] = load
    on32, off32 = load["on-32"]["throughput_rps"], load["off-32"]["throughput_rps"]
    result["batching_gain_at_32"] = on32 / off32
    if args.peer:
        result["ours_over_litserve"] = {
            c: load[f"on-{c}"]["throughput_rps"] / load[f"litserve-{c}"]["throughput_rps"] for c in (1, 8, 32)
        }
    result["p99_over_p50_at_8"] = load["on-8"]["p99_ms"] / load["on-8"]["p50_ms"]
    d = result["direct_vs_http"]
    result["service_over_engine_at_32"] = on32 / d["engine_batch32_rps"]
    result["defaults_over_engine_at_32"] = load["defaults-32"]["throughput_rps"] / d["engine_batch32_rps"]
    result["process_over_defaults"] = {
        c: load[f"process-{c}"]["throughput_rps"] / load[f"defaults-{c}"]["throughput_rps"] for c in (1, 8, 32)
    }
    if args.peer:
        result["defaults_over_litserve"] = {
            c: load[f"defaults-{c}"]["throughput_rps"] / load[f"litserve-{c}"]["throughput_rps"] for c in (1, 8, 32)
        }
    print(
        f"\ndirect engine p50 {d['direct_p50_ms']:.1f} ms, HTTP p50 {d['http_p50_ms']:.1f} ms, "
        f"HTTP adds {d['http_overhead_ms']:.1f} ms; the engine at batch 32 {d['engine_batch32_rps']:.1f} plans/s, "
        f"the service at concurrency 32 {result['service_over_engine_at_32']:.2f}x of it "
        f"({result['defaults_over_engine_at_32']:.2f}x with its default settings)"
    )
    print(f"\n{'batching':9} {'conc':>5} {'req/s':>8} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8} {'CPU ms':>7}  errors")
    for key, v in load.items():
        mode, conc = key.split("-")
        print(
            f"{mode:9} {conc:>5} {v['throughput_rps']:8.1f} {v['p50_ms']:8.1f} {v['p95_ms']:8.1f} "
            f"{v['p99_ms']:8.1f} {v['server_cpu_ms_per_request']:7.1f}  {v['errors'] or '-'}"
        )
    print(
        f"\nbatching on / off at concurrency 32: {result['batching_gain_at_32']:.2f}x; "
        f"p99/p50 at concurrency 8: {result['p99_over_p50_at_8']:.2f}"
    )
    if args.peer:
        ratios = ", ".join(f"{r:.2f}x at {c}" for c, r in result["ours_over_litserve"].items())
        print(f"ours / the LitServe wrapper (req/s): {ratios}")
        ratios = ", ".join(f"{r:.2f}x at {c}" for c, r in result["defaults_over_litserve"].items())
        print(f"ours with its default settings / the LitServe wrapper (req/s): {ratios}")
    ratios = ", ".join(f"{r:.2f}x at {c}" for c, r in result["process_over_defaults"].items())
    print(f"the model in a worker process / in the server's process, default settings (req/s): {ratios}")
    print(
        f"server RSS max: batching on {result['rss_batching_on_max_mib']:.0f} MiB, "
        f"off {result['rss_batching_off_max_mib']:.0f} MiB, "
        f"the model in a worker process {result['rss_batching_process_max_mib']:.0f} MiB (both processes)"
    )
    write_results(args.out, result)


if __name__ == "__main__":
    main()
