import torch

from model_core import ModelConfig
from model_core.layouts import policy_layout
from model_core.transformer import KVCache, MultimodalRotary, Transformer, mrope_axis_of_pair


def test_interleaved_sections_match_qwen3_vl():
    """For [24,20,20]: h owns pairs 1,4,..,58, w owns 2,5,..,59, t owns 0,3,..,57 and 60-63."""
    axis = mrope_axis_of_pair(128, (24, 20, 20))
    assert axis[1:60:3].eq(1).all() and axis[2:60:3].eq(2).all()
    assert axis[0:60:3].eq(0).all() and axis[60:].eq(0).all()
    assert [int((axis == a).sum()) for a in range(3)] == [24, 20, 20]


def test_mrope_equals_1d_rope_when_t_h_w_agree():
    """With t=h=w the multimodal tables are exactly the standard 1-D rotary tables."""
    cfg = ModelConfig.from_name("paper-1b")
    rot = MultimodalRotary(cfg)
    pos = torch.arange(300)
    cos, sin = rot(pos[None].expand(3, -1), torch.float32)
    # the standard 1-D table, computed as Llama/Qwen do (fp32 inverse frequencies times positions)
    inv = (1.0 / (1e6 ** (torch.arange(0, 128, 2, dtype=torch.float64) / 128))).float()
    freqs = pos[:, None].float() * inv[None]
    emb = torch.cat([freqs, freqs], -1)
    assert torch.allclose(cos[0, :, 0], emb.cos(), atol=1e-6)
    assert torch.allclose(sin[0, :, 0], emb.sin(), atol=1e-6)


def test_mrope_uses_each_axis():
    """Changing only the h index changes exactly the h-owned frequency pairs."""
    cfg = ModelConfig.from_name("tiny")
    rot = MultimodalRotary(cfg)
    a = torch.tensor([[5], [5], [5]])
    b = torch.tensor([[5], [9], [5]])
    _, ca = rot(a, torch.float32)  # sin: also moves for the slowest frequencies
    _, cb = rot(b, torch.float32)
    changed = (ca != cb)[0, 0, 0, : cfg.head_dim // 2]
    assert torch.equal(changed, mrope_axis_of_pair(cfg.head_dim, cfg.mrope_section) == 1)


def test_cached_and_uncached_forward_agree():
    """Prefill + block against the KV cache equals one uncached pass over the whole sequence (fp32, 1e-5)."""
    torch.manual_seed(0)
    cfg = ModelConfig.from_name("test")
    net = Transformer(cfg).eval()
    for p in net.parameters():
        p.data.normal_(0, 0.1) if p.dim() > 1 else None
    L = policy_layout(cfg)
    x = torch.randn(2, L.length, cfg.d_model)
    pos = L.positions()
    full = net(x, pos, L.mask())
    cut = L.starts["actions"]
    cache = KVCache.empty(cfg, 2, L.length, "cpu", torch.float32)
    net(x[:, :cut], pos[:, :cut], L.mask()[:cut, :cut], cache, 0)
    for _ in range(2):  # a second round rewrites the same slots and gives the same answer
        blk = net(x[:, cut:], pos[:, cut:], L.block_mask("actions"), cache, cut)
        assert (blk - full[:, cut:]).abs().max() < 1e-5
    # expanding rows keeps the context
    cache2 = cache.select(torch.tensor([1, 1, 0]))
    blk2 = net(x[[1, 1, 0], cut:], pos[:, cut:], None, cache2, cut)
    assert (blk2 - full[[1, 1, 0], cut:]).abs().max() < 1e-5
