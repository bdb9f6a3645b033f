"""The API contract against real servers: the OpenAPI tells the truth (schemathesis, all checks),
errors are JSON on a kept connection, and slow or greedy clients are cut off by the settings."""

import concurrent.futures
import http.client
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from functools import partial
from pathlib import Path

import httpx
import pytest
from prometheus_client import CONTENT_TYPE_LATEST

from model_core import ModelConfig
from service.runner import ModelRunner

from .conftest import scene_body, start_server
from .test_serving import FailingRunner

CFG = ModelConfig.from_name("test")
HERE = Path(__file__).resolve().parent
SCHEMATHESIS_CASES = 1000  # at least, over the seven operations


@pytest.fixture(scope="module")
def tight(checkpoint):
    """A server with short connection limits."""
    srv = start_server(
        checkpoint, header_timeout_s=0.5, body_timeout_s=0.5, max_header_bytes=4096, max_connections=8, keep_alive_s=30
    )
    yield srv
    srv.stop()


def test_schemathesis_finds_nothing(checkpoint, tmp_path):
    """schemathesis, every check, over 1000 generated requests (valid and invalid) against a real
    server: no 5xx, no undocumented status, every answer fits its schema, every schema-valid
    request accepted and every schema-invalid one refused."""
    srv = start_server(
        checkpoint, max_scenes=2, max_counterfactuals=2, max_samples=2, max_body_bytes=200_000, max_image_pixels=10_000
    )
    try:
        st = shutil.which("st") or str(Path(sys.executable).parent / "st")
        env = {
            **os.environ,
            "SCHEMATHESIS_HOOKS": "schemathesis_hooks",
            "PYTHONPATH": str(HERE),
            "DWAM_TEST_IMAGE_SIZE": f"{CFG.image_width}x{CFG.image_height}",
        }
        cmd = [st, "--config-file", str(HERE / "schemathesis.toml"), "run", srv.url + "/openapi.json"]
        cmd += ["--checks", "all", "--max-examples", "200", "--seed", "0", "--no-shrink", "--request-timeout", "60"]
        r = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=480)
    finally:
        srv.stop()
    out = r.stdout + r.stderr
    generated = re.search(r"(\d+) generated", out)
    assert r.returncode == 0, out[-6000:]
    assert generated and int(generated.group(1)) >= SCHEMATHESIS_CASES, out[-2000:]


def _schema(server) -> dict:
    return httpx.get(server.url + "/openapi.json").json()


def test_openapi_documents_every_status_and_rule(server):
    """Every status a model route answers, with the error schema; the exclusive fields as oneOf;
    the model's shapes and id ranges; integer bounds as integers; Prometheus' content type."""
    s = _schema(server)
    plan = s["paths"]["/v1/plan"]["post"]["responses"]
    for code in ("200", "400", "401", "408", "413", "422", "429", "431", "500", "503", "504"):
        assert code in plan, code
        assert {"X-Request-Id", "Server-Timing"} <= set(plan[code]["headers"])
    assert plan["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorResponse")
    assert "Retry-After" in plan["429"]["headers"]
    c = s["components"]["schemas"]
    assert c["SceneIn"]["oneOf"] == [{"required": ["frames"]}, {"required": ["frame_tokens"]}]
    assert len(c["ActionsIn"]["oneOf"]) == 3 and len(c["PlanRequest"]["oneOf"]) == 2
    assert len(c["SurpriseRequest"]["anyOf"]) == 2
    tokens = c["SceneIn"]["properties"]["frame_tokens"]
    assert tokens["minItems"] == tokens["maxItems"] == CFG.n_context_frames
    assert tokens["items"]["maxItems"] == CFG.tokens_per_frame
    assert tokens["items"]["items"]["maximum"] == CFG.codebook_size - 1
    seed = c["PlanOptionsIn"]["properties"]["seed"]["maximum"]
    assert isinstance(seed, int) and seed == 2**53 - 1
    metrics = s["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    assert list(metrics) == [CONTENT_TYPE_LATEST]


def test_every_field_has_a_description(server):
    """Every property of every request and response schema says what it is."""
    missing = [
        f"{name}.{prop}"
        for name, comp in _schema(server)["components"]["schemas"].items()
        if name not in ("HTTPValidationError", "ValidationError")
        for prop, spec in comp.get("properties", {}).items()
        if not spec.get("description")
    ]
    assert not missing, missing


def test_docs_are_served_from_the_package(server):
    """Swagger UI and ReDoc load their scripts from this server, not from a CDN."""
    for page, asset in (("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")):
        html = httpx.get(server.url + page).text
        srcs = re.findall(r"""(?:src|href)=['"]([^'"]+)['"]""", html)
        assert f"/docs/assets/{asset}" in srcs and not any(x.startswith("http") for x in srcs), srcs
        r = httpx.get(server.url + f"/docs/assets/{asset}")
        assert r.status_code == 200 and len(r.content) > 100_000


def test_explicit_null_for_an_exclusive_field_is_named(client):
    """The schema has no null for frames / frame_tokens; the server agrees and names the field."""
    body = {"scene": {**scene_body(CFG), "frames": None}}
    r = client.http.post("/v1/plan", json=body)
    assert r.status_code == 422 and "body.scene.frames" in [f["field"] for f in r.json()["error"]["fields"]]


def test_integral_floats_are_integers(client):
    """3.0 is an integer in JSON (and in JSON Schema); 3.5 is not."""
    ok = client.http.post("/v1/plan", json={"scene": scene_body(CFG), "options": {"rounds": 2.0, "seed": 5.0}})
    assert ok.status_code == 200, ok.text
    bad = client.http.post("/v1/plan", json={"scene": scene_body(CFG), "options": {"rounds": 2.5}})
    assert bad.status_code == 422 and "body.options.rounds" in bad.text


def test_internal_error_is_json_with_the_request_id_on_a_kept_connection(checkpoint):
    """A 500 is JSON with X-Request-Id and Server-Timing, and the keep-alive connection stays usable."""
    srv = start_server(checkpoint, FailingRunner, warmup=False)
    try:
        conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)
        conn.request(
            "POST",
            "/v1/plan",
            json.dumps({"scene": scene_body(CFG)}),
            {"X-Request-Id": "req-500", "Content-Type": "application/json"},
        )
        r = conn.getresponse()
        body = json.loads(r.read())
        sock = conn.sock
        assert r.status == 500 and body == {"error": {"type": "internal", "message": "internal error"}}
        assert r.getheader("x-request-id") == "req-500" and "total;dur=" in r.getheader("server-timing")
        assert (r.getheader("connection") or "").lower() != "close"
        conn.request("GET", "/healthz")
        r2 = conn.getresponse()
        assert r2.status == 200 and json.loads(r2.read()) == {"status": "ok"} and conn.sock is sock
    finally:
        srv.stop()


def _connect(server) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
    return s


def _closed_within(s: socket.socket, seconds: float) -> tuple[bool, bytes]:
    """Whether the server closes the connection within ``seconds``, and what it sent first."""
    s.settimeout(seconds)
    data = b""
    try:
        while chunk := s.recv(65536):
            data += chunk
        return True, data
    except TimeoutError:
        return False, data
    except ConnectionResetError:
        return True, data


def test_slow_headers_and_idle_connections_are_closed(tight):
    """Headers trickling in, or none at all, hold a connection only header_timeout_s."""
    trickle, silent = _connect(tight), _connect(tight)
    trickle.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    t = time.monotonic()
    closed, data = _closed_within(trickle, 5)
    assert closed and data.startswith(b"HTTP/1.1 408") and time.monotonic() - t < 3
    assert _closed_within(silent, 5)[0]


def test_stalled_body_gets_408(tight):
    """A body that stops arriving gets a JSON 408 after body_timeout_s, and the connection closes."""
    s = _connect(tight)
    s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 500\r\n\r\n{")
    closed, data = _closed_within(s, 5)
    head, _, body = data.partition(b"\r\n\r\n")
    assert closed and head.startswith(b"HTTP/1.1 408"), data[:300]
    assert json.loads(body)["error"]["type"] == "request_timeout"


def test_trickled_body_gets_408(tight):
    """A body sent a byte at a time, each byte well within the limit, still has body_timeout_s in all."""
    s = _connect(tight)
    s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 500\r\n\r\n")
    t = time.monotonic()
    data = b""
    s.settimeout(0.1)
    while time.monotonic() - t < 5 and not data:
        try:
            s.sendall(b" ")
            data = s.recv(4096)
        except TimeoutError:
            continue
        except (BrokenPipeError, ConnectionResetError):
            break
    assert data.startswith(b"HTTP/1.1 408") and time.monotonic() - t < 3, data[:200]


def test_oversized_headers_get_431(tight):
    """Headers over max_header_bytes are refused with 431, even when they arrive in one piece."""
    r = httpx.get(tight.url + "/healthz", headers={"X-Padding": "a" * 8000})
    assert r.status_code in (400, 431), r.status_code
    r = httpx.get(tight.url + "/healthz", headers={"X-Padding": "a" * 3000, "X-More": "b" * 3000})
    assert r.status_code in (400, 431) and r.status_code != 200
    # a header block that has not ended by the limit: refused (JSON 431) without waiting for its end
    s = _connect(tight)
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Padding: " + b"a" * 3000)
    s.sendall(b"a" * 3000)
    closed, data = _closed_within(s, 2)
    head, _, body = data.partition(b"\r\n\r\n")
    assert closed and head.startswith(b"HTTP/1.1 431"), data[:200]
    assert "4096 bytes" in json.loads(body)["error"]["message"]


def test_a_body_refused_from_its_length_is_no_header_block(tight):
    """After a 413 from the Content-Length alone, the body the client still sends is that
    request's body, not the next request's headers past max_header_bytes: no stray 431 follows,
    and the connection stays open."""
    s = _connect(tight)
    s.sendall(b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Length: 9000000\r\n\r\n")  # over 8 MiB
    s.settimeout(5)
    head = s.recv(65536)
    assert head.startswith(b"HTTP/1.1 413"), head[:200]
    s.sendall(b" " * 10_000)  # more than the 4096 bytes a header block may have
    closed, data = _closed_within(s, 0.5)
    assert not closed and data == b"", data[:200]
    s.close()


def test_connections_past_the_cap_are_closed(tight):
    """Past max_connections a new connection is closed at once; the held ones still work."""
    held = [_connect(tight) for _ in range(8)]
    time.sleep(0.1)
    extra = _connect(tight)
    assert _closed_within(extra, 2)[0]
    held[0].sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    assert held[0].recv(100).startswith(b"HTTP/1.1 200")
    for s in held:
        s.close()


class HeldRunner(ModelRunner):
    """The real runner, each batch held until ``release`` is set; ``entered`` once one is held."""

    release = threading.Event()
    entered = threading.Event()

    def run(self, kind, items, cancelled=None):
        self.entered.set()
        self.release.wait(30)
        return super().run(kind, items, cancelled)


def test_a_full_queue_refuses_before_reading_the_body(checkpoint):
    """With the queue full, a plan is refused 429 from its headers alone: its body is never read."""
    HeldRunner.release.clear()
    HeldRunner.entered.clear()
    srv = start_server(checkpoint, HeldRunner, queue_size=1, max_batch_size=1, max_wait_ms=0, body_timeout_s=5)
    try:
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            post = partial(httpx.post, srv.url + "/v1/plan", timeout=60)
            # one batch held on the model thread, then one item queued behind it: the queue is full.
            # One after the other: sent together, the second can find the first still in the queue
            # (the collector not yet woken) and is rightly refused
            held = [pool.submit(post, json={"scene": scene_body(CFG, 0)})]
            assert HeldRunner.entered.wait(20), "the first plan never reached the model"
            held.append(pool.submit(post, json={"scene": scene_body(CFG, 1)}))
            end = time.monotonic() + 20
            while 'dwam_queue_depth{kind="plan"} 1.0' not in httpx.get(srv.url + "/metrics").text:
                assert time.monotonic() < end, "the plan queue did not fill"
                time.sleep(0.05)
            s = _connect(srv)
            t = time.monotonic()
            s.sendall(
                b"POST /v1/plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100000\r\n\r\n"
            )
            s.settimeout(3)
            head = s.recv(4096)
            assert head.startswith(b"HTTP/1.1 429") and b"retry-after" in head.lower(), head[:200]
            assert time.monotonic() - t < 1.0
            HeldRunner.release.set()
            assert [f.result().status_code for f in held] == [200, 200]
    finally:
        HeldRunner.release.set()
        srv.stop()
