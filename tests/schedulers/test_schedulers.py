import math

import pytest
import torch

from schedulers import (
    REGISTRY,
    FullReplace,
    ReplaceConfidence,
    ReplaceJSEntropy,
    ReplaceJSFreeze,
    RoundInput,
    js_divergence,
    make_scheduler,
    normalized_entropy,
)


def dist(*rows):
    """Hand-made distributions over a vocabulary of 4: one row per token."""
    return torch.tensor([rows], dtype=torch.float32)  # (1, N, 4)


P_SHARP = [0.97, 0.01, 0.01, 0.01]
P_FLAT = [0.25, 0.25, 0.25, 0.25]
P_MID = [0.4, 0.3, 0.2, 0.1]


def rin(r, probs, tokens, prev=None):
    return RoundInput(r, probs, probs.argmax(-1), torch.tensor([tokens]), prev)


def test_registry_names_and_schemas():
    """The four schedulers are registered by name with parameter schemas and defaults."""
    assert sorted(REGISTRY) == ["full_replace", "replace_confidence", "replace_js_entropy", "replace_js_freeze"]
    assert REGISTRY["replace_confidence"].parameters()["threshold"]["default"] == 0.5
    assert REGISTRY["replace_js_freeze"].parameters()["freeze_after"]["type"] == "integer"


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_round_one_accepts_everything(name):
    """Round 1 is initialisation: every token takes its candidate, whatever the rule."""
    s = make_scheduler(name)
    probs = dist(P_FLAT, P_MID, P_SHARP)
    out = s.step(rin(1, probs, [3, 3, 3]))
    assert out.accept.all() and out.tokens.tolist() == [[0, 0, 0]]
    assert out.stats[0].accept_ratio == 1.0 and out.stats[0].rejected_confidence is None


def test_full_replace_accepts_every_round():
    """full_replace takes every candidate in every round."""
    out = FullReplace().step(rin(2, dist(P_FLAT, P_SHARP), [1, 2], dist(P_FLAT, P_SHARP)))
    assert out.accept.all() and out.tokens.tolist() == [[0, 0]]


def test_replace_confidence_rule_exactly():
    """Accept iff the candidate's probability >= threshold (ties accepted); others keep their token."""
    s = ReplaceConfidence(threshold=0.4)
    probs = dist(P_SHARP, P_MID, P_FLAT)  # confidences 0.97, 0.4, 0.25
    out = s.step(rin(2, probs, [2, 2, 2], probs))
    assert out.accept.tolist() == [[True, True, False]]
    assert out.tokens.tolist() == [[0, 0, 2]]
    st = out.stats[0]
    assert math.isclose(st.accept_ratio, 2 / 3)
    assert math.isclose(st.accepted_confidence, (0.97 + 0.4) / 2, rel_tol=1e-6)
    assert math.isclose(st.rejected_confidence, 0.25, rel_tol=1e-6)
    ent = normalized_entropy(probs)[0]
    assert math.isclose(st.mean_normalized_entropy, float(ent.mean()), rel_tol=1e-6)
    assert math.isclose(float(ent[2]), 1.0, rel_tol=1e-6)


def test_replace_js_entropy_rule_exactly():
    """Update iff entropy >= tau_H, or JS(p, p_prev) >= tau_JS, or the argmax moved."""
    s = ReplaceJSEntropy(entropy_threshold=0.9, js_threshold=0.1)
    prev = dist(P_SHARP, P_SHARP, [0.01, 0.97, 0.01, 0.01], P_SHARP)
    now = dist(P_SHARP, P_FLAT, [0.6, 0.38, 0.01, 0.01], [0.9, 0.04, 0.03, 0.03])
    # token 0: settled; token 1: entropy 1.0; token 2: argmax moved 1 -> 0; token 3: small change, settled
    assert float(js_divergence(now[0, 3], prev[0, 3])) < 0.1
    out = s.step(rin(2, now, [0, 0, 1, 1], prev))
    assert out.accept.tolist() == [[False, True, True, False]]
    assert out.tokens.tolist() == [[0, 0, 0, 1]]


def test_replace_js_entropy_js_branch():
    """A large distribution change alone (same argmax, low entropy) triggers an update."""
    s = ReplaceJSEntropy(entropy_threshold=0.99, js_threshold=0.05)
    prev = dist([0.55, 0.44, 0.005, 0.005])
    now = dist(P_SHARP)
    assert float(js_divergence(now, prev)) >= 0.05
    assert s.step(rin(2, now, [1], prev)).accept.tolist() == [[True]]


def test_replace_js_freeze_freezes_after_k_settled_rounds():
    """A token settled for freeze_after rounds stays frozen even when it becomes unsettled."""
    s = ReplaceJSFreeze(entropy_threshold=0.9, js_threshold=0.1, freeze_after=2)
    sharp = dist(P_SHARP)
    s.step(rin(1, sharp, [3]))
    assert s.step(rin(2, sharp, [0], sharp)).accept.tolist() == [[False]]  # settled once
    assert s.step(rin(3, sharp, [0], sharp)).accept.tolist() == [[False]]  # settled twice -> frozen
    flat = dist(P_FLAT)
    out = s.step(rin(4, flat, [0], sharp))  # unsettled now, but frozen
    assert out.accept.tolist() == [[False]] and bool(s.state["frozen"].all())
    # without the freeze the same round would update
    plain = ReplaceJSEntropy(entropy_threshold=0.9, js_threshold=0.1)
    assert plain.step(rin(4, flat, [0], sharp)).accept.tolist() == [[True]]


def test_replace_js_freeze_resets_the_count_when_unsettled():
    """Settled, unsettled, settled: the unsettled round resets the count, so two settled rounds
    that are not consecutive do not freeze the token (freeze_after=2)."""
    s = ReplaceJSFreeze(entropy_threshold=0.9, js_threshold=0.1, freeze_after=2)
    sharp, flat = dist(P_SHARP), dist(P_FLAT)
    s.step(rin(1, sharp, [3]))
    s.step(rin(2, sharp, [0], sharp))  # settled: count 1
    s.step(rin(3, flat, [0], sharp))  # unsettled: count 0
    s.step(rin(4, sharp, [0], sharp))  # settled: count 1, not 2
    assert s.state["stable"].tolist() == [[1]] and not bool(s.state["frozen"].any())
    s.step(rin(5, sharp, [0], sharp))  # settled again: count 2, frozen
    assert bool(s.state["frozen"].all())


def test_parameters_are_validated():
    """Unknown scheduler, unknown parameter and out-of-range values are ValueErrors naming them."""
    with pytest.raises(ValueError, match="unknown scheduler; known"):
        make_scheduler("greedy")
    with pytest.raises(ValueError, match="unknown parameter for replace_confidence; it takes \\['threshold'\\]"):
        make_scheduler("replace_confidence", {"tau": 0.3})
    with pytest.raises(ValueError, match="threshold must lie in"):
        make_scheduler("replace_confidence", {"threshold": 1.5})
    with pytest.raises(ValueError, match="freeze_after must be an integer"):
        make_scheduler("replace_js_freeze", {"freeze_after": 2.5})
    with pytest.raises(ValueError, match="finite"):
        make_scheduler("replace_confidence", {"threshold": float("nan")})


def test_js_and_entropy_bounds():
    """JS is 0 for equal distributions, 1 bit for disjoint ones; entropy 0 for one-hot."""
    a, b = torch.tensor([1.0, 0, 0, 0]), torch.tensor([0, 1.0, 0, 0])
    assert float(js_divergence(a, a)) == 0.0
    assert math.isclose(float(js_divergence(a, b)), 1.0, rel_tol=1e-6)
    assert float(normalized_entropy(a)) == 0.0
