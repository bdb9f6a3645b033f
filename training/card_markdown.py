"""A model card as Markdown (``MODEL_CARD.md``), from the card a checkpoint's config.json holds
(``training.card`` writes both)."""

from __future__ import annotations

INTENDED_USE = [
    "Planning, imagining and counterfactual scoring in highway-env scenes like its training logs (the six "
    "scenarios below, the bird's-eye camera of the README's input contract), through the service or the engine.",
    "A working default for developing and load-testing the serving stack, and a baseline for research on "
    "world-action models, post-training and schedulers.",
]
OUT_OF_SCOPE = [
    "Any real vehicle, and any use where a plan's safety matters: it collides and leaves the road in "
    "highway-env's closed loop far more often than the expert that made its logs (below).",
    "Real camera images, other renderers or other camera geometries: it has only seen highway-env's render.",
    "Traffic and roads unlike the logs': intersections, pedestrians, reversing, speeds above about 30 m/s.",
]


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _num(x: float | None, digits: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _objects(m: dict) -> str:
    """A horizon's car metrics: recall / precision / centre error."""
    return f"{_num(m['recall'])} / {_num(m['precision'])} / {_num(m['centre_error_m'])} m"


def _bullets(text: str) -> list[str]:
    """``describe_logs``' one sentence, split into bullets at its semicolons outside parentheses."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += {"(": 1, ")": -1}.get(ch, 0)
        if ch == ";" and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    return [f"- {p.strip()}" for p in [*parts, text[start:]]]


def markdown(card: dict, config: dict | None = None, n_parameters: int | None = None, adapter: bool = True) -> str:
    """The model card in the usual form: details, intended and out-of-scope use, training data,
    evaluation (rounded), limitations, how to load, and how to reproduce it (its recipes, in order)."""
    ev = card.get("evaluation") or {}
    lines = [f"# {card['name']}", ""]
    lines += [
        "Discrete-WAM, a discrete vision-action world-policy model for driving, trained on highway-env logs: "
        "one decoder that plans (a decision token, then 40 action tokens edited in parallel), imagines future "
        "camera frames for given actions, and scores how surprising counterfactual actions are.",
        "",
        "## Model details",
        "",
    ]
    if config:
        m = config
        lines += [
            f"- Decoder: Qwen3-style, {m['n_layers']} layers, width {m['d_model']}, {m['n_heads']} heads "
            f"({m['n_kv_heads']} KV), interleaved MRoPE"
            + (f"; {n_parameters / 1e6:.1f} M parameters with the VQ-VAE" if n_parameters else "")
            + ".",
            f"- Vision: a VQ-VAE, {m['codebook_size']} codes, {m['image_height'] // m['patch_size']}x"
            f"{m['image_width'] // m['patch_size']} tokens per {m['image_width']}x{m['image_height']} frame; "
            f"{m['n_context_frames']} context frames {m['context_frame_interval_s']:g} s apart; "
            f"{m['n_future_frames']} imagined frames {m['future_frame_interval_s']:g} s apart.",
            f"- Actions: {m['n_action_tokens']} tokens at {1 / m['action_dt']:g} Hz, each one of a "
            f"{m['action_grid']}x{m['action_grid']} grid of accelerations within +-{m['accel_max']:g} m/s^2; "
            f"decisions: {m['n_lateral']} lateral paths x {m['n_longitudinal']} speed profiles.",
        ]
    lines += [
        "- Weights: bf16 safetensors, memory-mapped at load"
        + (", the LoRA adapter of the last stage merged at load." if adapter else ", every stage's adapter merged in."),
        "- Training: "
        + ", ".join(f"{k} {v} steps" for k, v in card.get("training_steps", {}).items())
        + f" ({sum(card.get('training_seconds', {}).values()) / 60:.0f} min on 2 CPU cores).",
    ]
    if card.get("post_training"):
        pt = card["post_training"]
        lines.append(
            f"- Post-training: {pt['method'].upper()} (the paper's section 3.2), {pt['steps']} steps of "
            f"{pt['states_per_step']} states x {pt['group']} plans from {pt['init']}."
        )
    if dh := card.get("decision_head"):
        terms = " with its path term" if (config or {}).get("decision_path_head") else ""
        tube = (config or {}).get("decision_tube_mps2")
        objective = (
            ", by the decision-level objective E_p[R] + tau H(p) (the decision best on average among the "
            "states that look alike)"
            if dh.get("objective") == "reward"
            else ""
        )
        score = f", its pick scoring {dh['val']['served_score']:.3f} on average" if "served_score" in dh["val"] else ""
        lines.append(
            f"- Decision head{terms}: fitted to every decision's outcome ({dh['paths']}) on "
            f"{dh['train']['states']} states (`training.outcomes`{objective}); it agrees with the privileged oracle "
            f"(within 0.05 of the best score) on {_pct(dh['val']['agreement'])} of {dh['val']['informative']} "
            f"validation states{score}"
            + (f"; every plan keeps within {tube:g} m/s^2 of its decision's controls (the tube)." if tube else ".")
        )
    if sc := card.get("scene_head"):
        v = sc["val"]
        lines.append(
            "- Scene term: the other cars and the road read off the context frames' tokens "
            f"(`training.scene`, {sc.get('layers', 2)} convolutions, {sc['steps']} steps, a car's cell weighted "
            f"{sc.get('car_weight', 1):g}; validation: cars found at cell AUROC {v['car_cell_auroc']:.3f}, "
            f"{_pct(v['car_recall'])} of them at a precision of {_pct(v['car_precision'])}, "
            f"their centres within {v['car_centre_error_median_m']:.2f} m (median), "
            f"their velocities within {v['car_velocity_error_median_mps']:.1f} m/s where every car at the ego's "
            f"velocity is {v['car_velocity_error_at_ego_velocity_mps']:.1f} m/s off, the road right at "
            f"{_pct(v['road_accuracy'])} of 0.5 m cells), every decision's coarse trajectory judged against them "
            "(contact, time on the road, time to collision) and ruled out where it fails; with it the head agrees "
            f"with the oracle on {_pct(v['agreement'])} of the validation states ({_pct(v['agreement_without'])} "
            "without)."
        )
    if rk := card.get("risk"):
        v = rk["val"]
        lines.append(
            "- Risk of a counterfactual (`/v1/surprise`'s `risk`): a logistic of the scene term's check of its "
            f"trajectory and its surprise ({', '.join(rk['features'])}), calibrated on {v['counterfactuals']} "
            f"counterfactuals of {rk['scenes']} validation scenes (`training.risk`): there AUROC {_num(v.get('risk'))} "
            f"unsafe against safe (surprise {_num(v['surprise'])}, the distance from the factual path "
            f"{_num(v['distance_m'])}), expected calibration error {v['calibration']['ece']:.3f}."
        )
    lines += ["", "## Intended use", ""] + [f"- {x}" for x in INTENDED_USE]
    lines += ["", "## Out of scope", ""] + [f"- {x}" for x in OUT_OF_SCOPE]
    lines += ["", "## Training data", ""] + _bullets(card["data"])
    lines += ["", "## Evaluation", ""]
    if ev.get("open_loop"):
        lines += [
            f"Open loop on the test split ({ev.get('scenes', '?')} scenes; L2 in metres at 1-4 s, PDMS a "
            "NAVSIM-style score against the logged future):",
            "",
            "| plans | L2 1 s | L2 2 s | L2 3 s | L2 4 s | PDMS |",
            "|---|---|---|---|---|---|",
        ]
        for name, label in (("model", "model"), ("log", "the log itself"), ("constant_velocity", "constant velocity")):
            r = ev["open_loop"][name]
            lines.append(
                f"| {label} | {r['l2_1s']:.2f} | {r['l2_2s']:.2f} | {r['l2_3s']:.2f} | {r['l2_4s']:.2f} | "
                f"{r['pdms']:.3f} |"
            )
        if ev["open_loop"].get("by_scenario"):
            lines += ["", "| scenario | scenes | PDMS model | log | constant velocity |", "|---|---|---|---|---|"]
            for sc, r in ev["open_loop"]["by_scenario"].items():
                lines.append(
                    f"| {sc} | {r['scenes']} | {r['model_pdms']:.2f} | {r['log_pdms']:.2f} | "
                    f"{r['constant_velocity_pdms']:.2f} |"
                )
    if ev.get("schedulers"):
        lines += ["", "Schedulers (test scenes, mean L2 over 1-4 s):", ""]
        lines += ["| scheduler | rounds | mean L2 m | PDMS |", "|---|---|---|---|"]
        lines += [
            f"| {r['scheduler']} | {r['rounds']} | {r['mean_l2']:.2f} | {r['pdms']:.3f} |" for r in ev["schedulers"]
        ]
    if ev.get("closed_loop"):
        cl = ev["closed_loop"]
        n = next(iter(cl.values()))["episodes"]
        lines += [
            "",
            f"Closed loop ({n} episodes of 20 s on the test seeds; the policy replans every 0.5 s and the "
            "project's controller follows each plan; off-road: off every lane):",
            "",
            "| policy | collisions | off-road | either | mean speed m/s |",
            "|---|---|---|---|---|",
        ]
        for k, r in cl.items():
            either = _pct(r["failure_rate"]) if "failure_rate" in r else "-"
            lines.append(
                f"| {k.replace('_', ' ')} | {_pct(r['collision_rate'])} | {_pct(r['offroad_rate'])} | {either} | "
                f"{r['mean_speed']:.1f} |"
            )
        by = {k: r["by_scenario"] for k, r in cl.items() if "by_scenario" in r}
        if by:
            policies = list(by)
            lines += [
                "",
                "By scenario, collisions / off-road:",
                "",
                "| scenario | " + " | ".join(k.replace("_", " ") for k in policies) + " |",
                "|---|" + "---|" * len(policies),
            ]
            for sc in by[policies[0]]:
                cells = [f"{_pct(by[k][sc]['collision_rate'])} / {_pct(by[k][sc]['offroad_rate'])}" for k in policies]
                lines.append(f"| {sc} | " + " | ".join(cells) + " |")
    if vc := card.get("validation_closed_loop"):
        first = next(iter(vc.values()))
        lines += [
            "",
            "The oracle beside it (`python -m training.oracle`): at each replan the best decision of its vocabulary "
            "by the scorer's rank against the other cars' privileged next 4 s, followed by the same controller; the "
            "ceiling of a model that only chooses decisions. Validation split, "
            f"{first['episodes'] // len(first['by_scenario'])} seeds per scenario, collisions / off-road, mean speed:",
            "",
            "| policy | " + " | ".join(first["by_scenario"]) + " | all |",
            "|---|" + "---|" * (len(first["by_scenario"]) + 1),
        ]
        for k, r in vc.items():
            cells = [
                f"{_pct(x['collision_rate'])} / {_pct(x['offroad_rate'])}, {x['mean_speed']:.1f}"
                for x in [*r["by_scenario"].values(), r]
            ]
            lines.append(f"| {k} | " + " | ".join(cells) + " |")
    probes = []
    if w := ev.get("world_model"):
        probes.append(
            f"| imagined frames ({w['scenes']} scenes) | token accuracy {_pct(w['token_accuracy'])}, "
            f"PSNR {w['psnr_db']:.1f} dB |"
        )
    if su := ev.get("surprise"):
        probes.append(
            f"| surprise against PDMS over lateral sweeps | Spearman {su['spearman_per_scene_mean']:.2f} "
            f"per scene, {su['spearman_pooled']:.2f} pooled |"
        )
        if uv := su.get("unsafe_vs_safe"):
            probes.append(
                f"| unsafe ({uv['unsafe']}) against safe ({uv['safe']}) counterfactuals | AUROC of the surprise "
                f"{_num(uv['surprise'])}, of the distance from the factual path {_num(uv['distance_m'])}"
                + (
                    f", of the risk {_num(uv['risk'])} (expected calibration error {uv['calibration']['ece']:.3f})"
                    if "risk" in uv
                    else ""
                )
                + " |"
            )
    if la := ev.get("lane_response"):
        probes.append(
            f"| lane response (plans from off-centre states) | slope {la['slope_y2']:.2f} "
            "(1: back to the lane as the expert) |"
        )
    if br := ev.get("braking"):
        probes.append(
            f"| braking (scenes whose log brakes) | plans {br['model_accel']:.2f} m/s^2 where the log "
            f"brakes {br['log_accel']:.2f} (slope {br['slope']:.2f}) |"
        )
    if cs := ev.get("curve_speed"):
        probes.append(
            f"| curve speed (ego speed at {_pct(cs['slower'])} in curves) | curvature ratio "
            f"{cs['ratio']:.2f} (1: same path; {cs['ratio_same_sideways_acceleration']:.2f}: same sideways "
            "acceleration) |"
        )
    if de := ev.get("decisions"):
        probes.append(
            f"| decision following ({de['scenes']} scenes x top-{de['top_d']} decisions forced, at 4 s) | plans "
            f"spread {de['plan_spread_4s_m']:.1f} m where the decisions ask {de['reachable_spread_4s_m']:.1f} m "
            f"within the grid (coarse {de['coarse_spread_4s_m']:.1f} m); following error "
            f"{de['following_error_4s_m']:.1f} m; plan to its decision's coarse end point "
            f"{de['to_own_coarse_4s_m']:.1f} m, to the argmax plan {de['to_argmax_plan_4s_m']:.1f} m; the argmax "
            f"path braking {abs(de['braking_decision_accel']):.0f} m/s^2: plans {de['braking_plan_accel']:.2f} m/s^2 "
            f"(served {de['served_plan_accel']:.2f}), {_pct(de['braking_plans_share'])} braking |"
        )
    if probes:
        lines += ["", "World model, surprise and response probes:", "", "| probe | result |", "|---|---|", *probes]
    if (su := ev.get("surprise")) and (cal := su["unsafe_vs_safe"].get("calibration")):
        lines += [
            "",
            f"The risk's reliability on the {ev.get('split', 'test')} split's "
            f"{su['unsafe_vs_safe']['counterfactuals']} counterfactuals (per bin of the risk: how many, their "
            "mean risk, the share that is unsafe):",
            "",
            "| risk | counterfactuals | mean risk | unsafe |",
            "|---|---|---|---|",
            *(
                f"| {b['bin'][0]:.1f}-{b['bin'][1]:.1f} | {b['count']} | {b['risk']:.2f} | {b['unsafe']:.2f} |"
                for b in cal["reliability"]
            ),
        ]
    if objects := (ev.get("world_model") or {}).get("objects"):
        lines += [
            "",
            "The other cars in the imagined frames, matched one to one with the real ones (recall / "
            "precision / centre error):",
            "",
            "| horizon | model | the last frame repeated | VQ round trip |",
            "|---|---|---|---|",
        ]
        for o in objects:
            cells = [_objects(o[k]) for k in ("model", "copy_last", "vq_round_trip")]
            lines.append(f"| +{o['horizon_s']:g} s | " + " | ".join(cells) + " |")
    if card.get("limitations"):
        lines += ["", "## Limitations and failure modes", ""] + [f"- {x}" for x in card["limitations"]]
    lines += [
        "",
        "## How to load",
        "",
        "    from model_core import PlanOptions, Scene, load_checkpoint",
        '    engine = load_checkpoint("checkpoints/default")  # verifies every file\'s hash; bf16 on AMX CPUs',
        "    plan = engine.plan([Scene(velocity=(12.0, 0.0), frame_tokens=tokens)], PlanOptions(rounds=3))[0]",
        "",
        "or serve it: `make serve` (the README's first command), `dwam serve --checkpoint DIR`.",
        "",
        "## Reproduce",
        "",
        "From nothing, on 2 CPU cores, in this order; each target runs its recipe "
        "(`python -m training.recipe RECIPE all`, with `--print` its commands, which the card's `commands` "
        "lists as well):",
        "",
        "| make | recipe | what it makes |",
        "|---|---|---|",
        *[
            f"| `{r['make']}` | `{r['recipe']}` | {r['description']}"
            + (f" (`{r['out']}`)" if r.get("out") else "")
            + " |"
            for r in card.get("recipes", [])
        ],
        "",
        "The runs behind them, the variants tried and not adopted, and the commands as first run: "
        "`docs/experiments.md`.",
    ]
    return "\n".join(lines) + "\n"
