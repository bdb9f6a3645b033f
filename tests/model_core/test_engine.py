import dataclasses

import numpy as np
import pytest
import torch

from model_core import (
    Actions,
    EditOptions,
    InputError,
    ModelConfig,
    PlanOptions,
    Scene,
    WorldActionModel,
    build_model,
)
from model_core.autoregressive import plan_autoregressive
from model_core.calls import MIN_TEMPERATURE
from tests.conftest import make_scene


def test_plan_answer_shapes(engine, test_cfg):
    """A plan has 40 poses at 10 Hz, NAVSIM's 8 at 0.5 s, accelerations, tokens and per-token stats."""
    (res,) = engine.plan([make_scene(test_cfg)], PlanOptions(rounds=3, return_probabilities=True))
    s = res.samples[0]
    assert s.poses.shape == (40, 3) and s.navsim_poses.shape == (8, 3) and s.accelerations.shape == (40, 2)
    assert np.array_equal(s.navsim_poses, s.poses[4::5])
    assert s.action_tokens.shape == (40,) and s.confidence.shape == (40,) and s.entropy.shape == (40,)
    assert 1 <= len(s.rounds) <= 3 and s.rounds[0].accept_ratio == 1.0
    assert s.probabilities.shape == (40, test_cfg.action_vocab)
    assert np.allclose(s.probabilities.sum(-1), 1.0, atol=1e-4)
    assert len(res.decision_topk) == 5 and res.decision_topk[0][1] >= res.decision_topk[-1][1]


def test_pixels_and_tokens_give_the_same_plan(engine, test_cfg):
    """Frames given as pixels go through the VQ tokenizer; as its tokens they plan identically."""
    scene = make_scene(test_cfg, pixels=True)
    tokens = engine.encode_frames(scene.frames)
    as_tokens = Scene(
        velocity=scene.velocity, acceleration=scene.acceleration, frame_tokens=tokens, command=scene.command
    )
    a, b = engine.plan([scene, as_tokens])
    assert np.array_equal(a.samples[0].action_tokens, b.samples[0].action_tokens)


def test_cached_and_uncached_plans_agree(engine, test_cfg):
    """The context cache reused over rounds gives the result of recomputing everything (fp32)."""
    scenes = [make_scene(test_cfg, 1), make_scene(test_cfg, 2, speed=4.0)]
    opts = [
        PlanOptions(
            rounds=4, scheduler="replace_js_entropy", return_probabilities=True, n_samples=2, decision="sample", seed=5
        ),
        PlanOptions(rounds=2, return_probabilities=True),
    ]
    fast, slow = engine.plan(scenes, opts), engine.plan(scenes, opts, use_cache=False)
    for rf, rs in zip(fast, slow, strict=True):
        for a, b in zip(rf.samples, rs.samples, strict=True):
            assert np.array_equal(a.action_tokens, b.action_tokens)
            assert np.abs(a.probabilities - b.probabilities).max() < 1e-5


def test_batch_invariance_fp32(engine, test_cfg):
    """A request's tokens do not depend on its batch-mates (other schedulers, rounds, seeds)."""
    target = make_scene(test_cfg, 3)
    opt = PlanOptions(rounds=3, seed=11, n_samples=2, decision="sample", temperature=0.7)
    (alone,) = engine.plan([target], [opt])
    others = [make_scene(test_cfg, 4), make_scene(test_cfg, 5, speed=2.0)]
    batch = engine.plan(
        [others[0], target, others[1]],
        [PlanOptions(rounds=5, scheduler="full_replace"), opt, PlanOptions(rounds=1, seed=2)],
    )
    for a, b in zip(alone.samples, batch[1].samples, strict=True):
        assert np.array_equal(a.action_tokens, b.action_tokens) and a.decision_index == b.decision_index


def test_batch_invariance_bf16(test_cfg):
    """In bf16, a request's trajectory alone and in a batch agree within 1 cm."""
    eng = WorldActionModel(build_model(test_cfg, seed=1, dtype=torch.bfloat16))
    target = make_scene(test_cfg, 3)
    (alone,) = eng.plan([target], PlanOptions(seed=4))
    batch = eng.plan([make_scene(test_cfg, 9), target, make_scene(test_cfg, 8)], PlanOptions(seed=4))
    assert np.abs(alone.samples[0].poses[:, :2] - batch[1].samples[0].poses[:, :2]).max() < 0.01


def test_seeds_are_per_request(engine, test_cfg):
    """The same seed repeats the answer; another seed draws other noise."""
    scene = make_scene(test_cfg)
    a = engine.plan([scene], PlanOptions(seed=1, rounds=1))[0].samples[0]
    b = engine.plan([scene], PlanOptions(seed=1, rounds=1))[0].samples[0]
    c = engine.plan([scene], PlanOptions(seed=2, rounds=1))[0].samples[0]
    assert np.array_equal(a.action_tokens, b.action_tokens) and np.array_equal(a.poses, b.poses)
    assert not np.array_equal(a.confidence, c.confidence)  # another seed, other initial noise


def test_given_decision_and_sampling(engine, test_cfg):
    """A given decision index is used; sampling draws from the top-D only."""
    scene = make_scene(test_cfg)
    (r,) = engine.plan([scene], PlanOptions(decision=123, n_samples=3))
    assert [s.decision_index for s in r.samples] == [123] * 3
    (r,) = engine.plan([scene], PlanOptions(decision="sample", top_d=2, n_samples=8, seed=3))
    top2 = {k for k, _ in r.decision_topk[:2]}
    assert {s.decision_index for s in r.samples} <= top2


def test_editing_stops_when_a_round_accepts_nothing(engine, test_cfg):
    """With an unreachable confidence threshold round 2 accepts nothing, and editing ends there."""
    (r,) = engine.plan([make_scene(test_cfg)], PlanOptions(rounds=10, scheduler_params={"threshold": 1.0}))
    rounds = r.samples[0].rounds
    assert len(rounds) == 2 and rounds[1].accept_ratio == 0.0


def test_mode_aware_decoding_is_what_the_plan_decodes(engine, test_cfg):
    """decoding="mode_aware" decodes the committed distributions by their main mode (the
    tokenizer's mode_aware), and that differs from their mean (the default)."""
    scene = make_scene(test_cfg)
    answers = {
        mode: engine.plan([scene], PlanOptions(decoding=mode, return_probabilities=True))[0].samples[0]
        for mode in ("expectation", "mode_aware")
    }
    probs = torch.from_numpy(answers["mode_aware"].probabilities)[None]
    velocity = torch.tensor([scene.velocity], dtype=torch.float64)
    for mode, sample in answers.items():
        decoded = engine.tokenizer.decode(probs, velocity, mode=mode)["poses"][0].numpy()
        assert np.allclose(sample.poses, decoded, atol=1e-5), mode
    assert np.abs(answers["mode_aware"].poses - answers["expectation"].poses).max() > 1e-3


def test_autoregressive_baseline_with_and_without_cache(engine, test_cfg):
    """The AR baseline decodes the same trajectory with and without its KV cache."""
    scenes = [make_scene(test_cfg, 1), make_scene(test_cfg, 2)]
    a, b = plan_autoregressive(engine, scenes, True), plan_autoregressive(engine, scenes, False)
    assert a[0].shape == (40, 3) and np.abs(a[0] - b[0]).max() < 1e-4 and np.abs(a[1] - b[1]).max() < 1e-4


def test_imagine_returns_frames_and_tokens(engine, test_cfg):
    """imagine gives n_future_frames of tokens and decoded RGB frames, with or without given actions."""
    scenes = [make_scene(test_cfg, 1), make_scene(test_cfg, 2)]
    res = engine.imagine(scenes, [None, Actions(accelerations=np.zeros((40, 2)))], EditOptions(rounds=2))
    F, N = test_cfg.n_future_frames, test_cfg.tokens_per_frame
    for r in res:
        assert r.future_tokens.shape == (F, N)
        assert r.frames.shape == (F, test_cfg.image_height, test_cfg.image_width, 3) and r.frames.dtype == np.uint8


def _straight(speed=10.0):
    t = np.arange(1, 41) * 0.1
    return np.stack([speed * t, 0 * t], 1)


def test_surprise_properties(engine, test_cfg):
    """S(A, A) = 0, S >= 0, deterministic for a seed, and independent of the batch."""
    scene = make_scene(test_cfg, 6)
    tok = engine.tokenizer
    fact = Actions(trajectory=_straight())
    cfs = [
        Actions(trajectory=_straight()),
        Actions(trajectory=tok.shift_laterally(_straight(), 3.0)),
        Actions(accelerations=np.full((40, 2), -3.0)),
    ]
    (a,) = engine.surprise([scene], [fact], [cfs], EditOptions(seed=3), pixel_l1=True)
    assert a.overall[0] == 0.0 and (a.per_frame[0] == 0).all() and a.pixel_l1[0] == 0.0
    assert (a.overall >= 0).all() and a.overall[1] > 0 and a.per_frame.shape == (3, test_cfg.n_future_frames)
    (b,) = engine.surprise([scene], [fact], [cfs], EditOptions(seed=3), pixel_l1=True)
    assert np.array_equal(a.overall, b.overall)
    batch = engine.surprise(
        [make_scene(test_cfg, 7), scene],
        [None, fact],
        [[Actions(accelerations=np.ones((40, 2)))], cfs],
        [EditOptions(seed=9), EditOptions(seed=3)],
    )
    assert np.allclose(batch[1].overall, a.overall, atol=1e-6)


def test_world_model_passes_give_the_same_answers_and_can_be_stopped(engine, test_cfg):
    """With pass_rows the rollout runs in passes of at most that many rows: the same surprise and
    imagined futures as in one pass, cancelled() asked between the passes as between rounds."""
    from model_core import LateralShift
    from model_core.calls import Abandoned

    scenes = [make_scene(test_cfg, 6), make_scene(test_cfg, 7)]
    fact = [Actions(trajectory=_straight()), None]
    cfs = [[LateralShift(float(x)) for x in (-2.0, -1.0, 1.0, 2.0)], [LateralShift(1.5)]]
    opts = [EditOptions(seed=3, rounds=2), EditOptions(seed=5)]
    whole = engine.surprise(scenes, fact, cfs, opts)
    futures = engine.imagine(scenes, [None, None], opts, decode=False)
    asked: list[int] = []
    try:
        engine.pass_rows = 2
        parts = engine.surprise(scenes, fact, cfs, opts)
        futures_parts = engine.imagine(scenes, [None, None], opts, decode=False)
        calls = []
        with pytest.raises(Abandoned):  # one round a pass: the second question comes between passes
            engine.surprise(
                scenes[:1],
                fact[:1],
                cfs[:1],
                [EditOptions(rounds=1)],
                cancelled=lambda: calls.append(1) or len(calls) > 1,
            )
        assert len(calls) == 2
        # 5 rows (the factual and 4 offsets) in passes of 2, one round each: 3 passes' rounds, 2 between
        engine.surprise(
            scenes[:1], fact[:1], cfs[:1], [EditOptions(rounds=1)], cancelled=lambda: asked.append(1) and False
        )
    finally:
        engine.pass_rows = None
    for a, b in zip(whole, parts, strict=True):
        assert np.allclose(a.per_frame, b.per_frame, atol=1e-6)
    for a, b in zip(futures, futures_parts, strict=True):
        assert np.array_equal(a.future_tokens, b.future_tokens)
    assert len(asked) == 3 + 2


@pytest.mark.parametrize(
    "bad, field",
    [
        (dict(frame_tokens=np.zeros((2, 8), int)), "scenes[0].frame_tokens"),
        (dict(frame_tokens=np.full((3, 8), 64)), "scenes[0].frame_tokens"),
        (dict(frames=np.zeros((3, 30, 30, 3), np.uint8)), "scenes[0].frames"),
        (dict(frames=np.zeros((2, 32, 64, 3), np.uint8)), "scenes[0].frames"),
        (dict(frame_tokens=np.zeros((3, 8), int), velocity=(float("nan"), 0.0)), "scenes[0].velocity"),
        (dict(frame_tokens=np.zeros((3, 8), int), command="north"), "scenes[0].command"),
        (dict(), "scenes[0]"),
    ],
)
def test_bad_scenes_raise_value_errors_naming_the_field(engine, bad, field):
    """Engine calls check their inputs and name the problem."""
    kw = dict(velocity=(10.0, 0.0))
    kw.update(bad)
    with pytest.raises(InputError) as e:
        engine.plan([Scene(**kw)])
    assert e.value.field == field and isinstance(e.value, ValueError)


@pytest.mark.parametrize(
    "opt, field",
    [
        (PlanOptions(rounds=0), "options[0].rounds"),
        (PlanOptions(rounds=31), "options[0].rounds"),
        (PlanOptions(scheduler="nope"), "options[0].scheduler"),
        (PlanOptions(scheduler_params={"threshold": 2}), "options[0].scheduler_params"),
        (PlanOptions(decision=400), "options[0].decision"),
        (PlanOptions(n_samples=17), "options[0].n_samples"),
        (PlanOptions(decoding="median"), "options[0].decoding"),
    ],
)
def test_bad_options_raise(engine, test_cfg, opt, field):
    """Options out of range are refused with the field named."""
    with pytest.raises(InputError) as e:
        engine.plan([make_scene(test_cfg)], [opt])
    assert e.value.field == field


def test_bad_actions_raise(engine, test_cfg):
    """Action sequences of the wrong shape, range or kind are refused naming the sequence."""
    scene = make_scene(test_cfg)
    with pytest.raises(InputError, match=r"counterfactuals\[0\]\[1\].tokens"):
        engine.surprise([scene], [None], [[Actions(tokens=np.zeros(40, int)), Actions(tokens=np.full(40, 3600))]])
    with pytest.raises(InputError, match=r"actions\[0\].accelerations"):
        engine.imagine([scene], [Actions(accelerations=np.zeros((39, 2)))])
    with pytest.raises(InputError, match=r"actions\[0\]: give exactly one"):
        engine.imagine([scene], [Actions()])
    with pytest.raises(InputError, match=r"counterfactuals\[0\]"):
        engine.surprise([scene], [None], [[]])


def test_lateral_shift_counterfactuals(engine, test_cfg):
    """A zero shift is the factual itself (surprise 0); a shift of the factual changes the future."""
    from model_core import LateralShift

    scene = make_scene(test_cfg, 6)
    fact = Actions(trajectory=_straight())
    (r,) = engine.surprise([scene], [fact], [[LateralShift(0.0), LateralShift(4.0), LateralShift(-4.0)]])
    assert r.overall[0] < 1e-9 and r.overall[1] > 0 and r.overall[2] > 0


def test_frame_tokens_do_not_depend_on_the_batch():
    """In bf16 a frame's VQ tokens are the same alone, in a batch of frames, and inside a batch of
    scenes given as pixels (the tiny preset's tokenizer, where one batched pass over 8 frames
    changes some tokens): the service and the closed loop see the same tokens."""
    cfg = ModelConfig.from_name("tiny")
    torch.manual_seed(0)
    model = build_model(cfg, seed=0).to(torch.bfloat16)
    eng = WorldActionModel(model)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (8, cfg.image_height, cfg.image_width, 3), dtype=np.uint8)
    alone = np.concatenate([eng.encode_frames(frames[k : k + 1]) for k in range(8)])
    assert np.array_equal(eng.encode_frames(frames), alone)
    assert np.array_equal(eng.encode_frames(frames[3:]), alone[3:])
    F = cfg.n_context_frames
    scenes = [Scene(velocity=(5.0, 0.0), frames=frames[k : k + F]) for k in range(8 - F + 1)]
    ctx = eng.runs.context(scenes)
    for k in range(len(scenes)):
        assert np.array_equal(ctx.frame_tokens[k].cpu().numpy(), alone[k : k + F].reshape(-1))


@pytest.mark.parametrize("temperature", [1.3954e-45, 2.2e-311, 1e-20, MIN_TEMPERATURE / 2])
def test_a_vanishing_temperature_is_the_argmax(engine, test_cfg, temperature):
    """Temperatures below the floor (down to the smallest float, where log-probabilities over the
    temperature overflow) plan exactly as temperature 0; at the floor the candidates are drawn."""
    scene = make_scene(test_cfg, 6)
    opts = dict(rounds=3, scheduler="replace_js_freeze", decision="sample", top_d=164, n_samples=3, seed=9)
    (tiny,) = engine.plan([scene], PlanOptions(temperature=temperature, **opts))
    (zero,) = engine.plan([scene], PlanOptions(temperature=0.0, **opts))
    for a, b in zip(tiny.samples, zero.samples, strict=True):
        assert np.array_equal(a.action_tokens, b.action_tokens) and np.isfinite(a.poses).all()
    (floor,) = engine.plan([scene], PlanOptions(temperature=MIN_TEMPERATURE, **opts))
    assert all(np.isfinite(s.poses).all() for s in floor.samples)


def test_a_decision_tube_keeps_the_plan_on_its_decision(test_cfg):
    """With ``decision_tube_mps2`` every token and the decoded accelerations of a plan lie within
    the tube around its decision's own controls (clipped to the grid), for a forced decision and
    the argmax alike: a forced braking decision brakes; the answer is batch-invariant."""
    cfg = dataclasses.replace(test_cfg, decision_tube_mps2=0.3)
    eng = WorldActionModel(build_model(cfg, seed=1))
    scene = make_scene(cfg, 3, speed=12.0)
    vocab, tok = eng.decisions, eng.tokenizer
    brake = vocab.index(10, 0)
    opts = [PlanOptions(decision=brake, seed=1), PlanOptions(seed=2), PlanOptions(decision=17, n_samples=2, seed=3)]
    results = eng.plan([scene] * 3, opts)
    for r in results:
        for s in r.samples:
            want = np.clip(vocab.accelerations(12.0)[s.decision_index], -tok.accel_max, tok.accel_max)
            assert np.abs(tok.prototypes[s.action_tokens].numpy() - want).max() <= 0.3 + tok.step / 2 + 1e-9
            assert np.abs(s.accelerations - want).max() <= 0.3 + tok.step / 2 + 1e-9
    assert results[0].samples[0].accelerations[:, 0].mean() < -2.5  # -4 m/s^2 until it stops at 3 s
    (alone,) = eng.plan([scene], [opts[2]])
    assert all(
        np.array_equal(a.action_tokens, b.action_tokens) for a, b in zip(alone.samples, results[2].samples, strict=True)
    )


def test_a_decision_tower_reads_the_context_and_leaves_the_actions_alone(test_cfg):
    """A decision tower copied from the backbone gives the backbone's own decision
    probabilities and plans, cached or not; once its weights differ, the decision probabilities
    change while a forced decision's action tokens stay the backbone's (its cache is unchanged),
    and the answers stay batch-invariant."""
    base = build_model(test_cfg, seed=1)
    cfg = dataclasses.replace(test_cfg, decision_tower=True)
    model = build_model(cfg, seed=1)
    model.load_state_dict({**model.state_dict(), **base.state_dict()})
    model.decision_tower.from_backbone(model.backbone)
    eng, ref = WorldActionModel(model), WorldActionModel(base)
    scenes = [make_scene(cfg, k, speed=8.0 + k) for k in range(3)]
    opts = PlanOptions(rounds=2, decision="sample", top_d=8, n_samples=2, seed=4)
    for use_cache in (True, False):
        a, b = eng.plan(scenes, opts, use_cache=use_cache), ref.plan(scenes, opts, use_cache=use_cache)
        for x, y in zip(a, b, strict=True):
            assert [k for k, _ in x.decision_topk] == [k for k, _ in y.decision_topk]
            assert np.allclose([p for _, p in x.decision_topk], [p for _, p in y.decision_topk], rtol=1e-4)
            assert np.allclose(x.samples[0].poses, y.samples[0].poses, atol=1e-4)
    with torch.no_grad():
        for p in model.decision_tower.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    forced = PlanOptions(rounds=2, decision=123, seed=5)
    a, b = eng.plan(scenes, forced), ref.plan(scenes, forced)
    assert not np.allclose([p for _, p in a[0].decision_topk], [p for _, p in b[0].decision_topk], rtol=1e-2)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.samples[0].action_tokens, y.samples[0].action_tokens)
    (alone,) = eng.plan(scenes[1:2], forced)
    assert [k for k, _ in alone.decision_topk] == [k for k, _ in a[1].decision_topk]
    assert np.allclose([p for _, p in alone.decision_topk], [p for _, p in a[1].decision_topk], rtol=1e-5)
    assert np.array_equal(alone.samples[0].action_tokens, a[1].samples[0].action_tokens)


def test_the_autoregressive_baseline_keeps_to_the_decision_tube(test_cfg):
    """``plan_autoregressive`` under a tube of 0 m/s^2 (the nearest prototype of each step's
    control): its plan is its argmax decision's own controls integrated, within the grid's
    rounding, cached or not."""
    cfg = dataclasses.replace(test_cfg, decision_tube_mps2=0.0)
    eng = WorldActionModel(build_model(cfg, seed=1))
    scenes = [make_scene(cfg, k, speed=9.0 + k) for k in range(2)]
    tok = eng.tokenizer
    for use_cache in (True, False):
        poses = plan_autoregressive(eng, scenes, use_cache=use_cache)
        for scene, p, r in zip(scenes, poses, eng.plan(scenes), strict=True):
            d, v = r.decision_topk[0][0], float(scene.velocity[0])
            controls = torch.from_numpy(eng.decisions.accelerations(v)[d]).clamp(-tok.accel_max, tok.accel_max)
            want = tok.integrate(controls[None].double(), torch.tensor([[v, 0.0]], dtype=torch.float64))[0]
            rounding = 0.5 * (tok.step / 2) * cfg.horizon_s**2  # half a grid step of acceleration, 4 s long
            assert np.abs(p[-1, :2] - want[-1, :2].numpy()).max() < rounding + 0.05
