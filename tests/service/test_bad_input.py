"""Bad input gets a 4xx whose JSON names the field and never echoes the payload (real uvicorn)."""

import base64
import io
import json

import numpy as np
import pytest
from PIL import Image

from model_core import ModelConfig

from .conftest import png_b64, scene_body

CFG = ModelConfig.from_name("test")
MARKER = "ZZ-SECRET-PAYLOAD-ZZ"


def _post(client, path, body, raw=None):
    data = raw if raw is not None else json.dumps(body)
    return client.http.post(path, content=data, headers={"content-type": "application/json"})


def _fields(r):
    assert r.headers["content-type"].startswith("application/json")
    return [f["field"] for f in r.json()["error"].get("fields", [])]


def _scene(**change):
    s = scene_body(CFG)
    s.update(change)
    return s


CASES = [
    ("unknown field", {"scene": _scene(), "colour": MARKER}, "body.colour"),
    (
        "unknown nested field",
        {"scene": {**_scene(), "ego": {"velocity": [1.0, 0.0], "speedo": MARKER}}},
        "body.scene.ego.speedo",
    ),
    ("wrong type", {"scene": {**_scene(), "ego": {"velocity": MARKER}}}, "body.scene.ego.velocity"),
    ("string for int", {"scene": _scene(), "options": {"rounds": "3"}}, "body.options.rounds"),
    ("rounds too high", {"scene": _scene(), "options": {"rounds": 31}}, "body.options.rounds"),
    ("rounds zero", {"scene": _scene(), "options": {"rounds": 0}}, "body.options.rounds"),
    ("unknown scheduler", {"scene": _scene(), "options": {"scheduler": MARKER}}, "body.options.scheduler"),
    (
        "unknown parameter",
        {"scene": _scene(), "options": {"scheduler_params": {"tau": 0.1}}},
        "body.options.scheduler_params",
    ),
    ("parameter out of range", {"scene": _scene(), "options": {"scheduler_params": {"threshold": 7}}}, "body.options"),
    ("bad command", {"scene": _scene(command=MARKER)}, "body.scene.command"),
    ("too many scenes", {"scenes": [_scene()] * 5}, "body.scenes"),
    ("no scene", {"options": {}}, "body"),
    ("wrong frame count", {"scene": _scene(frame_tokens=[[0] * 8] * 2)}, "body.scene.frame_tokens"),
    ("wrong token length", {"scene": _scene(frame_tokens=[[0] * 7] * 3)}, "body.scene.frame_tokens"),
    ("token id out of range", {"scene": _scene(frame_tokens=[[64] * 8] * 3)}, "body.scene.frame_tokens"),
    ("decision index", {"scene": _scene(), "options": {"decision": 400}}, "body.options.decision"),
    ("velocity length", {"scene": {**_scene(), "ego": {"velocity": [1.0]}}}, "body.scene.ego.velocity"),
    # numbers that used to reach the model: a 500 (int64 overflow, or an answer JSON cannot hold)
    # or nonsense physics answered 200
    ("token id past int64", {"scene": _scene(frame_tokens=[[2**63] + [0] * 7] * 3)}, "body.scene.frame_tokens"),
    ("speed 1e39", {"scene": {**_scene(), "ego": {"velocity": [1e39, 0.0]}}}, "body.scene.ego.velocity"),
    ("speed -1e9", {"scene": {**_scene(), "ego": {"velocity": [-1e9, 0.0]}}}, "body.scene.ego.velocity"),
    ("speed 71 m/s", {"scene": {**_scene(), "ego": {"velocity": [71.0, 0.0]}}}, "body.scene.ego.velocity"),
    (
        "acceleration 1e39",
        {"scene": {**_scene(), "ego": {"velocity": [1.0, 0.0], "acceleration": [0.0, 1e39]}}},
        "body.scene.ego.acceleration",
    ),
    ("yaw rate 10", {"scene": {**_scene(), "ego": {"velocity": [1.0, 0.0], "yaw_rate": 10.0}}}, "body.scene.ego"),
    ("seed past 2^53", {"scene": _scene(), "options": {"seed": 2**53}}, "body.options.seed"),
]

IMAGINE_CASES = [
    ("accelerations 1e30", {"accelerations": [[1e30, 0.0]] * 40}, "body.actions.accelerations"),
    ("trajectory 1 km out", {"trajectory": [[1000.0, 0.0]] * 40}, "body.actions.trajectory"),
    ("token past int32", {"tokens": [2**31] * 40}, "body.actions.tokens"),
]


@pytest.mark.parametrize("name, actions, field", IMAGINE_CASES, ids=[c[0] for c in IMAGINE_CASES])
def test_bad_imagine_actions(client, name, actions, field):
    """Actions outside the physical ranges: 422 naming the field."""
    r = _post(client, "/v1/imagine", {"scene": _scene(), "actions": actions})
    assert r.status_code == 422, r.text
    assert any(f.startswith(field) for f in _fields(r)), (field, r.text)


@pytest.mark.parametrize("name, body, field", CASES, ids=[c[0] for c in CASES])
def test_bad_plan_bodies(client, name, body, field):
    """Each bad body: 422 naming the field, no echo."""
    r = _post(client, "/v1/plan", body)
    assert r.status_code == 422, r.text
    assert any(f.startswith(field) for f in _fields(r)), (field, r.text)
    assert MARKER not in r.text


@pytest.mark.parametrize("raw", ['{"scene": ', "not json at all " + MARKER, "[1, 2, 3]"])
def test_malformed_json(client, raw):
    """Malformed JSON is a 422 pointing into the body, without echoing it."""
    r = _post(client, "/v1/plan", None, raw=raw)
    assert r.status_code == 422 and _fields(r) and MARKER not in r.text


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_nan_and_infinity(client, literal):
    """NaN and Infinity are refused, naming the number's field."""
    raw = json.dumps({"scene": _scene()}).replace('"yaw_rate": 0.0', f'"yaw_rate": {literal}')
    r = _post(client, "/v1/plan", None, raw=raw)
    assert r.status_code == 422 and "body.scene.ego.yaw_rate" in _fields(r)


def _frames_scene(frames):
    s = scene_body(CFG, pixels=True)
    s["frames"] = frames
    return s


def test_bad_base64(client):
    """Frames that are not base64 are refused naming the frame."""
    good = scene_body(CFG, pixels=True)["frames"]
    r = _post(client, "/v1/plan", {"scene": _frames_scene([good[0], "%%%" + MARKER, good[2]])})
    assert r.status_code == 422 and "body.scene.frames[1]" in _fields(r) and MARKER not in r.text


def test_not_an_image(client):
    """Bytes that are not PNG/JPEG are refused."""
    junk = base64.b64encode(b"GIF89a" + MARKER.encode() * 10).decode()
    good = scene_body(CFG, pixels=True)["frames"]
    r = _post(client, "/v1/plan", {"scene": _frames_scene([junk, good[1], good[2]])})
    assert r.status_code == 422 and "body.scene.frames[0]" in _fields(r) and MARKER not in r.text


def test_truncated_png(client):
    """A PNG cut short cannot be decoded and is refused, not a 500."""
    good = scene_body(CFG, pixels=True)["frames"]
    cut = base64.b64encode(base64.b64decode(good[0])[:60]).decode()
    r = _post(client, "/v1/plan", {"scene": _frames_scene([cut, good[1], good[2]])})
    assert r.status_code == 422 and "body.scene.frames[0]" in _fields(r)


def test_decompression_bomb_refused_before_decoding(client):
    """A small file that claims a huge image is refused from its header (limit 100k pixels here)."""
    buf = io.BytesIO()
    Image.new("1", (4000, 4000)).save(buf, format="PNG", optimize=True)  # 16M pixels in a few KB
    assert len(buf.getvalue()) < 100_000
    bomb = base64.b64encode(buf.getvalue()).decode()
    good = scene_body(CFG, pixels=True)["frames"]
    r = _post(client, "/v1/plan", {"scene": _frames_scene([bomb, good[1], good[2]])})
    assert r.status_code == 422 and "body.scene.frames[0]" in _fields(r)
    assert "over the limit" in r.json()["error"]["message"]


def test_wrong_image_aspect(client):
    """A frame of another aspect ratio is refused naming the frames."""
    sq = png_b64(np.zeros((64, 64, 3), np.uint8))
    r = _post(client, "/v1/plan", {"scene": _frames_scene([sq, sq, sq])})
    assert r.status_code == 422 and any(f.startswith("body.scene.frames") for f in _fields(r))


def test_wrong_frame_count_pixels(client):
    """Two frames where three are needed is refused."""
    good = scene_body(CFG, pixels=True)["frames"]
    r = _post(client, "/v1/plan", {"scene": _frames_scene(good[:2])})
    assert r.status_code == 422 and "body.scene.frames" in _fields(r)


def test_body_over_the_limit(client):
    """A body over max_body_bytes is a 413, with or without a Content-Length."""
    big = json.dumps({"scene": _scene(), "pad": "x" * 300_000})
    r = _post(client, "/v1/plan", None, raw=big)
    assert r.status_code == 413 and r.json()["error"]["type"] == "payload_too_large"

    def chunks():
        for _ in range(30):
            yield b"x" * 10_000

    r = client.http.post("/v1/plan", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_too_many_counterfactuals(client):
    """More counterfactuals (or lateral offsets) than the limit, per list, are refused naming the list."""
    acc = [[0.0, 0.0]] * 40
    body = {"scene": _scene(), "counterfactuals": [{"accelerations": acc}] * 7, "lateral_offsets": [1.0, 2.0, 3.0]}
    r = _post(client, "/v1/surprise", body)
    assert r.status_code == 422 and "body.counterfactuals" in _fields(r)
    r = _post(client, "/v1/surprise", {"scene": _scene(), "lateral_offsets": [1.0] * 7})
    assert r.status_code == 422 and "body.lateral_offsets" in _fields(r)


@pytest.mark.parametrize(
    "actions, field",
    [
        ({"tokens": [0] * 39}, "body.actions"),
        ({"tokens": [3600] * 40}, "body.actions.tokens"),
        ({"accelerations": [[0.0, 0.0]] * 40, "tokens": [0] * 40}, "body.actions"),
        ({"trajectory": [[1.0, 0.0]] * 12}, "body.actions.trajectory"),
    ],
)
def test_bad_actions(client, actions, field):
    """Action sequences of the wrong length, range or kind name the field."""
    r = _post(client, "/v1/imagine", {"scene": _scene(), "actions": actions})
    assert r.status_code == 422 and any(f.startswith(field) for f in _fields(r)), r.text


def test_surprise_needs_something_to_compare(client):
    """A surprise request without counterfactuals or offsets is refused."""
    r = _post(client, "/v1/surprise", {"scene": _scene()})
    assert r.status_code == 422


def test_unknown_route_and_method(client):
    """Unknown routes are 404 JSON, wrong methods 405 JSON."""
    assert client.http.get("/v1/plans").status_code == 404
    r = client.http.get("/v1/plan")
    assert r.status_code == 405 and r.json()["error"]["type"] == "method_not_allowed"
