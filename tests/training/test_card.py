"""The model card's Markdown: every table the evaluation report holds."""

from training.card_markdown import markdown


def test_the_card_has_the_model_card_sections_and_rounded_tables():
    """Model details, intended and out-of-scope use, data, evaluation (closed loop in whole
    percent, by policy and scenario), limitations, how to load, and how to reproduce it: its
    recipes in order, each with its make target."""
    from model_core import ModelConfig

    row = {"episodes": 2, "collision_rate": 0.5, "offroad_rate": 0.0, "failure_rate": 0.5, "progress_m": 100.0}
    row["mean_speed"] = 10.0
    by = {"merge": {**row, "collision_rate": 1.0}, "racetrack": {**row, "offroad_rate": 1.0}}
    card = {
        "name": "m",
        "data": "logs (seeds 1-2; two kinds); split by seed",
        "commands": ["python -m training.collect"],
        "recipes": [
            {"recipe": "recipes/a.toml", "make": "make a", "description": "the start", "out": "checkpoints/a"},
            {"recipe": "recipes/b.toml", "make": "make b", "description": "on top", "out": None},
        ],
        "training_steps": {"stage1": 3},
        "training_seconds": {"stage1": 120},
        "evaluation": {
            "closed_loop": {p: {**row, "by_scenario": by} for p in ("model", "constant_velocity")},
            "decisions": {
                "scenes": 40,
                "top_d": 16,
                "plan_spread_4s_m": 9.04,
                "reachable_spread_4s_m": 10.1,
                "coarse_spread_4s_m": 20.0,
                "following_error_4s_m": 2.26,
                "to_own_coarse_4s_m": 15.0,
                "to_argmax_plan_4s_m": 11.0,
                "accel_slope": 0.5,
                "braking_decision_accel": -4.0,
                "braking_plan_accel": -1.2,
                "served_plan_accel": 0.1,
                "braking_plans_share": 0.75,
            },
        },
        "limitations": ["it collides"],
    }
    text = markdown(card, ModelConfig.from_name("test").to_dict(), 1_234_567)
    heads = [line for line in text.splitlines() if line.startswith("## ")]
    assert heads == [
        "## Model details",
        "## Intended use",
        "## Out of scope",
        "## Training data",
        "## Evaluation",
        "## Limitations and failure modes",
        "## How to load",
        "## Reproduce",
    ]
    assert "1.2 M parameters" in text and "stage1 3 steps (2 min" in text
    assert "- logs (seeds 1-2; two kinds)\n- split by seed" in text  # bullets split outside parentheses
    assert "| model | 50% | 0% | 50% | 10.0 |" in text and "| constant velocity | 50% | 0% | 50% | 10.0 |" in text
    assert "| scenario | model | constant velocity |" in text
    assert "| merge | 100% / 0% | 100% / 0% |" in text and "| racetrack | 50% / 100% | 50% / 100% |" in text
    assert (
        "plans spread 9.0 m where the decisions ask 10.1 m within the grid (coarse 20.0 m); following error 2.3 m"
        in text
    )
    assert "- it collides" in text
    reproduce = text[text.index("## Reproduce") :]
    assert (
        "| `make a` | `recipes/a.toml` | the start (`checkpoints/a`) |\n| `make b` | `recipes/b.toml` | on top |"
        in (reproduce)
    )
    assert len(reproduce.splitlines()) <= 40 and "python -m training.collect" not in text


def test_describe_logs_tells_the_drawn_logs_from_the_clean_ones(tmp_path):
    """Logs with a braking lead car, a drawn speed or a drawn time gap are named with their seeds,
    scenarios and ranges, and not counted as clean driving."""
    import json

    import numpy as np

    from training.card import describe_logs

    base = {"split": "train", "image": [128, 256], "camera_px_per_m": 4.0}
    rows = [
        ("merge", 1, {}),
        ("merge", 2, {"perturbed": True, "push_scale": 0.3}),
        ("highway-dense", 602, {"lead_brakes": [[59, 2.6], [152, 4.0]], "headway_s": 0.7, "drawn_speed": None}),
        ("merge", 603, {"lead_brakes": [], "headway_s": 1.4, "drawn_speed": None}),
        ("roundabout", 702, {"lead_brakes": None, "drawn_speed": 4.5}),
        ("racetrack", 705, {"lead_brakes": None, "drawn_speed": 7.2}),
        ("highway-sparse", 801, {"lead_brakes": None, "drawn_speed": None, "headway_s": 0.9, "headway_drawn": True}),
        ("merge", 4, {"lead_brakes": None, "drawn_speed": None, "headway_s": 1.5, "headway_drawn": False}),
    ]
    (tmp_path / "train").mkdir()
    for scenario, seed, extra in rows:
        meta = {**base, "scenario": scenario, "seed": seed, **extra}
        np.savez(tmp_path / "train" / f"{scenario}-{seed:05d}.npz", meta=json.dumps(meta))
    text = describe_logs(tmp_path)
    assert "in 1 scenarios (merge): 3 episodes, clean driving on seeds 1-4" in text
    assert "recovery driving" in text and "on seeds 2-2 (pushes x0.3)" in text
    assert "braking lead cars: 2 episodes (seeds 602-603, highway-dense, merge; 2 brakes of the car ahead" in text
    assert "time gap 0.70-1.40 s" in text
    assert "drawn speeds: 2 episodes (seeds 702-705, racetrack, roundabout; the expert at 4.5-7.2 m/s)" in text
    assert "drawn time gaps: 1 episodes (seeds 801-801, highway-sparse; the expert's time gap 0.90-0.90 s)" in text


def test_a_post_trained_checkpoint_gets_its_initial_models_card_and_its_own_figures(tmp_path):
    """card --post-trained: the run's weights under the initial model's card (data, its commands
    first), the post-training's settings and the run's evaluation; the copy loads (its manifest
    made anew) and carries MODEL_CARD.md."""
    import json

    from model_core import ModelConfig, build_model, load_checkpoint, save_checkpoint
    from training import card as card_module

    model = build_model(ModelConfig.from_name("test"), seed=0)
    base_card = {"name": "base", "trained": True, "data": "logs; split by seed", "commands": ["python -m a"]}
    save_checkpoint(model, tmp_path / "base", card=base_card)
    run = tmp_path / "run"
    post = {"method": "grpo", "steps": 3, "states_per_step": 2, "group": 4, "init": str(tmp_path / "base")}
    save_checkpoint(model, run / "checkpoint", card={"name": "post", "post_training": post})
    (run / "eval").mkdir()
    row = {"episodes": 1, "collision_rate": 1.0, "offroad_rate": 0.0, "progress_m": 9.0, "mean_speed": 9.0}
    closed = {"model": {**row, "per_episode": {"merge": [{"collision": True}]}}}
    (run / "eval" / "report.json").write_text(json.dumps({"split": "test", "scenes": 7, "closed_loop": closed}))
    (tmp_path / "commands.json").write_text(json.dumps(["python -m training.grpo"]))
    out = tmp_path / "default"
    card_module.main(
        ["--post-trained", str(run), "--base", str(tmp_path / "base"), "--out", str(out)]
        + ["--commands", str(tmp_path / "commands.json"), "--recipe", str(card_module.ROOT / "recipes" / "grpo.toml")]
    )
    card = load_checkpoint(out).card
    assert card["name"] == "post" and card["data"] == base_card["data"] and card["post_training"] == post  # init: base
    # every figure, not the episode by episode outcomes
    assert card["evaluation"] == {"split": "test", "scenes": 7, "closed_loop": {"model": row}}
    assert card["commands"] == ["python -m a", "python -m training.grpo"]
    assert card["recipes"][-1]["recipe"] == "recipes/grpo.toml" and card["recipes"][-1]["make"] == "make grpo"
    text = (out / "MODEL_CARD.md").read_text()
    assert "Post-training: GRPO" in text and "| `make grpo` | `recipes/grpo.toml` |" in text


def test_a_decision_head_card_keeps_the_bases_world_model_unless_the_run_measured_it(tmp_path):
    """card --decision-head: the base's card (data, commands and recipes first) with the fit's
    report; the policy's sections the new head changes are dropped, the test closed loop is the
    run's beside the base's other policies on the same seeds, the validation closed loop beside
    the oracle; the world model's figures are the run's where its test evaluation has them.
    Seeds that differ from the base's are refused."""
    import json

    import pytest

    from model_core import ModelConfig, build_model, load_checkpoint, save_checkpoint
    from training import card as card_module

    row = {"episodes": 2, "collision_rate": 0.5, "offroad_rate": 0.0, "failure_rate": 0.5, "mean_speed": 10.0}
    row |= {"seeds": [0], "by_scenario": {"merge": {"collision_rate": 0.5, "offroad_rate": 0.0, "mean_speed": 10.0}}}
    world = {"token_accuracy": 0.2, "psnr_db": 20.0, "scenes": 4}
    base_card = {
        "name": "base",
        "data": "logs; split by seed",
        "commands": ["python -m a"],
        "recipes": [{"recipe": "recipes/default.toml", "make": "make data train evaluate", "description": "d"}],
        "evaluation": {
            "open_loop": {"model": {}},
            "world_model": world,
            "closed_loop": {"model": row, "expert": {**row, "collision_rate": 0.0}},
        },
    }
    model = build_model(ModelConfig.from_name("test"), seed=0)
    save_checkpoint(model, tmp_path / "base", card=base_card)
    run = tmp_path / "run"
    fit = {"paths": "arcs-8m", "train": {"states": 9}, "val": {"agreement": 0.7, "informative": 5}}
    save_checkpoint(model, run / "checkpoint", card={"name": "fitted", "decision_head": fit})
    better = {**row, "collision_rate": 0.0, "failure_rate": 0.0}
    measured = {**world, "token_accuracy": 0.3, "objects": []}
    for name, report in (
        ("eval-test", {"closed_loop": {"model": better}, "world_model": measured}),
        ("eval-val", {"closed_loop": {"model": {**better, "seeds": [1]}}}),
    ):
        (run / name).mkdir()
        (run / name / "report.json").write_text(json.dumps(report))
    oracle = tmp_path / "oracle.json"
    oracle.write_text(json.dumps({"seeds": [1], "vocabulary": "arcs-8m", "oracle": {**better, "seeds": [1]}}))
    recipe = str(card_module.ROOT / "recipes" / "decision-head.toml")
    args = ["--decision-head", str(run), "--base", str(tmp_path / "base"), "--oracle", str(oracle), "--recipe", recipe]
    card_module.main([*args, "--out", str(tmp_path / "default")])
    card = load_checkpoint(tmp_path / "default").card
    assert card["name"] == "fitted" and card["decision_head"]["init"] == str(tmp_path / "base")
    assert "open_loop" not in card["evaluation"] and card["evaluation"]["world_model"] == measured
    assert card["evaluation"]["closed_loop"] == {
        "model": better,
        "expert": base_card["evaluation"]["closed_loop"]["expert"],
    }
    assert list(card["validation_closed_loop"]) == ["model", "oracle, arcs-8m"]
    assert card["commands"][0] == "python -m a" and card["commands"][-1].startswith("python -m training.card")
    assert [r["make"] for r in card["recipes"]] == ["make data train evaluate", "make decision-head"]
    (run / "eval-test" / "report.json").write_text(json.dumps({"closed_loop": {"model": {**better, "seeds": [5]}}}))
    with pytest.raises(SystemExit, match="closed-loop seeds"):
        card_module.main([*args, "--out", str(tmp_path / "again")])


def test_a_scene_term_card_keeps_the_bases_head_and_its_oracle_rows(tmp_path):
    """card --decision-head on a run that added the scene term (``training.scene``): the head is
    the base's, the scene head's report is the run's (its init the base), the validation closed
    loop keeps the base's oracle and expert rows on the same seeds, and the card says what the
    term found; on a run that fitted the head again on that, the head's report is the run's."""
    import json
    import shutil

    from model_core import ModelConfig, build_model, load_checkpoint, save_checkpoint
    from training import card as card_module

    row = {"episodes": 2, "collision_rate": 0.5, "offroad_rate": 0.0, "failure_rate": 0.5, "mean_speed": 10.0}
    row |= {"seeds": [1], "by_scenario": {"merge": {"collision_rate": 0.5, "offroad_rate": 0.0, "mean_speed": 10.0}}}
    head = {"paths": "arcs-8m", "train": {"states": 9}, "val": {"agreement": 0.7, "informative": 5}}
    base_card = {
        "name": "head",
        "data": "logs",
        "commands": ["python -m a"],
        "recipes": [{"recipe": "recipes/decision-head.toml", "make": "make decision-head", "description": "d"}],
        "evaluation": {"closed_loop": {"model": row, "expert": {**row, "collision_rate": 0.0}}},
        "decision_head": head,
        "validation_closed_loop": {"model": row, "oracle, arcs-8m": {**row, "collision_rate": 0.0}},
    }
    model = build_model(ModelConfig.from_name("test"), seed=0)
    save_checkpoint(model, tmp_path / "base", card=base_card)
    run = tmp_path / "run"
    perception = {"car_cell_auroc": 0.99, "car_centre_error_median_m": 0.5, "car_velocity_error_median_mps": 1.4}
    perception |= {"car_velocity_error_at_ego_velocity_mps": 1.9, "road_accuracy": 0.97}
    perception |= {"car_recall": 0.85, "car_precision": 0.71}
    scene = {"steps": 10, "car_weight": 4.0, "val": {**perception, "agreement": 0.73, "agreement_without": 0.71}}
    calibration = {"ece": 0.021, "reliability": [{"bin": [0.0, 0.1], "count": 7, "risk": 0.04, "unsafe": 0.0}]}
    judged = {"counterfactuals": 7, "unsafe": 2, "safe": 5, "surprise": 0.7, "distance_m": 0.9, "risk": 0.96}
    risk = {"features": ["contact", "distance"], "scenes": 3, "val": {**judged, "calibration": calibration}}
    save_checkpoint(model, run / "checkpoint", card={**base_card, "scene_head": scene, "risk": risk})
    better = {**row, "collision_rate": 0.1, "failure_rate": 0.1}
    surprise = {"spearman_per_scene_mean": -0.3, "spearman_pooled": -0.2}
    surprise |= {"unsafe_vs_safe": {**judged, "risk": 0.93, "calibration": {**calibration, "ece": 0.033}}}
    for name in ("eval-test", "eval-val"):
        (run / name).mkdir()
        report = {"split": name[5:], "closed_loop": {"model": better}}
        report |= {"surprise": surprise} if name == "eval-test" else {}
        (run / name / "report.json").write_text(json.dumps(report))
    recipe = str(card_module.ROOT / "recipes" / "scene.toml")
    card_module.main(["--decision-head", str(run), "--base", str(tmp_path / "base"), "--recipe", recipe,
                      "--out", str(tmp_path / "default")])  # fmt: skip
    card = load_checkpoint(tmp_path / "default").card
    assert card["decision_head"] == head and card["scene_head"] == {**scene, "init": str(tmp_path / "base")}
    assert card["validation_closed_loop"] == {"model": better, "oracle, arcs-8m": {**row, "collision_rate": 0.0}}
    assert [r["make"] for r in card["recipes"]] == ["make decision-head", "make default"]
    text = (tmp_path / "default" / "MODEL_CARD.md").read_text()
    assert "Scene term:" in text and "on 73% of the validation states (71% without)" in text
    assert "a car's cell weighted 4;" in text and "85% of them at a precision of 71%" in text
    assert card["risk"] == risk and card["evaluation"]["surprise"] == surprise
    assert "calibrated on 7 counterfactuals of 3 validation scenes" in text and "AUROC 0.96" in text
    assert "of the risk 0.93 (expected calibration error 0.033)" in text and "| 0.0-0.1 | 7 | 0.04 | 0.00 |" in text
    # the head fitted again on that model (``outcomes fit --objective reward``): the head's report is
    # the new run's (its init that model), the scene term's stays
    refit = {**head, "objective": "reward", "val": {**head["val"], "served_score": 0.903}}
    again = tmp_path / "refit"
    save_checkpoint(model, again / "checkpoint", card={**card, "decision_head": refit})
    shutil.copytree(run / "eval-test", again / "eval-test")
    shutil.copytree(run / "eval-val", again / "eval-val")
    card_module.main(["--decision-head", str(again), "--base", str(tmp_path / "default"), "--recipe", recipe,
                      "--out", str(tmp_path / "next")])  # fmt: skip
    fitted = load_checkpoint(tmp_path / "next").card
    assert fitted["decision_head"] == {**refit, "init": str(tmp_path / "default")}
    assert fitted["scene_head"] == card["scene_head"] and fitted["risk"] == risk
    text = (tmp_path / "next" / "MODEL_CARD.md").read_text()
    assert "by the decision-level objective E_p[R]" in text and "its pick scoring 0.903 on average" in text
