"""The decision head fitted to every decision's outcome (``training.outcomes``)."""

import dataclasses
import pickle

import numpy as np
import pytest
import torch
from torch import Tensor

from model_core import load_checkpoint, save_checkpoint
from model_core.decisions import DecisionVocabulary

pytest.importorskip("highway_env")

from training import outcomes  # noqa: E402
from training.decision_heads import encodings, expected_outcome_loss  # noqa: E402
from training.grpo.states import State  # noqa: E402
from training.train import soft_ce  # noqa: E402


def test_agreement_and_informative_states():
    """Agreement: the argmax decision within the tolerance of the best; the served score: its
    outcome; states whose decisions all score alike are left out."""
    R = np.array([[0.0, 1.0, 0.97], [0.5, 0.5, 0.5], [1.0, 0.0, 0.0]])
    logits = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert outcomes.agreement(logits, R) == pytest.approx(2 / 3)  # 0.97 is within 0.05 of 1; 0 is not
    assert outcomes.served_score(logits, R) == pytest.approx((0.97 + 0.5 + 0.0) / 3)  # the picks' mean outcome
    assert outcomes.informative(R).tolist() == [True, False, True]
    named = [State(n, None, None, None) for n in ("highway-dense-01002@0", "merge-00001@3", "highway-dense-01002@7")]
    assert [outcomes.scenario_of(s) for s in named] == ["highway-dense", "merge", "highway-dense"]
    assert outcomes.agreement_by_scenario(logits, R, named) == {"highway-dense": 0.5, "merge": 1.0}
    p = outcomes.soft_targets(R, 0.02)
    assert torch.allclose(p.sum(-1), torch.ones(3)) and p[0].argmax() == 1 and torch.allclose(p[1], p[1].mean())


def test_the_soft_targets_teach_a_head_every_decisions_outcome():
    """Fitted to soft targets of outcomes that a linear head can rank, the head picks a decision
    within the tolerance of the best on held-out states, where the initial head picks at chance."""
    g = torch.Generator().manual_seed(0)
    N, d, D = 1000, 8, 400
    H = torch.randn(N, d, generator=g)
    z = (H @ torch.randn(D, d, generator=g).T).double().numpy()
    R = ((z - z.min(1, keepdims=True)) / np.ptp(z, 1, keepdims=True)) ** 8  # in [0, 1], a few near the best
    w0 = torch.randn(D, d, generator=g) * 0.02
    before = outcomes.agreement(H[750:] @ w0.T, R[750:])
    w = outcomes.fit_head(H[:750], R[:750], w0, tau=0.02, steps=300, lr=0.05, log=lambda *_: None)
    after = outcomes.agreement(H[750:] @ w.T, R[750:])
    assert before < 0.1 and after > 0.6, (before, after)  # 0.004 and 0.75 here


def test_the_reward_objective_chooses_the_decision_best_on_average():
    """Per state the optimum of ``expected_outcome_loss`` is softmax(R / tau), the cross-entropy's;
    over states that look alike (one set of logits) it is the decision best on average, where the
    cross-entropy's is the one most often best: here a gap taken in 3 of 4 states and a collision in
    the fourth (0.75 on average), against a slower decision that scores 0.8 in all."""
    tau = 0.05
    R = torch.rand(3, 5, generator=torch.Generator().manual_seed(0))

    def optimum(loss, R, shared: bool) -> Tensor:
        z = torch.zeros(1 if shared else len(R), R.shape[1], requires_grad=True)
        opt = torch.optim.Adam([z], lr=0.1)
        for _ in range(1500):
            value = loss(z.expand(len(R), -1), R)
            opt.zero_grad()
            value.backward()
            opt.step()
        return torch.softmax(z.detach(), -1)

    reward = lambda z, R: expected_outcome_loss(z, R, tau)  # noqa: E731
    ce = lambda z, R: soft_ce(z, torch.softmax(R / tau, -1))  # noqa: E731
    assert torch.allclose(optimum(reward, R, shared=False), torch.softmax(R / tau, -1), atol=1e-3)
    alike = torch.tensor([[1.0, 0.8]] * 3 + [[0.0, 0.8]])
    assert optimum(reward, alike, shared=True)[0].argmax() == 1
    assert optimum(ce, alike, shared=True)[0].argmax() == 0


def test_a_head_on_the_smooth_basis_stays_in_it_and_learns():
    """With ``decision_basis`` every decision's row is a smooth function of its place in the grid
    (the fitted weight lies in the basis' span) and the head still learns outcomes that vary
    smoothly over the grid."""
    g = torch.Generator().manual_seed(1)
    basis = outcomes.decision_basis(20, 20, 10)
    assert basis.shape == (400, 100) and torch.allclose(basis[0, 0], torch.tensor(1.0))
    H = torch.randn(800, 16, generator=g)
    z = (H @ (basis @ torch.randn(100, 16, generator=g)).T).double().numpy()
    R = ((z - z.min(1, keepdims=True)) / np.ptp(z, 1, keepdims=True)) ** 8
    w0 = torch.randn(400, 16, generator=g) * 0.02
    w = outcomes.fit_head(H[:600], R[:600], w0, 0.02, 200, 0.05, basis, log=lambda *_: None)
    residual = w - basis @ torch.linalg.lstsq(basis, w).solution
    assert residual.abs().max() < 1e-3 * w.abs().max()
    assert outcomes.agreement(H[600:] @ w.T, R[600:]) > 0.5 > outcomes.agreement(H[600:] @ w0.T, R[600:])


@pytest.fixture(scope="module")
def recorded(engine):
    """The random-weight test model driving 3 s of merge, the oracle's pick at half of the replans."""
    states, outcome = outcomes.record_episode(engine, "merge", 2, 3.0, 0.5, "arcs-8m")
    return states, outcome


def test_every_replan_keeps_its_scene_and_the_privileged_future(recorded, engine):
    """A state per replan (every 0.5 s after the first second): the scene the model is asked and
    the scorer's view of the next 4 s; every decision's outcome in [0, 1], not all alike."""
    states, outcome = recorded
    assert len(states) == 4 and outcome["seconds"] == pytest.approx(3.0)
    for s in states:
        assert s.name.startswith("merge-00002@")
        assert s.scene.frame_tokens.shape == (engine.cfg.n_context_frames, engine.cfg.tokens_per_frame)
        assert s.scoring.agents.shape[0] == 41 and s.scoring.reference.shape == (40, 3)
    vocab = DecisionVocabulary(engine.cfg, "arcs-8m")
    R = outcomes.outcomes(vocab, states)
    assert R.shape == (4, engine.cfg.n_decisions) and R.min() >= 0 and R.max() <= 1
    assert outcomes.informative(R).all()
    # the targets' price of ending slower than the expert: none for the fastest decisions, most for the slowest
    D = outcomes.speed_deficits(vocab, states)
    lon = np.arange(engine.cfg.n_decisions) % engine.cfg.n_longitudinal  # ascending accelerations
    assert D.shape == R.shape and (D >= 0).all() and D[:, lon == 0].mean() > D[:, lon == lon.max()].mean()
    np.testing.assert_allclose(outcomes.targets(vocab, states, R, 0.0, 0.1), R - 0.1 * D)
    H, frames = encodings(engine, states, batch=3)
    assert H.shape == (4, engine.cfg.d_model) and H.dtype == torch.float32
    assert frames.shape == (4, *engine.cfg.grid_hw, engine.cfg.n_context_frames * engine.cfg.d_model)


@pytest.mark.parametrize("extra", ["--no-path-head", "--tower", "--path-head"])
def test_fit_writes_a_checkpoint_with_the_head_the_paths_and_the_tube(recorded, engine, tmp_path, extra):
    """``fit``: the initial weights with the fitted head (with ``--tower`` a decision tower, with
    ``--path-head``, the default, the head's path term);
    its config serves the path set and the tube; the report gives the agreement before and after
    on both splits, and the settings (the tower's fit: the decision-level objective, its step
    chosen by the served score, another tie-break). The backbone and the action head are kept."""
    states, outcome = recorded
    for split in ("train", "val"):
        (tmp_path / "states" / split).mkdir(parents=True)
        with (tmp_path / "states" / split / "merge-00002.pkl").open("wb") as f:
            pickle.dump({"states": states, "outcome": outcome}, f)
    save_checkpoint(engine.model, tmp_path / "init")
    out = tmp_path / "run" / "checkpoint"
    outcomes.main(
        ["fit", "--init", str(tmp_path / "init"), "--states", str(tmp_path / "states"), "--steps", "50",
         "--lr", "0.01", "--tube", "0.5", "--out", str(out), "--batch", "4"]
        + ([extra] if extra != "--tower" else ["--tower", "--no-path-head", "--objective", "reward",
                                               "--select", "score", "--tie-break", "0.02"])
    )  # fmt: skip
    fitted = load_checkpoint(out)
    want = dataclasses.replace(engine.cfg, decision_paths="arcs-8m", decision_tube_mps2=0.5)
    want = dataclasses.replace(want, decision_tower=extra == "--tower", decision_path_head=extra == "--path-head")
    assert fitted.cfg == want
    assert not torch.equal(fitted.model.decision_head.weight, engine.model.decision_head.weight)
    for name in ("action_head.weight", "backbone.layers.0.attn.wqkv.weight"):  # kept, stored in bf16
        kept, was = fitted.model.get_parameter(name), engine.model.get_parameter(name)
        assert torch.equal(kept, was.to(torch.bfloat16).to(kept.dtype))
    report = fitted.card["decision_head"]
    assert report["train"]["states"] == 4 and 0 <= report["val"]["agreement"] <= 1
    assert report["val"]["agreement_by_scenario"] == {"merge": report["val"]["agreement"]}
    assert report["train"]["agreement"] >= report["train"]["initial_agreement"]
    assert report["select"] == ("score" if extra == "--tower" else "agreement")
    assert report["tie_break_per_m"] == (0.02 if extra == "--tower" else outcomes.TIE_BREAK_PER_M)
    assert report["objective"] == ("reward" if extra == "--tower" else "ce")
    for split in ("train", "val"):  # the served pick's mean outcome lies between the worst and the best
        R = outcomes.outcomes(DecisionVocabulary(engine.cfg, "arcs-8m"), states)
        assert R.min(1).mean() - 1e-9 <= report[split]["served_score"] <= R.max(1).mean() + 1e-9
    if extra != "--no-path-head":
        assert report["fitted"]["history"][0][0] == 0 and len(report["fitted"]["history"]) == 2
    if extra == "--tower":
        copied = fitted.model.decision_tower.layers[0].attn.wqkv.weight
        assert not torch.equal(copied, fitted.model.backbone.layers[0].attn.wqkv.weight)
    if extra == "--path-head":
        assert fitted.model.path_head.mlp[-1].weight.abs().sum() > 0  # no longer at zero
