"""GRPO post-training: advantages, clipping, the log-probability estimator, a toy reward, resuming."""

import math
from functools import partial

import numpy as np
import pytest
import torch

from model_core import ModelConfig, PlanOptions, Scene, WorldActionModel, build_model, save_checkpoint
from model_core.action_tokens import ActionTokenizer
from model_core.checkpoint import load_model
from model_core.layouts import policy_layout
from model_core.runtime import generator
from training import grpo
from training.common import load_state
from training.configs import GRPOConfig
from training.grpo import objective
from training.grpo import sampling as grpo_sampling
from training.grpo import states as grpo_states


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("grpo") / "init"
    save_checkpoint(build_model(ModelConfig.from_name("test"), seed=3), path)
    return path


def toy_states(cfg, n: int = 4) -> list[grpo_states.State]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        v = np.array([8.0 + i, 0.0])
        tokens = rng.integers(0, cfg.codebook_size, (cfg.n_context_frames, cfg.tokens_per_frame))
        scene = Scene(velocity=tuple(v), command="straight", frame_tokens=tokens)
        expert = ActionTokenizer(cfg).hard_ids(np.zeros((cfg.n_action_tokens, 2)))  # holds speed and lane
        out.append(grpo_states.State(f"toy{i}", scene, None, v, expert))
    return out


def test_group_advantages_are_centred_within_each_group():
    """A_i = R_i - the group's mean; normalised by the group's std, zero where a group agrees."""
    r = torch.tensor([1.0, 0.0, 0.5, 0.5, 0.2, 0.2])
    g = torch.tensor([0, 0, 0, 0, 1, 1])
    assert torch.allclose(objective.group_advantages(r, g), torch.tensor([0.5, -0.5, 0.0, 0.0, 0.0, 0.0]))
    s = math.sqrt(2) / 2 * 0.5 * 2  # population std of (0.5, -0.5, 0, 0) is 0.3536
    norm = objective.group_advantages(r, g, normalise=True)
    assert torch.allclose(norm, torch.tensor([0.5 / (s / 2), -0.5 / (s / 2), 0.0, 0.0, 0.0, 0.0]), atol=1e-5)


def test_clipped_surrogate_takes_the_pessimistic_term():
    """min(rho A, clip(rho) A) with eps 0.2, for ratios 1.5 and 0.5 and both signs of A."""
    logp = torch.log(torch.tensor([1.5, 1.5, 0.5, 0.5]))
    adv = torch.tensor([1.0, -1.0, 1.0, -1.0])
    sur, clipped = objective.clipped_surrogate(logp, torch.zeros(4), adv, 0.2)
    assert torch.allclose(sur, torch.tensor([1.2, -1.5, 0.5, -0.8]))
    assert clipped.tolist() == [True, False, False, True]


def test_k3_kl_is_zero_at_the_reference_and_positive_elsewhere():
    logp = torch.tensor([-1.0, -2.0, -0.5])
    assert torch.equal(objective.k3_kl(logp, logp), torch.zeros(3))
    d = torch.tensor([0.3, -0.7, 1.2])
    assert (
        torch.allclose(objective.k3_kl(logp, logp + d), torch.exp(d) - d - 1)
        and (objective.k3_kl(logp, logp + d) > 0).all()
    )


def test_estimator_equals_the_engines_first_round(checkpoint):
    """With every action position corrupted, the training forward's log-probabilities of given
    tokens equal the log of the engine's round-1 distributions from the same noise (its cached
    inference path), and the decision's those of the engine's decision head."""
    cfg = ModelConfig.from_name("test")
    model, _ = load_model(checkpoint, dtype=torch.float32)
    engine = WorldActionModel(model)
    (state,) = toy_states(cfg, 1)
    decision, seed = 37, 5
    (res,) = engine.plan([state.scene], PlanOptions(rounds=1, decision=decision, seed=seed, return_probabilities=True))
    sample = res.samples[0]
    noise = torch.randint(0, cfg.action_vocab, (cfg.n_action_tokens,), generator=generator(seed, "plan-noise", 0))
    tokens = torch.as_tensor(np.random.default_rng(1).integers(0, cfg.action_vocab, cfg.n_action_tokens))
    frames, ego, nav = objective.scene_tensors([state.scene], cfg)
    b = objective.Batch(frames, ego, nav, torch.tensor([decision]), tokens[None].long())
    with torch.no_grad():
        per_token, logp_d = objective.policy_logprobs(model, policy_layout(cfg), b, noise[None])
    direct = np.log(sample.probabilities[np.arange(cfg.n_action_tokens), tokens.numpy()])
    assert np.allclose(per_token[0].numpy(), direct, atol=1e-4)
    assert abs(float(logp_d[0]) - math.log(sample.decision_probability)) < 1e-4


def test_estimator_corrupts_a_causal_suffix():
    tokens = torch.arange(40).repeat(50, 1)
    inputs, mask = objective.estimator_inputs(tokens, 3600, torch.Generator().manual_seed(0))
    keep = (~mask).sum(-1)
    assert torch.equal(inputs[~mask], tokens[~mask])  # the prefix is the sampled tokens
    assert all(bool(mask[i, k:].all()) and not bool(mask[i, :k].any()) for i, k in enumerate(keep.tolist()))
    assert keep.min() == 0 and keep.max() < 40 and mask.any(-1).all()
    inputs, mask = objective.estimator_inputs(tokens, 3600, torch.Generator().manual_seed(0), full=1.0)
    assert mask.all()  # d1's estimator: the whole completion corrupted
    _, mask = objective.estimator_inputs(tokens.repeat(20, 1), 3600, torch.Generator().manual_seed(0), full=0.5)
    assert 0.35 < float(mask.all(-1).float().mean()) < 0.65


def _final_lateral(trainer, states, seed=0):
    """The sampled plans' mean lateral position at 4 s (m, left positive)."""
    _, _, poses = grpo_sampling.plan_groups(trainer.engine, states, trainer.c, seed)
    return float(poses[:, :, -1, 1].mean())


def test_a_toy_reward_moves_the_sampled_plans(checkpoint):
    """reward = -(lateral position at 4 s): a few GRPO steps move the sampled plans to the right."""
    cfg = ModelConfig.from_name("test")
    c = GRPOConfig(steps=30, rounds=1, lr=1e-2, warmup=1, kl=0.0, temperature=1.0, expert=False)
    trainer = grpo.PostTrainer(checkpoint, c, reward=lambda s, p: -torch.tensor(p[:, :, -1, 1]).float())
    states = toy_states(cfg)
    before = np.mean([_final_lateral(trainer, states, k) for k in range(3)])
    for _ in range(c.steps):
        log = trainer.train_step(states)
    after = np.mean([_final_lateral(trainer, states, k) for k in range(3)])
    assert after < before - 2.0, (before, after)
    assert log["reward"] > -before and 0.0 <= log["clip_frac"] <= 1.0


def test_resuming_continues_the_same_run(checkpoint, tmp_path):
    """Four steps in one go equal two, a save, a fresh trainer loading it, and two more."""
    cfg = ModelConfig.from_name("test")
    c = GRPOConfig(steps=4, group=4, rounds=1, states_per_step=2)
    states = toy_states(cfg, 2)
    reward = lambda s, p: -torch.tensor(np.abs(p[:, :, -1, 1])).float()  # noqa: E731
    a = grpo.PostTrainer(checkpoint, c, reward)
    for _ in range(4):
        a.train_step(states)
    b = grpo.PostTrainer(checkpoint, c, reward)
    for _ in range(2):
        b.train_step(states)
    b.save(tmp_path / "state.pt", {})
    resumed = grpo.PostTrainer(checkpoint, c, reward)
    resumed.load(load_state(tmp_path / "state.pt"))
    for _ in range(2):
        resumed.train_step(states)
    assert resumed.step == a.step == 4
    for k, v in a.trainable_state().items():
        assert torch.allclose(v, resumed.trainable_state()[k], atol=1e-6), k


def test_a_resumed_run_rebuilds_its_refreshed_pool_without_driving_again(tmp_path):
    """Refreshes every 25 steps after 10: the pool a run had at step 40 (two refreshes made) is
    rebuilt by a resumed run from what was kept, the refreshes not made again; a fresh run in the
    same directory ignores them."""
    cfg = ModelConfig.from_name("test")
    start = toy_states(cfg, 4)
    made = []

    def make(r):
        made.append(r)
        return [
            grpo_states.State(f"r{r}-{i}", s.scene, s.scoring, s.velocity, s.expert) for i, s in enumerate(start[:2])
        ]

    first = grpo_states.Refreshes(tmp_path, False, every=25, after=10)
    assert [first.round_at(s) for s in (0, 9, 10, 11, 35, 60)] == [None, None, 0, None, 1, 2]
    pool = start
    for step in range(40):
        if (r := first.round_at(step)) is not None:
            pool = first.apply(pool, r, partial(make, r))
    assert made == [0, 1] and [s.name for s in pool] == ["r0-0", "r0-1", "r1-0", "r1-1"]

    def fail():
        raise AssertionError("a kept refresh driven again")

    resumed = grpo_states.Refreshes(tmp_path, True, every=25, after=10)
    assert [s.name for s in resumed.replay(start, 40)] == [s.name for s in pool]
    assert [s.name for s in resumed.apply(start, 1, fail)][-2:] == ["r1-0", "r1-1"]
    assert grpo_states.Refreshes(tmp_path, False, every=25, after=10).rounds == {}
    assert grpo_states.Refreshes(tmp_path, True, every=25, after=10).rounds == {}  # the fresh run dropped them


def test_hard_ids_carry_the_rounding_error_on():
    """Accelerations between grid points: each step's nearest prototype alone drifts by a whole
    grid step's worth of speed per step; with the error carried on, the integrated path stays
    within millimetres of the exact one, and grid points come back as themselves."""
    cfg = ModelConfig.from_name("test")
    tok = ActionTokenizer(cfg)
    half = tok.step * 0.4  # rounds down every step when rounded alone
    acc = np.tile([[half, -half]], (cfg.n_action_tokens, 1))
    ids = tok.hard_ids(acc)
    v0 = torch.tensor([[10.0, 0.0]], dtype=torch.float64)
    exact = tok.integrate(torch.from_numpy(acc)[None], v0)[0, :, :2]
    carried = tok.integrate(tok.prototypes[torch.from_numpy(ids)][None], v0)[0, :, :2]
    alone = tok.integrate(tok.prototypes[torch.from_numpy(tok.hard_ids(acc[:, None])[:, 0])][None], v0)[0, :, :2]
    assert (carried - exact).norm(dim=-1).max() < 0.01 < (alone - exact).norm(dim=-1).max()
    grid = tok.prototypes[[5, 77, 1000]].numpy()[None]
    assert tok.hard_ids(grid).tolist() == [[5, 77, 1000]]


def test_the_expert_takes_the_last_place_of_each_group(checkpoint):
    """With ``expert``, each group's last plan is the state's expert tokens (under the group's
    decision), the others the policy's samples; its poses integrate those tokens."""
    cfg = ModelConfig.from_name("test")
    c = GRPOConfig(group=4, rounds=1, expert=True, temperature=1.0)
    trainer = grpo.PostTrainer(checkpoint, c)
    states = toy_states(cfg, 2)
    decisions, tokens, poses = grpo_sampling.plan_groups(trainer.engine, states, c, 0)
    for i, s in enumerate(states):
        assert tokens[i, -1].tolist() == s.expert.tolist() and tokens[i, :-1].tolist() != [s.expert.tolist()] * 3
        assert len(set(decisions[i].tolist())) == 1
    hold = np.asarray(poses[:, -1, :, :2])
    assert np.abs(hold[:, :, 1]).max() < 0.05 and np.allclose(hold[:, -1, 0], [8.0 * 4, 9.0 * 4], atol=0.1)
