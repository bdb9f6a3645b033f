"""The whole training pipeline on the test preset, tiny budgets: real highway-env logs, the
VQ-VAE stage, the scene dataset with decision labels, three transformer stages, the exported
checkpoint (LoRA merged at load) planning through the engine, and its evaluation."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("highway_env")

from model_core import PlanOptions, Scene, load_checkpoint  # noqa: E402
from training import card, collect, dagger, dataset, evaluate, offsets, probes, train, vq  # noqa: E402
from training.log_format import Episode, scene_at, split_of  # noqa: E402
from training.sim import env as sim_env  # noqa: E402


@pytest.mark.slow
def test_pipeline_end_to_end(tmp_path, engine, monkeypatch):
    """collect (+ DAgger forks of a model's driving) -> vq -> dataset over both -> stages 1-3 with a
    mix of the two -> checkpoint -> plan; a further stage 3 from given weights."""
    logs, run, forks = tmp_path / "logs", tmp_path / "run", tmp_path / "dagger"
    for seed in (2, 0, 1):  # one episode each for train, test, val
        collect._job(("merge", seed, str(logs), {}))
    path = collect.episode_path(logs, "merge", 2)
    ep = Episode.load(path)
    meta = json.loads(str(np.load(path)["meta"]))
    assert meta["split"] == split_of(2) == "train" and ep.frames.shape[1:] == (128, 256, 3)
    assert ep.frames.std() > 5  # real rendering, not black frames
    assert len(ep.frame_steps) == len(ep.frames) == len(ep.drivable)
    text = card.describe_logs(logs)
    assert "3 episodes, clean driving on seeds 0-2" in text and "recovery" not in text
    rec = scene_at(ep, 4)
    assert rec is not None and rec.future.shape == (40, 3) and rec.raster.any()

    dagger._engine = engine  # a random model of the test preset drives
    dagger._job(("merge", 2, str(forks), 3.0, 1.0, True, True))
    offset_logs = tmp_path / "offsets"
    offsets._job(("merge", 2, str(offset_logs), 3.0, 0.5, 1.5, 0.05))
    text = card.describe_logs(logs, forks, offset_logs)
    assert "3 episodes, clean driving on seeds 0-2" in text
    assert "DAgger: 1 forks (" in text and f"model {engine.checkpoint_id} on training seeds 2-2" in text
    assert "lane offsets: 2 logs" in text and "training seeds 2-2 (1 seeds x 1 scenarios)" in text

    vq.main(["--logs", str(logs), "--run", str(run), "--preset", "test", "--steps", "4", "--batch", "4"])
    dataset.main(["--logs", str(logs), str(forks), "--run", str(run), "--preset", "test", "--workers", "1"])
    with np.load(run / "scenes_train.npz") as z:
        scenes = dict(z)
    assert scenes["ctx_tokens"].shape[1:] == (3, 8) and np.allclose(scenes["weights"].sum(-1), 1.0, atol=1e-5)
    assert list(scenes["sources"]) == [str(logs), str(forks)] and (scenes["source"] == 1).sum() == 1  # one fork
    assert all(e.startswith("merge-00002") for e in scenes["episode"])
    dataset.main(["--logs", str(forks), "--run", str(run), "--preset", "test", "--splits", "train", "--append"])
    more = np.load(run / "scenes_train.npz")
    assert list(more["sources"]) == [str(logs), str(forks), str(forks)] and list(more["source"]) == [0] * (
        len(scenes["frame"]) - 1
    ) + [1, 2]
    assert np.array_equal(more["ctx_tokens"][-1], more["ctx_tokens"][-2])  # the same fork, appended again
    np.savez(run / "scenes_train.npz", **scenes)  # back to the two sources
    # labels made again in place: a set built by the same tokenizer is unchanged, a spoilt label mended
    spoilt = {**scenes, "accel": scenes["accel"].copy()}
    spoilt["accel"][0] += 1.0
    np.savez(run / "scenes_train.npz", **spoilt)
    relabel = ["--run", str(run), "--preset", "test", "--splits", "train", "--relabel", "--workers", "1"]
    dataset.main(relabel)
    with np.load(run / "scenes_train.npz") as z:
        assert all(np.array_equal(z[k], scenes[k]) for k in scenes)
    out = tmp_path / "checkpoint"
    mix = ["--mix", "0.7", "0.3"]
    train.main(["--run", str(run), "--preset", "test", "--steps", "3", "3", "3", "--out", str(out), *mix])
    assert (out / "adapter_model.safetensors").is_file()
    report = json.loads((run / "train_report.json").read_text())
    assert report["stage2"]["mix"] == {str(logs): 0.7, str(forks): 0.3}
    again = ["--run", str(run), "--preset", "test", "--stage", "3", "--steps", "3", "3", "6"]
    train.main([*again, "--init", str(run / "stage2.safetensors"), "--full-noise", "0.5", "--brake-weight", "3"])
    report = json.loads((run / "train_report.json").read_text())
    assert report["stage3"]["init"] == str(run / "stage2.safetensors") and report["stage3"]["steps"] == 6
    assert report["stage3"]["full_noise"] == 0.5 and report["stage3"]["brake_weight"] == 3.0
    for stage in (1, 2, 3):
        assert (run / f"stage{stage}.jsonl").read_text().strip()
    engine = load_checkpoint(out)
    assert engine.card["trained"] is True
    scene = Scene(velocity=tuple(rec.velocity), command=rec.command, frames=ep.frames[rec.context_frames])
    (res,) = engine.plan([scene], PlanOptions(rounds=2))
    assert np.isfinite(res.samples[0].poses).all()

    # the evaluation's command on the test split (one merge episode, seed 0), the closed loop
    # screened with one policy: every scenario driven once at that seed
    ev = tmp_path / "eval"
    skip = ["--skip", "schedulers", "lane_response", "--policies", "constant_velocity"]
    skip += ["--closed-loop-seeds", "1"]
    evaluate.main(["--checkpoint", str(out), "--logs", str(logs), "--run", str(run), "--out", str(ev), *skip])
    report = json.loads((ev / "report.json").read_text())
    assert report["split"] == "test" and report["scenes"] > 0
    assert {"model", "log", "constant_velocity"} <= set(report["open_loop"]) and "schedulers" not in report
    assert list(report["closed_loop"]) == ["constant_velocity"]
    assert report["braking"]["braking_scenes"] >= 2  # the merge episode brakes twice
    assert -1.0 < report["braking"]["correlation"] <= 1.0
    objects = report["world_model"]["objects"]  # per horizon, the model beside its two yardsticks
    assert [o["horizon_s"] for o in objects] == [2.0, 4.0]  # the test preset: 2 future frames, 2 s apart
    assert all(o[k]["frames"] == report["world_model"]["scenes"] for o in objects for k in evaluate.WORLD_ROWS)
    judged = report["surprise"]["unsafe_vs_safe"]
    assert judged["unsafe"] + judged["safe"] > 0 and set(judged["by_scenario"]) <= set(sim_env.SCENARIOS)

    # the braking response of plans that are the log's own future: slope 1, no distance error
    def oracle(engine, recs, options):
        tok = engine.tokenizer
        acc = [tok.trajectory_to_accelerations(r.future, r.velocity) for r in recs]
        return [
            SimpleNamespace(samples=[SimpleNamespace(poses=r.future, accelerations=a)])
            for r, a in zip(recs, acc, strict=True)
        ]

    monkeypatch.setattr(probes, "to_scene", lambda ep, rec: rec)
    monkeypatch.setattr(probes, "plan_all", oracle)
    exact = probes.braking_response(load_checkpoint(out), str(logs), "test")
    assert exact["braking_scenes"] == report["braking"]["braking_scenes"] and exact["log_accel"] < -0.5
    assert np.isclose(exact["slope"], 1.0) and np.isclose(exact["correlation"], 1.0)
    assert exact["model_accel"] == pytest.approx(exact["log_accel"]) and exact["distance_error_4s_m"] < 1e-6
    closed = report["closed_loop"]["constant_velocity"]
    assert closed["seeds"] == [0] and closed["episodes"] == len(sim_env.SCENARIOS)
    assert (ev / "loss_curves.png").stat().st_size > 0
