"""The decision head learns every decision's outcome: the paper's decision-level GRPO (section 3.2,
"group sampling specific for each decision token") with the whole vocabulary as the group, exact.

    python -m training.outcomes states --checkpoint runs/grpo/checkpoint --out data/outcomes --episodes 10
    python -m training.outcomes fit --init runs/grpo/checkpoint --states data/outcomes --no-path-head \\
        --steps 200 --lr 3e-3 --out runs/decision-head/basis/checkpoint
    python -m training.outcomes fit --init runs/decision-head/basis/checkpoint --states data/outcomes \\
        data/outcomes2 --out runs/decision-head/checkpoint

The settings and their defaults (the default checkpoint's): ``configs.StatesConfig``,
``configs.FitConfig``; the rounds that made the default: ``recipes/decision-head.toml``.

States (``states``): a model drives episodes of a split (``sim.driver.drive``); at every replan
the scene it is asked (frame tokens, ego motion, command) is kept with the scorer's view of the
next 4 s, the other cars' privileged future from a fork of the simulator with the expert at the
wheel (``sim.oracle.privileged_scene``). With ``--beta`` the oracle's pick is followed at that
share of the replans (DAgger's mixture): states near the road the oracle keeps as well as where
the model's own driving drifts. One pickle of ``grpo.states.State`` per episode,
``<out>/<split>/<scenario>-<seed:05d>.pkl`` (written last: a resumed run skips it).

Outcomes (``fit``): every decision's coarse trajectory scored by ``scoring.rank`` (what the
closed loop punishes: contact within a margin, time on the road, PDMS's progress, TTC and
comfort), R (states, decisions), at each state's speed. The objective: the decision-level
objective regularised by entropy, max_p E_p[R] + tau H(p), has its optimum at p* = softmax(R /
tau); the head is fitted to p* by cross-entropy, whose gradient p - p* reaches every decision of
every state in one pass, with no sampled plan and no sampling noise. With ``--objective reward`` a
path term's or tower's fit follows the objective itself (``decision_heads.expected_outcome_loss``),
whose optimum over states that look alike is the decision best on average, where the
cross-entropy's is the one most often best; with ``--select score`` the step is chosen by the
served pick's mean outcome (``served_score``), which orders heads as the closed loop does where
the agreement does not (``docs/experiments.md``). Ties (common: progress is
capped at the expert's) are broken toward the expert's own path (``targets``), as the oracle's.
States whose decisions all score within ``MIN_SPREAD`` of each other carry no preference and are
left out.
The backbone is kept: the decision query's hidden state (``policy.decision_hidden``) is computed
once per state (kept on disk per root and split for a fit again, as the outcomes are,
``state_cache``, in ``--cache``) and only the head (d x decisions) is fitted, in seconds, from the initial model's
own head; by default on a smooth basis over the decision grid (``decision_basis``: neighbouring
decisions have neighbouring outcomes), which generalises to the validation states better than
400 free rows (``docs/experiments.md``). With ``--path-head`` the head's path term
(``model_core.path_head``: each decision scored by what lies on its own path in the frames) is
fitted with it (the default), with ``--tower --no-path-head`` a decision tower (``training.decision_heads``). Agreement
(``agreement``): the share of states whose argmax decision scores within ``AGREEMENT_TOL`` of the
best; reported on the validation split's states before and after.
The checkpoint: the initial weights with the fitted head, its config naming the path set and
the decision tube the plans are served with (``ModelConfig.decision_paths``, ``decision_tube_mps2``).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import multiprocessing as mp
import os
import pickle
import time
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from model_core import load_checkpoint, save_checkpoint
from model_core.config import PATH_SETS
from model_core.decisions import DecisionVocabulary
from model_core.geometry import DT

from .configs import FitConfig, StatesConfig, add_flags, from_flags
from .decision_heads import (
    OBJECTIVES,
    all_logits,
    contexts,
    fit_early_stopped,
    initial_path_head,
    initial_tower,
    path_logits,
    scene_terms,
    state_points,
    tower_logits,
)
from .grpo.states import State
from .log_format import SPLITS, split_seeds
from .scoring import label_decision, rank, reference_distance
from .sim.driver import ModelDriver, drive
from .sim.env import SCENARIOS
from .sim.oracle import privileged_scene
from .state_cache import backbone_digest, cached, cached_encodings, joined, states_by_root
from .train import soft_ce

AGREEMENT_TOL = 0.05  # a served decision agrees with the oracle within this much of the best score
MIN_SPREAD = 1e-3  # states whose decisions' scores all lie within this carry no preference
# the targets' tie-break: score per metre of mean distance from the expert's own path. Many
# decisions score alike (on the highway often 40 at 1.0: progress is capped at the expert's), and
# the oracle breaks such ties toward the expert (``scoring.label_decision``); without it the head
# chose among them at random and drove 2 m/s^2 faster each replan (docs/experiments.md)
TIE_BREAK_PER_M = FitConfig.tie_break
BASIS_WIDTH = 0.7  # the basis bumps' width, in their spacing (``decision_basis``)


# ----------------------------------------------------------------------------- states
class StateRecorder(ModelDriver):
    """The model at the wheel (or, at a share ``beta`` of the replans, the oracle's pick), keeping
    at each replan the scene it is asked and the scorer's privileged view of the next 4 s."""

    def __init__(self, engine, env, route, target_speed: float, vocab: DecisionVocabulary, beta: float, seed: int):
        super().__init__(engine, route)
        self.env, self.target_speed, self.vocab, self.beta = env, target_speed, vocab, beta
        self.rng = np.random.default_rng(seed)
        self.states: list[State] = []

    def plan(self, road, vehicle) -> np.ndarray:
        scene = self.scene(road, vehicle)
        scoring = privileged_scene(self.env, self.route, self.target_speed)
        self.states.append(State(f"{len(self.states)}", scene, scoring, np.asarray(scene.velocity)))
        if self.rng.random() < self.beta:  # the oracle's pick, its ties broken toward the expert
            speed = state_speed(self.states[-1])
            return self.vocab.trajectories(speed)[label_decision(self.vocab, scoring, speed, by="rank")[0]]
        return self.engine.plan([scene], self.options)[0].samples[0].poses


def record_episode(engine, scenario: str, seed: int, seconds: float, beta: float, paths: str) -> tuple[list, dict]:
    """One episode's states (``StateRecorder``) and its outcome; the oracle's picks from ``paths``."""
    vocab = DecisionVocabulary(engine.cfg, paths)
    box: dict = {}

    def make(env, route):
        target = env.unwrapped.vehicle.target_speed
        box["r"] = StateRecorder(engine, env, route, target, vocab, beta, seed)
        return box["r"]

    outcome = drive(engine, scenario, seed, "model", seconds, make_driver=make)
    states = box["r"].states
    for s in states:
        s.name = f"{scenario}-{seed:05d}@{s.name}"
    return states, outcome


def record(args: StatesConfig) -> None:
    torch.set_num_threads(args.threads or max(1, os.cpu_count() or 1))
    engine = load_checkpoint(args.checkpoint)
    root = Path(args.out) / args.split
    root.mkdir(parents=True, exist_ok=True)
    for seed in split_seeds(args.split, args.episodes, args.first_seed):
        for sc in args.scenarios or sorted(SCENARIOS):
            path = root / f"{sc}-{seed:05d}.pkl"
            if path.exists():
                continue
            t0 = time.perf_counter()
            np.random.seed(seed)
            states, outcome = record_episode(engine, sc, seed, args.seconds, args.beta, args.paths)
            tmp = path.with_suffix(".tmp")
            kept = {"checkpoint": engine.checkpoint_id, "beta": args.beta, "outcome": outcome, "states": states}
            with tmp.open("wb") as f:
                pickle.dump(kept, f)
            tmp.replace(path)
            print(f"{sc}-{seed}: {len(states)} states, {outcome}, {time.perf_counter() - t0:.0f} s", flush=True)


# ----------------------------------------------------------------------------- outcomes
def outcomes(vocab: DecisionVocabulary, states: list[State], workers: int = 1) -> np.ndarray:
    """R (states, decisions): ``scoring.rank`` of every decision's coarse trajectory at the
    state's speed; in ``workers`` processes where more than one."""
    jobs = [(vocab, s) for s in states]
    if workers <= 1:
        return np.stack([_outcome(j) for j in jobs])
    with mp.get_context("spawn").Pool(workers) as pool:
        return np.stack(pool.map(_outcome, jobs, chunksize=16))


def _outcome(job: tuple[DecisionVocabulary, State]) -> np.ndarray:
    vocab, s = job
    return rank(vocab.trajectories(state_speed(s)), s.scoring)


def state_speed(s: State) -> float:
    """The speed every decision's coarse trajectory starts from: the scene's, as the model is served."""
    return float(np.hypot(*s.scene.velocity))


def expert_distances(vocab: DecisionVocabulary, states: list[State]) -> np.ndarray:
    """(states, decisions) the mean distance (m) of each decision's coarse trajectory from the
    expert's own path over the 4 s (``ScoringScene.reference``)."""
    return np.stack([reference_distance(vocab.trajectories(state_speed(s)), s.scoring) for s in states])


def speed_deficits(vocab: DecisionVocabulary, states: list[State]) -> np.ndarray:
    """(states, decisions) how much slower (m/s; 0 where not) each decision's coarse trajectory
    ends the 4 s than the expert's own path (``ScoringScene.reference``)."""
    out = []
    for s in states:
        trajs, ref = vocab.trajectories(state_speed(s)), s.scoring.reference
        end = np.hypot(*(trajs[:, -1, :2] - trajs[:, -2, :2]).T) / DT
        out.append(np.maximum(0.0, np.hypot(*(ref[-1, :2] - ref[-2, :2])) / DT - end))
    return np.stack(out)


def targets(
    vocab: DecisionVocabulary,
    states: list[State],
    R: np.ndarray,
    per_m: float = TIE_BREAK_PER_M,
    per_mps: float = 0.0,
) -> np.ndarray:
    """What the head is fitted to: the outcomes with ties broken toward the expert's path, ``per_m``
    a metre of mean distance, and, with ``per_mps``, that much less per m/s a decision ends the 4 s
    slower than the expert (``speed_deficits``: the scorer's 4 s progress prices a little slowing
    at little, replan after replan)."""
    out = R - per_m * expert_distances(vocab, states)
    return out - per_mps * speed_deficits(vocab, states) if per_mps else out


def informative(R: np.ndarray) -> np.ndarray:
    """The states whose decisions do not all score alike."""
    return (R.max(1) - R.min(1)) > MIN_SPREAD


def scenario_of(state: State) -> str:
    """The scenario a recorded state was driven in (its name: ``<scenario>-<seed:05d>@<replan>``)."""
    return state.name.split("@")[0].rsplit("-", 1)[0]


def agreement_by_scenario(logits: Tensor, R: np.ndarray, states: list[State]) -> dict[str, float]:
    """``agreement`` over each scenario's states (rows of ``logits`` and ``R``, in ``states``' order)."""
    names = np.array([scenario_of(s) for s in states])
    return {sc: agreement(logits[names == sc], R[names == sc]) for sc in sorted(set(names))}


def agreement(logits: Tensor, R: np.ndarray, tol: float = AGREEMENT_TOL) -> float:
    """The share of states whose argmax decision scores within ``tol`` of their best."""
    best = logits.argmax(-1).numpy()
    return float(np.mean(R[np.arange(len(R)), best] >= R.max(1) - tol))


def served_score(logits: Tensor, R: np.ndarray) -> float:
    """The mean outcome of the states' argmax decisions: the decision-level objective E[R] at the
    served pick, where ``agreement`` counts the picks within a tolerance of the best (a pick that
    collides and one a little behind the best weigh alike there)."""
    best = logits.argmax(-1).numpy()
    return float(R[np.arange(len(R)), best].mean())


SELECT = {"agreement": agreement, "score": served_score}  # FitConfig.select: what chooses the fit's step


def soft_targets(R: np.ndarray, tau: float) -> Tensor:
    """p* = softmax(R / tau) per state: the optimum of E_p[R] + tau H(p)."""
    return torch.softmax(torch.from_numpy(R / tau), -1).float()


def decision_basis(n_lat: int, n_lon: int, centres: int, width: float = BASIS_WIDTH) -> Tensor:
    """Smooth functions over the decision grid (n_lat x n_lon, ``DecisionVocabulary.index``'s
    order): Gaussian bumps on ``centres`` x ``centres`` points spread evenly over it, ``width``
    times their spacing wide: (n_lat * n_lon, centres**2)."""
    i, j = np.meshgrid(np.arange(n_lat), np.arange(n_lon), indexing="ij")
    ci, cj = np.meshgrid(np.linspace(0, n_lat - 1, centres), np.linspace(0, n_lon - 1, centres), indexing="ij")
    si, sj = width * (n_lat - 1) / (centres - 1), width * (n_lon - 1) / (centres - 1)
    d2 = ((i.reshape(-1, 1) - ci.reshape(1, -1)) / si) ** 2 + ((j.reshape(-1, 1) - cj.reshape(1, -1)) / sj) ** 2
    return torch.from_numpy(np.exp(-0.5 * d2)).float()


def fit_head(
    H: Tensor, R: np.ndarray, weight: Tensor, tau: float, steps: int, lr: float, basis: Tensor | None = None, log=print
) -> Tensor:
    """The head's weight (decisions, d) fitted to the soft targets of ``R`` by full-batch Adam on
    the cross-entropy. With a ``basis`` (decisions, k; ``decision_basis``) the weight is basis @ M:
    each decision's row a smooth function of its place in the grid (neighbouring decisions have
    neighbouring outcomes), M fitted from the least-squares fit of ``weight``; without, every row
    is free, from ``weight``."""
    target = soft_targets(R, tau)
    w0 = weight.detach().float()
    if basis is None:
        param, make = w0.clone().requires_grad_(True), lambda p: p
    else:
        param = torch.linalg.lstsq(basis, w0).solution.detach().clone().requires_grad_(True)
        make = lambda p: basis @ p  # noqa: E731
    opt = torch.optim.Adam([param], lr=lr)
    for step in range(steps):
        loss = soft_ce(H @ make(param).T, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % max(1, steps // 10) == 0 or step == steps - 1:
            log(f"step {step}: cross-entropy {loss.item():.4f}")
    return make(param).detach()


def cached_outcomes(
    engine, vocab: DecisionVocabulary, by_root: dict[str, list[State]], split: str, cache: Path, workers: int
) -> tuple[np.ndarray, np.ndarray]:
    """(R under ``vocab``, R under the engine's own vocabulary) of every root's states, in their
    order, each root's kept in ``cache`` (``state_cache.cached``) for the same vocabularies (a fit again with
    other settings, other roots beside or from another model scores none of them again)."""
    same = np.array_equal(engine.decisions.profiles, vocab.profiles)

    def compute(states: list[State]) -> dict:
        R = outcomes(vocab, states, workers)
        return {"R": R, "R_old": R if same else outcomes(engine.decisions, states, workers)}

    key = {"paths": vocab.profiles.tolist(), "own": engine.decisions.profiles.tolist()}
    parts = cached(cache, "outcomes", by_root, split, key, compute)
    return np.concatenate([p["R"] for p in parts]), np.concatenate([p["R_old"] for p in parts])


def fit(args: FitConfig) -> None:
    torch.manual_seed(0)
    engine = load_checkpoint(args.init)
    cfg = dataclasses.replace(engine.cfg, decision_paths=args.paths, decision_tube_mps2=args.tube)
    if args.tower and args.path_head:
        raise SystemExit("fit a tower or a path term, not both at once")
    if not (args.tower or args.path_head) and (args.objective, args.select) != ("ce", "agreement"):
        raise SystemExit("--objective and --select are a path term's or a tower's fit (the head alone: --no-path-head)")
    cfg = dataclasses.replace(cfg, decision_tower=cfg.decision_tower or args.tower)
    cfg = dataclasses.replace(cfg, decision_path_head=cfg.decision_path_head or args.path_head)
    vocab = DecisionVocabulary(cfg)
    run = Path(args.out).parent
    run.mkdir(parents=True, exist_ok=True)
    data, weights = {}, backbone_digest(engine)
    for split in ("train", "val"):
        by_root = states_by_root(args.states, split)
        states = joined(by_root)
        cache = Path(args.cache or run)
        R, R_old = cached_outcomes(engine, vocab, by_root, split, cache, args.workers or os.cpu_count() or 1)
        if args.tower:
            t0 = time.perf_counter()
            feats = tower_logits(engine, contexts(engine, states))
            print(f"{split}: {len(states)} contexts in {time.perf_counter() - t0:.0f} s", flush=True)
        else:
            H, frames = cached_encodings(engine, by_root, split, weights, cache)
            feats = H
        if args.path_head:
            scene = engine.model.scene_head
            speeds = torch.tensor([state_speed(s) for s in states])
            # a model's scene term is fixed while the head is fitted: the head learns what it leaves
            prior = None if scene is None else scene_terms(copy.deepcopy(scene).float().cpu(), vocab, frames, speeds)
            feats = path_logits((H, frames, state_points(vocab, speeds)), prior)
        data[split] = (states, R, R_old, feats)
    states, R, _, feats = data["train"]
    keep = informative(R)
    print(f"train: {int(keep.sum())} of {len(R)} states carry a preference")
    head = engine.model.decision_head.weight
    report = {"tau": args.tau, "steps": args.steps, "lr": args.lr, "paths": args.paths, "select": args.select}
    report["objective"] = args.objective
    report["tie_break_per_m"] = args.tie_break
    report["speed_deficit_per_mps"] = args.speed_deficit
    if args.tower or args.path_head:
        torch.manual_seed(0)
        start = initial_tower(engine) if args.tower else initial_path_head(engine)
        every = {split: np.arange(len(d[1])) for split, d in data.items()}
        initial = {split: all_logits(start, head.float(), d[3], every[split]) for split, d in data.items()}
        _, Rv, _, val_logits = data["val"]
        train = (feats, targets(vocab, states, R, args.tie_break, args.speed_deficit), np.flatnonzero(keep))
        val = (val_logits, Rv, np.flatnonzero(informative(Rv)))
        module, w, report["fitted"] = fit_early_stopped(
            engine,
            copy.deepcopy(start),
            train,
            val,
            SELECT[args.select],
            args.tau,
            args.steps,
            args.lr,
            args.batch,
            args.objective,
        )
        module = module.to(head.dtype).float()  # as the checkpoint will hold it
        w = w.to(head.dtype).float()
        logits = {split: all_logits(module, w, d[3], every[split]) for split, d in data.items()}
    else:
        basis = decision_basis(cfg.n_lateral, cfg.n_longitudinal, args.basis) if args.basis else None
        w = fit_head(
            feats[keep],
            targets(vocab, states, R, args.tie_break, args.speed_deficit)[keep],
            head,
            args.tau,
            args.steps,
            args.lr,
            basis,
        )
        w = w.to(head.dtype).float()  # as the checkpoint will hold it
        report["basis"] = args.basis
        logits = {split: H @ w.T for split, (_, _, _, H) in data.items()}
        initial = {split: H @ head.float().T for split, (_, _, _, H) in data.items()}
    for split, (states, R, R_old, _) in data.items():
        k = informative(R)
        report[split] = {
            "states": len(states),
            "informative": int(k.sum()),
            "agreement": agreement(logits[split][k], R[k]),
            "served_score": served_score(logits[split][k], R[k]),
            "agreement_by_scenario": agreement_by_scenario(
                logits[split][k], R[k], [s for s, keep in zip(states, k, strict=True) if keep]
            ),
            "mean_speed_change_mps2": float(
                vocab.longitudinal_accels[logits[split].argmax(-1).numpy() % cfg.n_longitudinal].mean()
            ),
            "initial_agreement_own_paths": agreement(initial[split][k], R_old[k]),
            "initial_agreement": agreement(initial[split][k], R[k]),
        }
        print(split, report[split], flush=True)
    model = engine.model
    with torch.no_grad():
        model.decision_head.weight.copy_(w.to(head.dtype))
    if args.tower:
        model.decision_tower = module.to(device=head.device, dtype=head.dtype)
    elif args.path_head:
        model.path_head = module.to(device=head.device, dtype=head.dtype)
    model.cfg = cfg
    card = {**engine.card, "decision_head": report}
    save_checkpoint(model, args.out, dtype=torch.bfloat16, card=card)
    (run / "outcomes.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    st = sub.add_parser("states", help="drive episodes and keep every replan's state (configs.StatesConfig)")
    add_flags(st, StatesConfig, {"split": list(SPLITS), "paths": sorted(PATH_SETS), "scenarios": sorted(SCENARIOS)})
    ft = sub.add_parser("fit", help="fit the decision head to every decision's outcome (configs.FitConfig)")
    add_flags(ft, FitConfig, {"paths": sorted(PATH_SETS), "select": sorted(SELECT), "objective": list(OBJECTIVES)})
    args = ap.parse_args(argv)
    if args.command == "states":
        record(from_flags(StatesConfig, args))
    else:
        fit(from_flags(FitConfig, args))


if __name__ == "__main__":
    main()
