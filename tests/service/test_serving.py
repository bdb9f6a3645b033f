"""Overload, deadlines, readiness, errors, auth and graceful shutdown, against real servers."""

import concurrent.futures
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from model_core import ModelConfig
from service.runner import ModelRunner

from .conftest import free_port, scene_body, start_server

CFG = ModelConfig.from_name("test")
ROOT = Path(__file__).resolve().parents[2]


class SlowRunner(ModelRunner):
    """The real runner, with each batch taking at least 0.25 s."""

    def run(self, kind, items, cancelled=None):
        time.sleep(0.25)
        return super().run(kind, items, cancelled)


class FailingRunner(ModelRunner):
    def run(self, kind, items, cancelled=None):
        raise RuntimeError("/secret/path/weights.bin exploded")


class BlockedLoadRunner(ModelRunner):
    release = threading.Event()

    def load(self):
        self.release.wait(30)
        return super().load()


def _plan(url, k=0, **kw):
    return httpx.post(url + "/v1/plan", json={"scene": scene_body(CFG, k), **kw}, timeout=60)


def test_full_queue_gives_429_quickly_and_nothing_accepted_is_lost(checkpoint):
    """2x the queue capacity at once: every request answered, 200s for the accepted, fast 429s with
    Retry-After for the rest."""
    srv = start_server(checkpoint, SlowRunner, queue_size=4, max_batch_size=1, max_wait_ms=0)
    try:
        n = 2 * 4 + 2  # queue capacity 4, one batch running, plus margin
        with concurrent.futures.ThreadPoolExecutor(n) as ex:

            def call(k):
                t = time.perf_counter()
                r = _plan(srv.url, k)
                return r.status_code, time.perf_counter() - t, r.headers.get("retry-after")

            answers = list(ex.map(call, range(n)))
        codes = [a[0] for a in answers]
        assert len(answers) == n and set(codes) <= {200, 429}
        assert codes.count(200) >= 4 and codes.count(429) >= 1
        slowest_ok = max(sec for code, sec, _ in answers if code == 200)  # >= 5 batches of 0.25 s
        for code, seconds, retry in answers:
            if code == 429:  # refused at once, long before the queue drains
                assert seconds < min(1.0, slowest_ok / 2) and int(retry) >= 1
    finally:
        srv.stop()


def test_passed_deadline_gives_504(checkpoint):
    """A deadline shorter than the work is answered 504."""
    srv = start_server(checkpoint, SlowRunner)
    try:
        r = _plan(srv.url, deadline_ms=50)
        assert r.status_code == 504 and r.json()["error"]["type"] == "deadline_exceeded"
        assert _plan(srv.url, deadline_ms=20_000).status_code == 200
    finally:
        srv.stop()


def test_not_ready_gives_503_then_serves(checkpoint):
    """While the model loads, /readyz and the model routes answer 503; /healthz answers 200."""
    BlockedLoadRunner.release.clear()
    srv = start_server(checkpoint, BlockedLoadRunner, wait_ready=False)
    try:
        assert httpx.get(srv.url + "/healthz").status_code == 200
        assert httpx.get(srv.url + "/readyz").json()["status"] == "loading"
        r = _plan(srv.url)
        assert r.status_code == 503 and r.headers["retry-after"] == "1"
        BlockedLoadRunner.release.set()
        deadline = time.time() + 30
        while httpx.get(srv.url + "/readyz").status_code != 200 and time.time() < deadline:
            time.sleep(0.05)
        assert _plan(srv.url).status_code == 200
    finally:
        BlockedLoadRunner.release.set()
        srv.stop()


def test_internal_error_is_a_500_without_details(checkpoint):
    """An exception inside the model gives a JSON 500 with no traceback or message leaked."""
    srv = start_server(checkpoint, FailingRunner, warmup=False)
    try:
        r = _plan(srv.url)
        assert r.status_code == 500 and r.json() == {"error": {"type": "internal", "message": "internal error"}}
        assert "secret" not in r.text and "Traceback" not in r.text
    finally:
        srv.stop()


def test_api_key_guards_model_routes_not_probes(checkpoint):
    """With an API key every route but the liveness and readiness probes needs it (Bearer or X-API-Key)."""
    key = "k" * 24
    srv = start_server(checkpoint, api_key=key)
    try:
        assert _plan(srv.url).status_code == 401
        bad = httpx.post(srv.url + "/v1/plan", json={"scene": scene_body(CFG)}, headers={"X-API-Key": "x" * 24})
        assert bad.status_code == 401
        ok = httpx.post(
            srv.url + "/v1/plan", json={"scene": scene_body(CFG)}, headers={"Authorization": f"Bearer {key}"}
        )
        assert ok.status_code == 200
        assert httpx.get(srv.url + "/v1/model", headers={"X-API-Key": key}).status_code == 200
        for probe in ("/healthz", "/readyz"):
            assert httpx.get(srv.url + probe).status_code == 200
        for guarded in ("/metrics", "/openapi.json", "/docs", "/redoc", "/docs/oauth2-redirect"):
            r = httpx.get(srv.url + guarded)
            assert r.status_code == 401 and r.json()["error"]["message"] == "missing or wrong API key", guarded
            assert httpx.get(srv.url + guarded, headers={"X-API-Key": key}).status_code == 200, guarded
    finally:
        srv.stop()


def test_metrics_and_docs_open_by_setting(checkpoint):
    """open_metrics and open_docs leave /metrics and the docs open with a key set; the model routes stay guarded."""
    srv = start_server(checkpoint, api_key="k" * 24, open_metrics=True, open_docs=True)
    try:
        for path in ("/metrics", "/openapi.json", "/docs"):
            assert httpx.get(srv.url + path).status_code == 200, path
        assert _plan(srv.url).status_code == 401
    finally:
        srv.stop()


def test_client_gone_cancels_its_work(checkpoint):
    """A client that hangs up is noticed and its queued work is dropped (counted as client_gone)."""
    srv = start_server(checkpoint, SlowRunner, max_batch_size=1)
    try:
        with concurrent.futures.ThreadPoolExecutor(4) as ex:
            futs = [
                ex.submit(lambda k=k: httpx.post(srv.url + "/v1/plan", json={"scene": scene_body(CFG, k)}, timeout=0.1))
                for k in range(4)
            ]
            for f in futs:
                with pytest.raises(httpx.TimeoutException):
                    f.result()
        deadline = time.time() + 30  # until the server has seen the clients go
        while 'dwam_rejections_total{reason="client_gone"}' not in (text := httpx.get(srv.url + "/metrics").text):
            assert time.time() < deadline, text[-2000:]
            time.sleep(0.05)
    finally:
        srv.stop()


def test_settings_refuse_remote_binding_without_a_key():
    """Binding beyond loopback without an API key is refused unless explicitly allowed."""
    from pydantic import ValidationError

    from service.settings import Settings

    with pytest.raises(ValidationError, match="DWAM_API_KEY"):
        Settings(host="0.0.0.0")
    assert Settings(host="0.0.0.0", api_key="a" * 16).host == "0.0.0.0"
    with pytest.raises(ValidationError, match="at least 16"):
        Settings(api_key="short")


def test_settings_make_every_scene_fit_a_batch():
    """The row budget bounds a batch only if one scene's work fits it: a surprise of
    max_counterfactuals + 1 rows, a plan of max_samples."""
    from pydantic import ValidationError

    from service.settings import Settings

    with pytest.raises(ValidationError, match="max_batch_rows \\(16\\) must be at least 33"):
        Settings(max_batch_rows=16)
    assert Settings(max_batch_rows=16, max_counterfactuals=15).max_batch_rows == 16


def _serve_subprocess(checkpoint, grace_s: float):
    port = free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "DWAM_DRAIN_GRACE_S": str(grace_s)}
    cmd = [sys.executable, "-m", "service.cli", "serve", "--checkpoint", str(checkpoint), "--port", str(port)]
    cmd += ["--dtype", "fp32", "--log-level", "warning"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    return proc, url


def _wait_in_flight(url: str, n: int = 1, timeout_s: float = 60.0) -> None:
    """Until the server is handling ``n`` requests besides this scrape of its metrics (a request
    sent from another thread has arrived): no fixed sleep, which a loaded machine outlasts."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        m = re.search(r"^dwam_in_flight_requests (\S+)", httpx.get(url + "/metrics", timeout=5).text, re.M)
        if m and float(m.group(1)) >= n + 1:
            return
        time.sleep(0.02)
    raise AssertionError(f"fewer than {n} requests in flight after {timeout_s} s")


LONG_PLAN = {
    "scenes": [scene_body(CFG, k) for k in range(4)],  # about 2 s of model work
    "options": {"rounds": 30, "n_samples": 16, "scheduler": "full_replace"},
}


def test_sigterm_drains_and_exits_zero(checkpoint):
    """SIGTERM: the listener stays open and readiness answers 503, new work gets 503, the in-flight
    request finishes, exit code 0."""
    proc, url = _serve_subprocess(checkpoint, 60)  # a grace long enough for a loaded machine
    try:
        with concurrent.futures.ThreadPoolExecutor(1) as ex:
            long = ex.submit(lambda: httpx.post(url + "/v1/plan", json=LONG_PLAN, timeout=60))
            _wait_in_flight(url)
            proc.send_signal(signal.SIGTERM)
            deadline = time.time() + 30  # until the signal is handled
            while (ready := httpx.get(url + "/readyz", timeout=5)).status_code != 503 and time.time() < deadline:
                time.sleep(0.02)
            assert ready.status_code == 503 and ready.json()["status"] == "draining"
            new = httpx.post(url + "/v1/plan", json={"scene": scene_body(CFG)}, timeout=5)
            assert new.status_code == 503 and new.headers["retry-after"] == "1"
            assert long.result().status_code == 200
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_work_past_the_drain_grace_gets_a_json_503(checkpoint):
    """In-flight work longer than the drain grace is answered a JSON 503 with Retry-After, and the
    exit is still clean."""
    proc, url = _serve_subprocess(checkpoint, 0.3)
    try:
        with concurrent.futures.ThreadPoolExecutor(1) as ex:
            body = {**LONG_PLAN, "scenes": LONG_PLAN["scenes"] * 4}
            long = ex.submit(lambda: httpx.post(url + "/v1/plan", json=body, timeout=60))
            _wait_in_flight(url)
            proc.send_signal(signal.SIGTERM)
            r = long.result()
            assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
            assert r.json()["error"]["type"] == "unavailable"
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_expired_work_frees_the_model_within_a_round(checkpoint):
    """A heavy plan answered 504 at its deadline stops between editing rounds: a light plan sent
    right after is answered long before the heavy one would have finished."""
    srv = start_server(checkpoint, warmup=False)
    try:
        t = time.perf_counter()
        assert httpx.post(srv.url + "/v1/plan", json=LONG_PLAN, timeout=60).status_code == 200
        heavy_s = time.perf_counter() - t
        late = httpx.post(srv.url + "/v1/plan", json={**LONG_PLAN, "deadline_ms": 200}, timeout=60)
        assert late.status_code == 504
        t = time.perf_counter()
        assert _plan(srv.url).status_code == 200
        assert time.perf_counter() - t < heavy_s / 2, heavy_s
    finally:
        srv.stop()
