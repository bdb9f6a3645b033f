import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from model_core import (
    CheckpointError,
    InputError,
    ModelSpec,
    PlanOptions,
    Scene,
    build_model,
    load_checkpoint,
    load_spec,
    save_checkpoint,
)
from model_core.checkpoint import MANIFEST_FILE, load_model, sha256_file


@pytest.fixture()
def model(test_cfg):
    return build_model(test_cfg, seed=7)


def _same_state(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k].to(sa[k].dtype)) for k in sa)


def test_round_trip(tmp_path, model):
    """save -> load gives the same weights, config and a stable checkpoint hash."""
    save_checkpoint(model, tmp_path / "ck", card={"name": "unit"})
    loaded, raw = load_model(tmp_path / "ck")
    assert _same_state(model, loaded)
    assert raw["preset"] == "test" and raw["card"]["name"] == "unit"
    assert not any(b.is_meta for b in loaded.buffers())
    eng = load_checkpoint(tmp_path / "ck", dtype="fp32")
    assert eng.name == "unit" and len(eng.checkpoint_id) == 16


def test_sharded_round_trip(tmp_path, model):
    """Above the shard size the weights are split with an index, and load back the same."""
    save_checkpoint(model, tmp_path / "ck", shard_bytes=200_000)
    shards = sorted(p.name for p in (tmp_path / "ck").glob("model-*.safetensors"))
    assert len(shards) > 1 and (tmp_path / "ck" / "model.safetensors.index.json").is_file()
    loaded, _ = load_model(tmp_path / "ck")
    assert _same_state(model, loaded)


def test_bf16_checkpoint_loads_in_bf16(tmp_path, model):
    """Weights saved in bf16 load as bf16 without a round trip through fp32."""
    save_checkpoint(model, tmp_path / "ck", dtype=torch.bfloat16)
    loaded, _ = load_model(tmp_path / "ck", dtype=torch.bfloat16)
    assert loaded.action_head.weight.dtype == torch.bfloat16
    assert loaded.backbone.rotary.inv_freq.dtype == torch.float32  # rotary tables stay fp32


def test_missing_file_is_named(tmp_path, model):
    """A file listed in the manifest but gone is named in the error."""
    save_checkpoint(model, tmp_path / "ck")
    (tmp_path / "ck" / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="model.safetensors: listed in the manifest but missing"):
        load_model(tmp_path / "ck")


def test_hash_mismatch_is_named(tmp_path, model):
    """A changed weight file fails its sha256 check, naming the file."""
    save_checkpoint(model, tmp_path / "ck")
    f = tmp_path / "ck" / "model.safetensors"
    data = bytearray(f.read_bytes())
    data[-1] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="model.safetensors: sha256 does not match"):
        load_model(tmp_path / "ck")


def _rewrite_manifest(d):
    files = json.loads((d / MANIFEST_FILE).read_text())["files"]
    (d / MANIFEST_FILE).write_text(json.dumps({"files": {f: sha256_file(d / f) for f in files}}))


def test_shape_mismatch_is_named(tmp_path, model, test_cfg):
    """Weights that do not fit the config name the file, the tensor and both shapes."""
    d = tmp_path / "ck"
    save_checkpoint(model, d)
    raw = json.loads((d / "config.json").read_text())
    raw["model"]["ffn_dim"] = 96
    (d / "config.json").write_text(json.dumps(raw))
    _rewrite_manifest(d)
    with pytest.raises(
        CheckpointError,
        match=r"model.safetensors: tensor '.*mlp.*' has shape \(64, 128\), the config expects \(64, 96\)",
    ):
        load_model(d)


def test_unknown_preset_is_named(tmp_path, model):
    """A config naming an unknown preset fails on config.json."""
    d = tmp_path / "ck"
    save_checkpoint(model, d)
    raw = json.loads((d / "config.json").read_text())
    raw["preset"] = "paper-7b"
    (d / "config.json").write_text(json.dumps(raw))
    _rewrite_manifest(d)
    with pytest.raises(CheckpointError, match="config.json: preset: unknown 'paper-7b'"):
        load_model(d)


def _edit_config(d, edit):
    raw = json.loads((d / "config.json").read_text())
    edit(raw)
    (d / "config.json").write_text(json.dumps(raw))
    _rewrite_manifest(d)


CONFIG_CASES = [
    ("unknown version", lambda r: r.update(format_version=99), r"config.json: format_version: 99 is not a known"),
    ("no version", lambda r: r.pop("format_version"), r"config.json: format_version: None is not a known"),
    ("field missing", lambda r: r["model"].pop("d_model"), r"config.json: model: missing .*\['d_model'\]"),
    ("wrong type", lambda r: r["model"].update(n_layers="six"), r"config.json: model: n_layers: must be an integer"),
    ("bool for int", lambda r: r["model"].update(n_heads=True), r"config.json: model: n_heads: must be an integer"),
    ("tuple length", lambda r: r["model"].update(mrope_section=[4, 2]), r"model: mrope_section: must be a list of 3"),
    ("no model", lambda r: r.pop("model"), r"config.json: model: missing"),
    ("model not an object", lambda r: r.update(model=[1]), r"config.json: model: must be an object"),
]


@pytest.mark.parametrize("edit,match", [c[1:] for c in CONFIG_CASES], ids=[c[0] for c in CONFIG_CASES])
def test_config_is_validated(tmp_path, model, edit, match):
    """config.json is checked field by field (known format version, every field present and of its
    type) before any weight is read; the error names the file and the field."""
    d = tmp_path / "ck"
    save_checkpoint(model, d)
    _edit_config(d, edit)
    with pytest.raises(CheckpointError, match=match):
        load_model(d)


def test_config_wider_than_weights_names_the_file(tmp_path, model):
    """A config asking for more layers than the weights hold names the weight file and config.json."""
    d = tmp_path / "ck"
    save_checkpoint(model, d)
    _edit_config(d, lambda r: r["model"].update(n_layers=r["model"]["n_layers"] + 1))
    with pytest.raises(CheckpointError, match=r"model.safetensors: no weights for .* which .*config.json asks for"):
        load_model(d)


def test_pickle_files_are_refused(tmp_path, model):
    """Any pickle-based weight file in the directory is refused outright."""
    d = tmp_path / "ck"
    save_checkpoint(model, d)
    (d / "pytorch_model.bin").write_bytes(b"\x80\x04not really")
    with pytest.raises(CheckpointError, match="pytorch_model.bin: pickle-based"):
        load_model(d)


def test_not_a_checkpoint(tmp_path):
    """A directory without a manifest or a path that does not exist is a clear error."""
    with pytest.raises(CheckpointError, match="not found"):
        load_model(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="MANIFEST.json: missing"):
        load_model(tmp_path / "empty")


def test_lora_adapter_is_merged_at_load(tmp_path, model, test_cfg):
    """W + (alpha/r) B A is what the loaded model holds for an adapted weight."""
    d = tmp_path / "ck"
    name = "backbone.layers.0.attn.wqkv.weight"
    W = model.state_dict()[name]
    r = 4
    A, B = torch.randn(r, W.shape[1]), torch.randn(W.shape[0], r)
    save_checkpoint(
        model, d, adapter={f"{name}.lora_A": A, f"{name}.lora_B": B}, adapter_config={"rank": r, "alpha": 8}
    )
    loaded, _ = load_model(d)
    assert torch.allclose(loaded.state_dict()[name], W + 2.0 * (B @ A), atol=1e-5)
    other = "backbone.layers.1.attn.wqkv.weight"
    assert torch.equal(loaded.state_dict()[other], model.state_dict()[other])


def test_lora_adapter_that_does_not_fit_is_named(tmp_path, model):
    """An adapter with wrong shapes fails naming the adapter file and the weight."""
    d = tmp_path / "ck"
    name = "backbone.layers.0.attn.wqkv.weight"
    save_checkpoint(
        model,
        d,
        adapter={f"{name}.lora_A": torch.zeros(2, 5), f"{name}.lora_B": torch.zeros(64, 2)},
        adapter_config={"rank": 2, "alpha": 2},
    )
    with pytest.raises(CheckpointError, match="adapter_model.safetensors: adapter for"):
        load_model(d)


def test_unexpected_tensor_is_named(tmp_path, model):
    """A tensor the model does not have is refused, naming it."""
    d = tmp_path / "ck"
    save_checkpoint(model, d)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    state["extra.weight"] = torch.zeros(2)
    save_file(state, str(d / "model.safetensors"))
    _rewrite_manifest(d)
    with pytest.raises(CheckpointError, match="unexpected tensor 'extra.weight'"):
        load_model(d)


def test_a_version_1_config_reads_as_it_was_served(tmp_path, model):
    """Format version 1 predates the decision vocabulary's path set and tube: such a checkpoint
    loads with the arcs it was trained on and no tube; an unknown path set is named."""
    d = tmp_path / "ck"
    save_checkpoint(model, d)

    def to_v1(r):
        r["format_version"] = 1
        for name in ("decision_paths", "decision_tube_mps2"):
            r["model"].pop(name)

    _edit_config(d, to_v1)
    loaded, _ = load_model(d)
    assert loaded.cfg.decision_paths == "arcs-15m" and loaded.cfg.decision_tube_mps2 is None
    _edit_config(d, lambda r: r["model"].update(decision_paths="clothoids"))
    with pytest.raises(CheckpointError, match="model: decision_paths='clothoids' is not a known path set"):
        load_model(d)


def test_a_checkpoints_spec_reads_no_weights_and_checks_as_the_engine(tmp_path, model):
    """``load_spec``: the config, identity, card, device and dtype the engine has, the same
    description, the same input errors, and no weights (the weights file need not even be
    there); the engine itself is a spec with its model."""
    save_checkpoint(model, tmp_path / "ck", card={"name": "m"})
    engine = load_checkpoint(tmp_path / "ck")
    (tmp_path / "ck" / "model.safetensors").unlink()
    spec = load_spec(tmp_path / "ck")
    assert isinstance(engine, ModelSpec) and not hasattr(spec, "model")
    assert spec.describe() == engine.describe() and spec.weights_bytes == 0 < engine.weights_bytes
    cfg = spec.cfg
    bad = [
        Scene(
            velocity=(1.0, 0.0), frame_tokens=np.full((cfg.n_context_frames, cfg.tokens_per_frame), cfg.codebook_size)
        ),
        Scene(velocity=(1.0, 0.0), frames=np.zeros((cfg.n_context_frames, 10, 100, 3), np.uint8)),
        Scene(velocity=(float("nan"), 0.0), frame_tokens=np.zeros((cfg.n_context_frames, cfg.tokens_per_frame), int)),
    ]
    for scene in bad:
        errors = []
        for checker in (spec, engine):
            with pytest.raises(InputError) as e:
                checker.check_scene(scene)
            errors.append((e.value.field, e.value.message))
        assert errors[0] == errors[1], errors
    for checker in (spec, engine):
        with pytest.raises(InputError, match="decision index"):
            checker.check_options(PlanOptions(decision=cfg.n_decisions))
