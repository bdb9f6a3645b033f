"""The Ray Serve app against a real local Ray instance (127.0.0.1): the same answers, errors and
metrics as the single-process service, and a killed replica loses no request."""

import concurrent.futures
import importlib
import re
import time
from pathlib import Path

import httpx
import pytest

launch = pytest.importorskip("service.ray.launch")  # before ray itself: Ray then binds 127.0.0.1

import ray  # noqa: E402
import yaml  # noqa: E402  (Ray's own dependency)

from model_core import ModelConfig  # noqa: E402
from service.settings import Settings  # noqa: E402

from .conftest import free_port, scene_body, weights_metric  # noqa: E402

CFG = ModelConfig.from_name("test")
pytestmark = pytest.mark.ray


START_TRIES, READY_S = 2, 180  # a loaded 2-core machine can start Ray's processes slowly


def _ready(url: str, deadline: float) -> bool:
    while time.time() < deadline:
        try:
            if httpx.get(url + "/readyz", timeout=10).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    return False


@pytest.fixture(scope="module")
def ray_url(checkpoint):
    """The app on a local Ray instance, ready (``/readyz`` 200). A start that fails or never gets
    ready (Ray's own start-up timeouts on a loaded machine) is torn down and tried once more, on
    a new port; the error of the last try is the fixture's."""
    errors = []
    for _ in range(START_TRIES):
        port = free_port()
        settings = Settings(
            checkpoint=checkpoint, dtype="fp32", port=port, warmup=False, max_batch_size=8, max_wait_ms=5
        )
        url = f"http://127.0.0.1:{port}"
        try:
            launch.start_local(settings, replicas=2, threads_per_replica=1)
            if _ready(url, time.time() + READY_S):
                break
            errors.append(f"not ready within {READY_S} s")
        except Exception as e:  # noqa: BLE001 - Ray's start-up raises many kinds; all are retried once
            errors.append(repr(e))
        launch.stop_local()
    else:
        pytest.fail(f"the Ray app did not start: {errors}")
    yield url
    launch.stop_local()


def _plan(url: str, k: int, **kw) -> httpx.Response:
    body = {"scene": scene_body(CFG, k), "options": {"seed": k, "rounds": 3}, "include": {"tokens": True}, **kw}
    return httpx.post(url + "/v1/plan", json=body, timeout=120)


def test_same_answers_as_the_single_process_service(ray_url, server):
    """fp32 action tokens and poses equal those of `dwam serve` for the same requests and seeds;
    the request id is echoed once."""
    for k in range(4):
        a, b = _plan(ray_url, k, include={"tokens": True}), _plan(server.url, k, include={"tokens": True})
        assert a.status_code == b.status_code == 200, a.text
        sa, sb = a.json()["results"][0]["samples"][0], b.json()["results"][0]["samples"][0]
        assert sa["action_tokens"] == sb["action_tokens"] and sa["poses"] == sb["poses"]
    r = httpx.get(ray_url + "/healthz", headers={"X-Request-Id": "ray-req-1"})
    assert r.headers.get_list("x-request-id") == ["ray-req-1"]
    assert "total;dur=" in r.headers["server-timing"]


BAD = [
    {"scene": {**scene_body(CFG), "ego": {"velocity": [1e9, 0.0]}}},
    {"scene": {**scene_body(CFG), "colour": "red"}},
    {"scene": scene_body(CFG), "options": {"decision": 400}},
    {"scene": {**scene_body(CFG), "frame_tokens": [[0] * 8] * 2}},
]


@pytest.mark.parametrize("body", BAD)
def test_same_errors(ray_url, server, body):
    """Bad input gets the same status and names the same fields."""
    a, b = httpx.post(ray_url + "/v1/plan", json=body), httpx.post(server.url + "/v1/plan", json=body)
    assert a.status_code == b.status_code == 422
    assert a.json() == b.json()


def _metric_names(text: str) -> set[str]:
    return set(re.findall(r"^# TYPE (\S+)", text, re.M))


def test_same_metric_names(ray_url, server):
    assert _plan(ray_url, 0).status_code == 200
    a, b = httpx.get(ray_url + "/metrics"), httpx.get(server.url + "/metrics")
    assert a.headers["content-type"] == b.headers["content-type"]
    assert _metric_names(a.text) == _metric_names(b.text) and "dwam_batch_size" in _metric_names(a.text)
    assert re.search(r'^dwam_batch_size_count\{kind="plan"\} [1-9]', a.text, re.M)
    assert weights_metric(a.text) == 0 and weights_metric(b.text) > 1e5  # the ingress holds no weights


def test_a_killed_replica_loses_nothing(ray_url):
    """One of the two model replicas killed while 24 plans are in flight: every one is answered
    200, and the app answers again at once."""
    replicas = [a for a in ray.util.list_named_actors(all_namespaces=True) if "#Model#" in a["name"]]
    assert len(replicas) == 2, replicas
    with concurrent.futures.ThreadPoolExecutor(24) as pool:
        futures = [pool.submit(_plan, ray_url, k) for k in range(24)]
        time.sleep(0.3)
        ray.kill(ray.get_actor(replicas[0]["name"], namespace=replicas[0]["namespace"]), no_restart=True)
        codes = [f.result().status_code for f in futures]
    assert codes == [200] * 24, codes
    t = time.time()
    assert _plan(ray_url, 99).status_code == 200 and time.time() - t < 10


def test_the_serve_configs_build_the_app():
    """deploy/ray's serve_config.yaml and the RayService's serveConfigV2 name an importable builder
    whose args are valid settings (a typo in either would fail here, not on the cluster)."""
    root = Path(__file__).resolve().parents[2]
    serve_config = yaml.safe_load((root / "deploy/ray/serve_config.yaml").read_text())
    rayservice = yaml.safe_load((root / "deploy/ray/rayservice.yaml").read_text())
    configs = [serve_config, yaml.safe_load(rayservice["spec"]["serveConfigV2"])]
    for config in configs:
        (app,) = config["applications"]
        module, name = app["import_path"].split(":")
        builder = getattr(importlib.import_module(module), name)
        assert builder(app["args"]) is not None
        for deployment in app.get("deployments", []):
            assert deployment["name"] in ("Model", "Ingress")
