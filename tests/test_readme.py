"""The README's promises: its two commands exist and CI runs the test one; its CLI example works."""

import json
import re
import subprocess
import sys
from pathlib import Path

from model_core import ModelConfig, build_model, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def test_two_commands_and_ci_agree():
    """README gives `make serve` and `make test`; the Makefile has both; .ci/run runs `make test`."""
    readme = (ROOT / "README.md").read_text()
    assert "    make serve" in readme and "    make test" in readme
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^serve:", makefile, re.M) and re.search(r"^test:", makefile, re.M)
    assert "torch==2.13.0" in makefile  # pinned and installed before the project
    ci = (ROOT / ".ci" / "run").read_text()
    assert re.search(r"^make test$", ci, re.M)


def test_cli_example_from_the_readme(tmp_path):
    """`dwam example-scene` then `dwam plan scene.json --png plan.png` work on a checkpoint."""
    ck = tmp_path / "ck"
    save_checkpoint(build_model(ModelConfig.from_name("test")), ck)
    scene, answer, png = tmp_path / "scene.json", tmp_path / "answer.json", tmp_path / "plan.png"
    run = [sys.executable, "-m", "service.cli"]
    subprocess.run([*run, "example-scene", "--out", str(scene), "--checkpoint", str(ck)], cwd=ROOT, check=True)
    subprocess.run(
        [*run, "plan", str(scene), "--checkpoint", str(ck), "--out", str(answer), "--png", str(png)],
        cwd=ROOT,
        check=True,
    )
    body = json.loads(answer.read_text())
    assert len(body["results"][0]["samples"][0]["poses"]) == 40 and png.stat().st_size > 0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"scene": {"frame_tokens": [[0] * 8] * 3, "ego": {"velocity": [1.0]}}}))
    r = subprocess.run([*run, "plan", str(bad), "--checkpoint", str(ck)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "velocity" in r.stderr


def test_cli_errors_are_one_line(tmp_path):
    """A bad checkpoint is one line naming the file and the field; --debug gives the traceback."""
    ck = tmp_path / "ck"
    save_checkpoint(build_model(ModelConfig.from_name("test")), ck)
    raw = json.loads((ck / "config.json").read_text())
    raw["model"]["n_layers"] = "six"
    (ck / "config.json").write_text(json.dumps(raw))
    run = [sys.executable, "-m", "service.cli"]
    r = subprocess.run(
        [*run, "example-scene", "--checkpoint", str(ck), "--out", str(tmp_path / "s.json")],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "config.json: model: n_layers: must be an integer" in lines[0]
    r = subprocess.run(
        [*run, "example-scene", "--checkpoint", str(ck), "--out", str(tmp_path / "s.json"), "--debug"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert r.returncode != 0 and "Traceback" in r.stderr
