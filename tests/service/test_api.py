"""The HTTP API against a real uvicorn server on 127.0.0.1."""

import base64
import concurrent.futures
import io
from collections import Counter

import httpx
import numpy as np
import pytest
from PIL import Image
from prometheus_client.parser import text_string_to_metric_families

import model_core.calls
import model_core.editing
import model_core.inputs
from model_core import ModelConfig, ModelSpec, load_checkpoint
from model_core.calls import SurpriseResult
from service.calls.surprise import SurpriseItem, surprise_out
from service.client import AsyncClient

from .conftest import scene_body

CFG = ModelConfig.from_name("test")


def test_a_request_builds_its_scheduler_once_and_checks_each_scene_once(client, monkeypatch):
    """Over HTTP, a plan of two scenes builds its scheduler once (where the request is decoded; the
    editing run uses that one) and checks each scene once (there too; the engine takes the
    checked scenes as they are); an imagine with its actions given, the same."""
    counts: Counter = Counter()

    def counting(name, fn):
        def wrapped(*args, **kwargs):
            counts[name] += 1
            return fn(*args, **kwargs)

        return wrapped

    for module in (model_core.calls, model_core.editing):
        monkeypatch.setattr(module, "make_scheduler", counting("scheduler", module.make_scheduler))
    monkeypatch.setattr(model_core.inputs, "scene_tokens", counting("scene", model_core.inputs.scene_tokens))
    options = {"rounds": 3, "scheduler": "replace_js_freeze", "scheduler_params": {"freeze_after": 1}}
    r = client.http.post("/v1/plan", json={"scenes": [scene_body(CFG, 1), scene_body(CFG, 2)], "options": options})
    assert r.status_code == 200 and len(r.json()["results"]) == 2
    assert counts == {"scheduler": 1, "scene": 2}
    counts.clear()
    body = {"scene": scene_body(CFG, 3), "actions": {"accelerations": [[0.5, 0.0]] * 40}, "return_tokens": True}
    r = client.http.post("/v1/imagine", json=body)
    assert r.status_code == 200, r.text
    assert counts == {"scheduler": 1, "scene": 1}


def test_plan_answer(client):
    """A plan answer has 40 poses, 8 NAVSIM poses, accelerations, decision, stats, timings, model id."""
    r = client.http.post(
        "/v1/plan",
        json={"scene": scene_body(CFG), "options": {"rounds": 3}, "include": {"tokens": True, "probabilities": True}},
    )
    assert r.status_code == 200
    body = r.json()
    s = body["results"][0]["samples"][0]
    assert len(s["poses"]) == 40 and len(s["navsim_poses"]) == 8 and len(s["accelerations"]) == 40
    assert s["navsim_poses"][-1] == s["poses"][-1]
    assert set(s["decision"]) >= {"index", "probability", "lateral", "longitudinal"}
    assert len(s["confidence"]) == 40 and len(s["entropy"]) == 40 and len(s["action_tokens"]) == 40
    assert 1 <= s["rounds_used"] <= 3 and s["round_stats"][0]["accept_ratio"] == 1.0
    assert len(s["probabilities"]) == 40 and len(s["probabilities"][0]["tokens"]) == 8
    assert len(body["results"][0]["decision_topk"]) == 5
    assert body["model"]["name"] == "service-test" and len(body["model"]["checkpoint"]) == 16
    assert set(body["timings"]) == {"queue_ms", "compute_ms"}


def test_request_id_and_server_timing(client):
    """X-Request-Id is echoed (or made up) and Server-Timing carries queue and compute."""
    r = client.http.post("/v1/plan", json={"scene": scene_body(CFG)}, headers={"X-Request-Id": "trace-42"})
    assert r.headers["x-request-id"] == "trace-42"
    timing = r.headers["server-timing"]
    assert "queue;dur=" in timing and "compute;dur=" in timing and "total;dur=" in timing
    r = client.http.get("/healthz")
    assert len(r.headers["x-request-id"]) == 32


@pytest.mark.parametrize("fmt", ["PNG", "JPEG"])
def test_plan_from_pixels(client, checkpoint, fmt):
    """Camera frames as base64 PNG or JPEG go through the real tokenizer: the plan equals the plan
    from the VQ tokens of the decoded pixels."""
    scene = scene_body(CFG, pixels=True, fmt=fmt)
    pixels = np.stack([np.asarray(Image.open(io.BytesIO(base64.b64decode(f))).convert("RGB")) for f in scene["frames"]])
    engine = load_checkpoint(checkpoint, dtype="fp32")
    tokens = engine.encode_frames(pixels).tolist()
    by_tokens = {k: v for k, v in scene.items() if k != "frames"} | {"frame_tokens": tokens}
    include = {"tokens": True}
    a = client.http.post("/v1/plan", json={"scene": scene, "include": include})
    b = client.http.post("/v1/plan", json={"scene": by_tokens, "include": include})
    assert a.status_code == b.status_code == 200, a.text
    sa, sb = a.json()["results"][0]["samples"][0], b.json()["results"][0]["samples"][0]
    assert sa["action_tokens"] == sb["action_tokens"] and sa["poses"] == sb["poses"]


def test_several_scenes_in_one_call(client):
    """A list of scenes gets one result each, in order, the same as asked one by one."""
    scenes = [scene_body(CFG, 1), scene_body(CFG, 2)]
    both = client.plan({"scenes": scenes, "include": {"tokens": True}})["results"]
    one = client.plan({"scene": scenes[1], "include": {"tokens": True}})["results"][0]
    assert len(both) == 2 and both[1]["samples"][0]["action_tokens"] == one["samples"][0]["action_tokens"]


def test_mixed_requests_share_batches_and_answer_as_alone(server):
    """Concurrent requests with other schedulers, rounds and seeds get exactly their lone answers."""
    variants = [
        {"scheduler": "replace_confidence", "rounds": 3, "seed": 1},
        {"scheduler": "full_replace", "rounds": 2, "seed": 2},
        {"scheduler": "replace_js_freeze", "rounds": 5, "seed": 3, "scheduler_params": {"freeze_after": 1}},
        {"scheduler": "replace_js_entropy", "rounds": 4, "seed": 4, "decision": "sample", "n_samples": 2},
    ]
    bodies = [{"scene": scene_body(CFG, k), "options": v, "include": {"tokens": True}} for k, v in enumerate(variants)]
    alone = [httpx.post(server.url + "/v1/plan", json=b).json() for b in bodies]

    async def together():
        async with AsyncClient(server.url) as c:
            import asyncio

            return await asyncio.gather(*(c.plan(b) for b in bodies * 3))

    import asyncio

    many = asyncio.run(together())
    for k, res in enumerate(many):
        a = alone[k % len(bodies)]["results"][0]["samples"]
        assert [s["action_tokens"] for s in res["results"][0]["samples"]] == [s["action_tokens"] for s in a]


def test_imagine_returns_png_frames(client):
    """imagine gives one decodable PNG per future frame at the model's size, and tokens on request."""
    body = client.imagine(
        {"scene": scene_body(CFG), "actions": {"accelerations": [[0.5, 0.0]] * 40}, "return_tokens": True}
    )
    assert len(body["frames_png"]) == CFG.n_future_frames == len(body["frame_times_s"])
    img = Image.open(io.BytesIO(base64.b64decode(body["frames_png"][0])))
    assert img.size == (CFG.image_width, CFG.image_height)
    assert np.array(body["visual_tokens"]).shape == (CFG.n_future_frames, CFG.tokens_per_frame)
    own = client.imagine({"scene": scene_body(CFG), "return_frames": False})
    assert own["frames_png"] is None


def test_surprise_sorted_riskiest_first(client):
    """Surprise items come riskiest first; the factual itself scores 0; offsets are labelled."""
    t = np.arange(1, 41) * 0.1
    straight = np.stack([10 * t, 0 * t], 1).tolist()
    body = client.surprise(
        {
            "scene": scene_body(CFG),
            "factual": {"trajectory": straight},
            "counterfactuals": [{"trajectory": straight}],
            "lateral_offsets": [-3.0, 3.0],
            "pixel_l1": True,
        }
    )
    items = body["items"]
    assert [it["surprise"] for it in items] == sorted((it["surprise"] for it in items), reverse=True)
    same = next(it for it in items if it["kind"] == "counterfactual")
    assert same["surprise"] == 0.0 and same["pixel_l1"] == 0.0
    assert {it["lateral_offset_m"] for it in items if it["kind"] == "lateral_offset"} == {-3.0, 3.0}
    assert len(items[0]["per_frame"]) == CFG.n_future_frames
    assert all(it["risk"] is None and it["scene"] is None for it in items)  # no scene head, no calibration
    assert same["distance_m"] == 0.0
    assert all(1.0 < it["distance_m"] <= 3.0 for it in items if it["kind"] == "lateral_offset")  # built up over 4 s


def test_model_description(client):
    """GET /v1/model gives config, presets, schedulers with parameter schemas and limits."""
    m = client.model()
    assert m["config"]["name"] == "test" and "paper-1b" in m["presets"]
    assert m["schedulers"]["replace_confidence"]["parameters"]["threshold"]["default"] == 0.5
    assert m["limits"]["max_scenes"] == 4 and m["decisions"]["count"] == 400


def test_probes_and_openapi(client):
    """Probes answer; the OpenAPI document has the routes and request examples."""
    assert client.http.get("/healthz").json() == {"status": "ok"}
    assert client.http.get("/readyz").json()["status"] == "ready"
    doc = client.http.get("/openapi.json").json()
    assert {"/v1/plan", "/v1/imagine", "/v1/surprise", "/v1/model", "/healthz", "/readyz"} <= set(doc["paths"])
    assert doc["components"]["schemas"]["PlanRequest"]["examples"]


def test_metrics_exposition_by_route_template(client):
    """/metrics is real Prometheus text, labelled by route template, with batching and editing metrics."""
    client.plan({"scene": scene_body(CFG)})
    client.http.get("/v1/nothing-here")
    text = client.http.get("/metrics").text
    families = {f.name: f for f in text_string_to_metric_families(text)}
    routes = {s.labels["route"] for s in families["dwam_requests"].samples}
    assert "/v1/plan" in routes and "unmatched" in routes and "/v1/nothing-here" not in routes
    for name in (
        "dwam_request_duration_seconds",
        "dwam_queue_wait_seconds",
        "dwam_compute_duration_seconds",
        "dwam_batch_size",
        "dwam_queue_depth",
        "dwam_in_flight_requests",
        "dwam_edit_rounds",
        "dwam_accept_ratio",
        "dwam_model_info",
    ):
        assert name in families, name


def test_concurrent_load_is_all_answered(server):
    """40 concurrent plans: every one answered 200."""
    with concurrent.futures.ThreadPoolExecutor(16) as ex:
        codes = list(
            ex.map(
                lambda k: (
                    httpx.post(server.url + "/v1/plan", json={"scene": scene_body(CFG, k)}, timeout=60).status_code
                ),
                range(40),
            )
        )
    assert codes == [200] * 40


def test_surprise_items_come_riskiest_first_by_risk_where_given():
    """With a calibrated checkpoint the items are ordered by risk, not by surprise, and carry the
    model's scene check of each counterfactual."""
    scene = {
        "no_contact": np.array([1.0, 0.0, 1.0]),
        "time_on_road": np.array([1.0, 1.0, 0.25]),
        "no_ttc": np.array([1.0, 0.0, 1.0]),
        "road_margin": np.array([4.0, 3.0, -2.0]),
    }
    r = SurpriseResult(np.ones((3, CFG.n_future_frames)) * [[0.9], [0.1], [0.5]], np.array([0.9, 0.1, 0.5]), None)
    r.scene, r.risk, r.distance_m = scene, np.array([0.05, 0.97, 0.6]), np.array([0.0, 2.0, 6.0])
    body = surprise_out(ModelSpec(CFG), r, 1, [2.0, 6.0])
    assert [it["index"] for it in body["items"]] == [1, 2, 0]
    first = SurpriseItem.model_validate(body["items"][0])
    assert first.risk == 0.97 and first.scene.no_contact is False and first.scene.no_ttc is False
    assert body["items"][1]["scene"]["time_on_road"] == 0.25 and body["items"][1]["lateral_offset_m"] == 6.0
