import pytest
import torch

from model_core.layouts import LAYOUTS, Layout, policy_layout, world_layout, world_policy_layout
from model_core.transformer import Transformer


@pytest.fixture(scope="module")
def net(test_cfg):
    torch.manual_seed(0)
    t = Transformer(test_cfg).eval()
    for p in t.parameters():
        if p.dim() > 1:
            p.data.normal_(0, 0.2)
    return t


def _reach(mask: torch.Tensor) -> torch.Tensor:
    """Transitive closure: which tokens can influence which through any number of layers."""
    r = mask.clone()
    while True:
        nxt = r | ((r.float() @ r.float()) > 0)
        if torch.equal(nxt, r):
            return r
        r = nxt


def _outputs(net, L: Layout, x):
    return net(x, L.positions(), L.mask())


def _check(net, L: Layout, pairs):
    """For each (i, j, must_see): perturbing token j changes row i iff must_see."""
    torch.manual_seed(1)
    x = torch.randn(1, L.length, net.cfg.d_model)
    base = _outputs(net, L, x)
    for i, j, must_see in pairs:
        y = x.clone()
        y[0, j] += 1.0
        diff = (_outputs(net, L, y)[0, i] - base[0, i]).abs().max().item()
        if must_see:
            assert diff > 1e-4, f"{L.mode}: position {i} should see {j}"
        else:
            assert diff == 0.0, f"{L.mode}: position {i} leaks from {j} ({diff})"


def _pairs_from_mask(L: Layout, n: int = 60):
    g = torch.Generator().manual_seed(0)
    reach = _reach(L.mask())
    m = L.mask()
    out = []
    for _ in range(n):
        i, j = (int(v) for v in torch.randint(0, L.length, (2,), generator=g))
        if not reach[i, j]:
            out.append((i, j, False))
        elif m[i, j]:
            out.append((i, j, True))
    return out


@pytest.mark.parametrize("mode", sorted(LAYOUTS))
def test_random_pairs_follow_the_mask(net, test_cfg, mode):
    """Tokens a position must not see (even indirectly) never move its output; direct ones do."""
    L = LAYOUTS[mode](test_cfg)
    _check(net, L, _pairs_from_mask(L))


def test_policy_context_never_sees_the_plan(net, test_cfg):
    """Context and decision query see neither the decision nor the actions; actions see all of the
    context, the decision and each other (bidirectional)."""
    L = policy_layout(test_cfg)
    dq, d, a = L.starts["decision_query"], L.starts["decision"], L.span("actions")
    frames = L.span("frames")
    _check(
        net,
        L,
        [
            (dq, d, False),
            (dq, a.start, False),
            (frames.start, frames.start + 1, False),
            (a.start, a.stop - 1, True),
            (a.stop - 1, a.start, True),
            (a.start, d, True),
            (a.start, frames.start, True),
            (d, dq, True),
            (frames.start + 1, frames.start, True),
        ],
    )


def test_world_actions_condition_the_future(net, test_cfg):
    """Future frames see every action and each other; actions never see the future."""
    L = world_layout(test_cfg)
    a, v = L.span("actions"), L.span("future")
    _check(
        net,
        L,
        [
            (v.start, a.stop - 1, True),
            (v.start, v.stop - 1, True),
            (a.stop - 1, v.start, False),
            (a.start, a.start + 1, False),
        ],
    )


def test_world_policy_noisy_blocks_never_see_their_clean_targets(net, test_cfg):
    """noisy A_h sees clean Y_<h but not clean A_h or later; noisy V_h sees clean A_h, not clean V_h;
    clean blocks never see noisy ones."""
    L = world_policy_layout(test_cfg, dual=True)
    s = L.starts
    _check(
        net,
        L,
        [
            (s["noisy_A1"], s["A1"], False),
            (s["noisy_A1"], s["V1"], False),
            (s["noisy_A1"], s["V0"], True),
            (s["noisy_A1"], s["A0"], True),
            (s["noisy_V1"], s["V1"], False),
            (s["noisy_V1"], s["A1"], True),
            (s["noisy_V0"], s["noisy_A0"], False),
            (s["A1"], s["noisy_A1"], False),
            (s["V0"], s["A1"], False),
            (s["A1"], s["V0"], True),
            (s["noisy_A0"], s["frames"], True),
        ],
    )


def test_noisy_twins_share_positions(test_cfg):
    """A noisy block sits at its clean twin's positions; image tokens carry (frame, row, col)."""
    L = world_policy_layout(test_cfg, dual=True)
    pos = L.positions()
    assert torch.equal(pos[:, L.span("noisy_V1")], pos[:, L.span("V1")])
    fr = pos[:, L.span("frames")]
    gh, gw = test_cfg.grid_hw
    base = fr[0, 0]
    assert fr[0].max() - base == test_cfg.n_context_frames - 1
    assert fr[1].max() - base == gh - 1 and fr[2].max() - base == gw - 1
    # the index after an image continues at max + 1
    assert pos[0, L.starts["ego"]] == base + max(test_cfg.n_context_frames, gh, gw)


def test_sees_must_name_earlier_segments(test_cfg):
    """A segment that claims to see a later segment is a construction error."""
    from model_core.layouts import Kind, Segment

    L = Layout(test_cfg, "x", [Segment("a", Kind.SPECIAL, 1, sees=("b",)), Segment("b", Kind.SPECIAL, 1)])
    with pytest.raises(ValueError, match="do not come before"):
        L.mask()


def test_modes_are_built_in_one_place(test_cfg):
    """Every mode's layout comes from the layouts module and covers its stated length."""
    for name, fn in LAYOUTS.items():
        L = fn(test_cfg)
        assert L.mask().shape == (L.length, L.length) and L.positions().shape == (3, L.length)
        assert L.mode == name and L.length == sum(seg.length for seg in L.segments)
