"""What the serving layer itself costs: the service's CPU time per plan request with the model
stubbed (each batch answered with one real plan result, computed once), under a closed-loop load
from another process, so that HTTP, validation, queueing and JSON are all that is measured.

    python benchmarks/serving_cost.py [--checkpoint checkpoints/default] [--concurrency 32] [--seconds 15]

Prints the figure and writes benchmarks/results/serving_cost.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import uvicorn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks import write_results  # noqa: E402
from benchmarks.service import free_port  # noqa: E402
from service.app import create_app  # noqa: E402
from service.client import Client  # noqa: E402
from service.runner import ModelRunner  # noqa: E402
from service.server import uvicorn_config  # noqa: E402
from service.settings import Settings  # noqa: E402


class StubbedRunner(ModelRunner):
    """The real runner for the batch's first item once; every later item gets that result."""

    result = None

    def _run(self, kind, items, cancelled):
        if self.result is None:
            self.result = super()._run(kind, items[:1], cancelled)[0]
        return [self.result] * len(items)


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=str(ROOT / "checkpoints" / "default"))
    ap.add_argument("--concurrency", type=int, default=32)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "serving_cost.json"))
    args = ap.parse_args()
    settings = Settings(checkpoint=args.checkpoint)
    app = create_app(settings, StubbedRunner(args.checkpoint, "cpu", "auto", settings.max_pass_rows))
    port = free_port()
    server = uvicorn.Server(uvicorn_config(app, settings, host="127.0.0.1", port=port, log_level="warning"))
    threading.Thread(target=server.run, daemon=True).start()
    url = f"http://127.0.0.1:{port}"
    with Client(url) as c:
        while not (server.started and c.ready()):
            time.sleep(0.05)
    # the load from a process of its own, so only the server's CPU is counted here
    load = load_elsewhere(url, args.concurrency, args.seconds)
    server.should_exit = True
    plan = load["routes"]["plan"]
    result = {
        "hardware": {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "checkpoint": args.checkpoint,
        "concurrency": args.concurrency,
        "requests": plan["ok"],
        "throughput_rps": plan["throughput_rps"],
        "server_cpu_s": load["server_cpu_s"],
        "server_cpu_ms_per_request": load["server_cpu_s"] * 1e3 / max(1, plan["ok"]),
    }
    print(
        f"model stubbed, concurrency {args.concurrency}: {plan['ok']} plans at {plan['throughput_rps']:.1f} req/s, "
        f"the server's CPU {result['server_cpu_ms_per_request']:.2f} ms per plan"
    )
    write_results(args.out, result)


def load_elsewhere(url: str, concurrency: int, seconds: float) -> dict:
    """``dwam loadtest`` in a process of its own; its results with this process's CPU seconds meanwhile."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "load.json"
        before = cpu_s()
        cmd = [sys.executable, "-m", "service.cli", "loadtest", "--url", url, "--concurrency", str(concurrency)]
        cmd += ["--duration", str(seconds), "--out", str(out)]
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        spent = cpu_s() - before
        return {**json.loads(out.read_text()), "server_cpu_s": spent}


if __name__ == "__main__":
    main()
