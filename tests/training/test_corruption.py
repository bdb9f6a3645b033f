"""The training corruptions: causal-suffix action corruption and its fully corrupted share."""

import torch

from training.train import corrupt_suffix


def _clean_prefix(tokens: torch.Tensor, noisy: torch.Tensor) -> torch.Tensor:
    """Per row, the length of the clean prefix (the first position where a token was replaced;
    a replacement may draw the same token, so this is at least the kept length)."""
    differ = noisy != tokens
    first = torch.where(differ.any(-1), differ.float().argmax(-1), torch.full((len(tokens),), tokens.shape[1]))
    return first


def test_suffix_corruption_keeps_a_clean_prefix_and_corrupts_the_rest():
    """Every row is a clean prefix and then tokens drawn uniformly: with a uniform gamma the first
    token is corrupted in about 1 row in 40 (H = 40); with ``full`` = 0.5, in about half."""
    gen = torch.Generator().manual_seed(0)
    tokens = torch.zeros(4000, 40, dtype=torch.long)  # vocabulary 3600: a redraw of 0 is rare
    noisy = corrupt_suffix(tokens, 3600, gen)
    prefix = _clean_prefix(tokens, noisy)
    for row, k in zip(noisy[:200], prefix[:200], strict=True):
        assert (row[k:] != 0).float().mean() > 0.9  # after the prefix, nearly every token redrawn
    assert abs(float((prefix == 0).float().mean()) - 1 / 40) < 0.01
    full = _clean_prefix(tokens, corrupt_suffix(tokens, 3600, gen, full=0.5))
    assert abs(float((full == 0).float().mean()) - (0.5 + 0.5 / 40)) < 0.03
