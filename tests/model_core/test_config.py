import pytest

from model_core import ModelConfig, build_model, count_parameters


def test_paper_preset_numbers():
    """paper-1b carries the paper's numbers."""
    c = ModelConfig.from_name("paper-1b")
    assert (c.d_model, c.n_layers, c.n_heads, c.n_kv_heads, c.head_dim) == (2048, 18, 16, 8, 128)
    assert c.mrope_section == (24, 20, 20) and c.rope_theta == 1e6
    assert c.codebook_size == 16384 and c.patch_size == 16
    assert (c.action_grid, c.accel_max, c.n_action_tokens, c.n_decisions) == (60, 4.0, 40, 400)
    assert (c.n_pos_x, c.n_pos_y) == (3350, 2500)


def test_paper_preset_counts_about_one_billion():
    """paper-1b built on the meta device counts 0.9-1.1 billion parameters."""
    n = count_parameters(build_model(ModelConfig.from_name("paper-1b"), device="meta"))
    assert 0.9e9 <= n <= 1.1e9


def test_unknown_preset_is_a_clear_error():
    """An unknown preset name raises a ValueError listing the known ones."""
    with pytest.raises(ValueError, match="unknown model preset 'huge'.*paper-1b"):
        ModelConfig.from_name("huge")


def test_inconsistent_config_is_refused():
    """Sections that do not sum to head_dim/2 are refused with the numbers in the message."""
    with pytest.raises(ValueError, match="mrope_section"):
        ModelConfig(d_model=256, n_heads=8, mrope_section=(8, 5, 5))
    with pytest.raises(ValueError, match="unknown model config fields"):
        ModelConfig.from_dict({"d_model": 64, "colour": "red"})


def test_round_trip_through_dict():
    """to_dict/from_dict give the same config."""
    c = ModelConfig.from_name("tiny")
    assert ModelConfig.from_dict(c.to_dict()) == c
