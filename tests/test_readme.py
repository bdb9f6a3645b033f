"""The README's promises: its two commands exist and CI runs the test one; every command and the
Python snippet a user would copy from it runs against a real server on the default checkpoint, and
their answers parse; the examples' answers are what the default answers; CLI errors are one line."""

import hashlib
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model_core import ModelConfig, build_model, save_checkpoint
from service.settings import DEFAULT_CHECKPOINT
from tests.service.conftest import start_server

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
DWAM = [sys.executable, "-m", "service.cli"]
EXAMPLES = sorted(p.name for p in (ROOT / "examples").iterdir() if p.is_dir())


def test_two_commands_and_ci_agree():
    """README gives `make serve` and `make test`; the Makefile has both, installs torch pinned and
    first from PyTorch's CPU index by default; .ci/run runs `make test`."""
    assert "    make serve" in README and "    make test" in README
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^serve:", makefile, re.M) and re.search(r"^test:", makefile, re.M)
    assert "torch==2.13.0" in makefile and "TORCH_INDEX ?= https://download.pytorch.org/whl/cpu" in makefile
    ci = (ROOT / ".ci" / "run").read_text()
    assert re.search(r"^make test( TORCH_FLAGS=)?$", ci, re.M)


def readme_commands(prefix: str) -> list[str]:
    """The README's indented command lines that start with ``prefix``, comments dropped."""
    return [line.strip().split("  #")[0].strip() for line in README.splitlines() if line.startswith("    " + prefix)]


@pytest.fixture(scope="module")
def default_server():
    srv = start_server(DEFAULT_CHECKPOINT, max_counterfactuals=8)
    yield srv
    srv.stop()


@pytest.fixture()
def user_dir(tmp_path):
    """A working directory like a clone's root: examples/ in it."""
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    return tmp_path


def _run(cmd: str, url: str, cwd: Path) -> subprocess.CompletedProcess:
    cmd = cmd.replace("http://127.0.0.1:8000", url).replace("localhost:8000", url.removeprefix("http://"))
    args = shlex.split(cmd)
    if args[0] == ".venv/bin/dwam":
        args = DWAM + args[1:]
    if args[len(DWAM)] == "drive":
        args += ["--seconds", "3"]  # the README's episode is 20 s; three show that it drives
    return subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=300)


def test_the_readmes_commands_run_against_a_server(default_server, user_dir):
    """Each `curl` and `dwam` line of the README: it exits 0, curl's answer parses, the pictures
    and the GIF are written, and the summaries say what they promise."""
    curls, dwams = readme_commands("curl "), readme_commands(".venv/bin/dwam ")
    assert curls and len(dwams) >= 5
    for cmd in curls:
        r = _run(cmd, default_server.url, user_dir)
        assert r.returncode == 0, (cmd, r.stderr)
        assert len(json.loads(r.stdout)["results"][0]["samples"][0]["poses"]) == 40
    for cmd in dwams:
        if " serve " in cmd:
            continue  # serving is what the fixture does
        r = _run(cmd, default_server.url, user_dir)
        assert r.returncode == 0, (cmd, r.stderr)
        out = cmd.split("--png ")[-1].split()[0] if "--png" in cmd else cmd.split("--out ")[-1].split()[0]
        assert (user_dir / out).stat().st_size > 0, cmd
        assert "model discrete-wam-tiny" in r.stdout or " seed 0: " in r.stdout, r.stdout


def test_the_readmes_python_snippet(default_server, user_dir, monkeypatch, capsys):
    """The README's Python snippet runs against a real server and prints what it says: the plan's
    pose at 4 s, (x, y, heading), ahead of the car."""
    block = README.split("From Python:")[1].split("## ")[0]
    code = "\n".join(line[4:] for line in block.splitlines() if line.startswith("    "))
    monkeypatch.chdir(user_dir)
    exec(code.replace("http://127.0.0.1:8000", default_server.url), {})
    pose = json.loads(capsys.readouterr().out.strip())
    assert len(pose) == 3 and all(np.isfinite(pose)) and pose[0] > 10  # the merge scene drives at 20 m/s


@pytest.mark.parametrize("name", EXAMPLES)
def test_the_examples_answers_are_the_defaults(default_server, name):
    """Each example's stored plan and surprise answers are what the default answers in fp32 (the
    server of these tests), and its imagine answer's action tokens and per-round entropies."""
    from service.client import Client

    folder = ROOT / "examples" / name
    with Client(default_server.url) as c:
        for route in ("plan", "imagine", "surprise"):
            body = json.loads((folder / f"{route}.json").read_text())
            got, want = c.post(f"/v1/{route}", body), json.loads((folder / f"{route}.answer.json").read_text())
            if route == "plan":
                g, w = got["results"][0]["samples"][0], want["results"][0]["samples"][0]
                assert np.allclose(g["poses"], w["poses"], atol=1e-3) and g["decision"] == w["decision"]
            elif route == "imagine":
                assert got["action_tokens"] == want["action_tokens"] and len(got["frames_png"]) == 4
                for g, w in zip(got["round_stats"], want["round_stats"], strict=True):  # the model's distributions
                    assert abs(g["mean_normalized_entropy"] - w["mean_normalized_entropy"]) < 1e-4
            else:
                assert [i["index"] for i in got["items"]] == [i["index"] for i in want["items"]]
                assert np.allclose([i["surprise"] for i in got["items"]], [i["surprise"] for i in want["items"]])
    assert (folder / "plan.png").exists() and (folder / "imagine.jpg").exists() and (folder / "future-4s.png").exists()


def test_example_scene_copies_an_example(tmp_path):
    out = tmp_path / "body.json"
    r = subprocess.run([*DWAM, "example-scene", "--example", "racetrack", "--route", "surprise", "--out", str(out)])
    assert r.returncode == 0
    assert json.loads(out.read_text()) == json.loads((ROOT / "examples/racetrack/surprise.json").read_text())
    r = subprocess.run([*DWAM, "example-scene", "--example", "moon"], capture_output=True, text=True)
    assert r.returncode == 2 and "highway-dense" in r.stderr


def test_cli_errors_are_one_line(tmp_path):
    """A bad body is one line naming the field (no pydantic prefix, a model-level error says
    `body`); a bad checkpoint is one line naming the file and the field; --debug gives the traceback."""
    body = json.loads((ROOT / "examples/merge/surprise.json").read_text())
    del body["lateral_offsets"], body["factual"]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(body))
    r = subprocess.run([*DWAM, "surprise", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip() == (
        f"dwam surprise: {bad}: body: give counterfactuals or lateral_offsets (or both)"
    )
    body = json.loads((ROOT / "examples/merge/plan.json").read_text())
    body["scene"]["ego"]["velocity"] = [1.0]
    bad.write_text(json.dumps(body))
    r = subprocess.run([*DWAM, "plan", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "body.scene.ego.velocity" in r.stderr
    ck = tmp_path / "ck"
    save_checkpoint(build_model(ModelConfig.from_name("test")), ck)
    raw = json.loads((ck / "config.json").read_text())
    raw["model"]["n_layers"] = "six"
    (ck / "config.json").write_text(json.dumps(raw))
    manifest = json.loads((ck / "MANIFEST.json").read_text())  # the edit made on purpose: hashes agree
    manifest["files"]["config.json"] = hashlib.sha256((ck / "config.json").read_bytes()).hexdigest()
    (ck / "MANIFEST.json").write_text(json.dumps(manifest))
    plan = str(ROOT / "examples/merge/plan.json")
    r = subprocess.run([*DWAM, "plan", plan, "--checkpoint", str(ck)], capture_output=True, text=True)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "config.json: model: n_layers: must be an integer" in lines[0]
    r = subprocess.run([*DWAM, "plan", plan, "--checkpoint", str(ck), "--debug"], capture_output=True, text=True)
    assert r.returncode != 0 and "Traceback" in r.stderr


def test_the_one_shot_without_a_server_matches_the_example(tmp_path):
    """`dwam plan` on a local fp32 model gives the example's answer (`--json`) and a picture."""
    png = tmp_path / "p.png"
    r = subprocess.run(
        [*DWAM, "plan", str(ROOT / "examples/roundabout/plan.json"), "--dtype", "fp32", "--json", "--png", str(png)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.rsplit("wrote ", 1)[0])
    want = json.loads((ROOT / "examples/roundabout/plan.answer.json").read_text())
    assert np.allclose(got["results"][0]["samples"][0]["poses"], want["results"][0]["samples"][0]["poses"], atol=1e-3)
    assert png.stat().st_size > 0


def test_the_openapi_examples_are_a_real_scene_and_frames_say_what_to_send(default_server):
    import httpx

    spec = httpx.get(default_server.url + "/openapi.json").json()
    c = spec["components"]["schemas"]
    want = json.loads((ROOT / "examples/highway-dense/plan.json").read_text())
    assert c["PlanRequest"]["examples"] == [want]
    desc = c["SceneIn"]["properties"]["frames"]["description"]
    assert "48 m ahead, 16 m behind, 16 m to each side" in desc and "0.5 s apart" in desc
