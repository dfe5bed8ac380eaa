"""Loading V-JEPA 2 weights: Meta .pt layout, Hugging Face layout, strictness and corrupt files."""

from __future__ import annotations

import os

import pytest
import torch

from navsim_wajepa.model.checkpoint import CheckpointError, convert_hf_state_dict, load_vjepa2_encoder
from navsim_wajepa.model.encoder import VJEPA2Encoder, vit_tiny

transformers = pytest.importorskip("transformers")

HIDDEN, LAYERS, HEADS, CROP = 64, 2, 4, 32


def _hf_model():
    config = transformers.VJEPA2Config(
        hidden_size=HIDDEN,
        num_hidden_layers=LAYERS,
        num_attention_heads=HEADS,
        crop_size=CROP,
        frames_per_clip=4,
        pred_hidden_size=32,
        pred_num_attention_heads=2,
        pred_num_hidden_layers=1,
    )
    torch.manual_seed(0)
    return transformers.VJEPA2Model(config).eval()


def _meta_names_from_hf(hf_state):
    """Hand-written inverse of the HF conversion, independent of convert_hf_state_dict."""
    meta = {}
    meta["patch_embed.proj.weight"] = hf_state["encoder.embeddings.patch_embeddings.proj.weight"]
    meta["patch_embed.proj.bias"] = hf_state["encoder.embeddings.patch_embeddings.proj.bias"]
    for i in range(LAYERS):
        hf, ours = f"encoder.layer.{i}.", f"blocks.{i}."
        for name in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
            for kind in ("weight", "bias"):
                meta[f"{ours}{name}.{kind}"] = hf_state[f"{hf}{name}.{kind}"]
        for kind in ("weight", "bias"):
            meta[f"{ours}attn.proj.{kind}"] = hf_state[f"{hf}attention.proj.{kind}"]
            parts = [hf_state[f"{hf}attention.{part}.{kind}"] for part in ("query", "key", "value")]
            meta[f"{ours}attn.qkv.{kind}"] = torch.cat(parts, dim=0)
    meta["norm.weight"] = hf_state["encoder.layernorm.weight"]
    meta["norm.bias"] = hf_state["encoder.layernorm.bias"]
    return meta


def _prefixed(state):
    return {f"module.backbone.{name}": tensor.clone() for name, tensor in state.items()}


def _write_meta_checkpoint(path, encoder_state, target_state):
    """Meta's training-checkpoint layout: prefixed state dicts plus optimiser / bookkeeping entries."""
    torch.save(
        {
            "encoder": _prefixed(encoder_state),
            "predictor": {"module.backbone.predictor_embed.weight": torch.zeros(2, 2)},
            "target_encoder": _prefixed(target_state),
            "opt": {"state": {}, "param_groups": [{"lr": 1e-4}]},
            "scaler": None,
            "epoch": 3,
            "loss": 0.5,
            "batch_size": 2,
            "world_size": 1,
            "lr": 1e-4,
        },
        path,
    )


def _video(batch=2, frames=4, height=CROP, width=CROP):
    return torch.randn(batch, 3, frames, height, width, generator=torch.Generator().manual_seed(5))


def _fresh_encoder():
    return VJEPA2Encoder(HIDDEN, LAYERS, HEADS).eval()


def test_meta_pt_and_hf_directory_and_safetensors_of_the_same_weights_give_identical_outputs(tmp_path):
    hf_model = _hf_model()
    hf_dir = tmp_path / "vjepa2-tiny-hf"
    hf_model.save_pretrained(hf_dir)
    meta_state = _meta_names_from_hf(hf_model.state_dict())
    other_state = {name: torch.randn_like(tensor) for name, tensor in meta_state.items()}
    meta_path = tmp_path / "vitt.pt"
    _write_meta_checkpoint(meta_path, meta_state, other_state)

    from_meta = load_vjepa2_encoder(meta_path, _fresh_encoder())
    from_dir = load_vjepa2_encoder(hf_dir, _fresh_encoder())
    from_file = load_vjepa2_encoder(str(hf_dir / "model.safetensors"), _fresh_encoder())
    x = _video()
    with torch.no_grad():
        out_meta, out_dir, out_file = from_meta(x), from_dir(x), from_file(x)
        out_hf = hf_model.get_vision_features(x.permute(0, 2, 1, 3, 4))
    assert torch.equal(out_meta, out_dir) and torch.equal(out_meta, out_file)
    assert (out_meta - out_hf).abs().max().item() < 1e-5


def test_key_selects_encoder_or_target_encoder_of_a_meta_checkpoint(tmp_path):
    torch.manual_seed(0)
    online, target = vit_tiny(), vit_tiny()
    path = tmp_path / "meta.pt"
    _write_meta_checkpoint(path, online.state_dict(), target.state_dict())
    loaded_online = load_vjepa2_encoder(path, vit_tiny())
    loaded_target = load_vjepa2_encoder(path, vit_tiny(), key="target_encoder")
    for name, tensor in online.state_dict().items():
        assert torch.equal(loaded_online.state_dict()[name], tensor), name
    for name, tensor in target.state_dict().items():
        assert torch.equal(loaded_target.state_dict()[name], tensor), name
    assert not torch.equal(loaded_online.blocks[0].attn.qkv.weight, loaded_target.blocks[0].attn.qkv.weight)


def test_bare_encoder_state_dict_file_loads(tmp_path):
    torch.manual_seed(0)
    source = vit_tiny()
    path = tmp_path / "bare.pt"
    torch.save(source.state_dict(), path)
    loaded = load_vjepa2_encoder(path, vit_tiny())
    assert torch.equal(loaded.norm.weight, source.norm.weight)
    assert torch.equal(loaded.blocks[1].mlp.fc2.weight, source.blocks[1].mlp.fc2.weight)


def test_unknown_key_in_meta_checkpoint_lists_the_available_ones(tmp_path):
    path = tmp_path / "meta.pt"
    state = vit_tiny().state_dict()
    _write_meta_checkpoint(path, state, state)
    with pytest.raises(CheckpointError, match=r"no state dict under key 'ema'.*'encoder'.*'target_encoder'"):
        load_vjepa2_encoder(path, vit_tiny(), key="ema")


def test_hf_checkpoint_refuses_target_encoder_key(tmp_path):
    hf_dir = tmp_path / "hf"
    _hf_model().save_pretrained(hf_dir)
    with pytest.raises(CheckpointError, match="only the 'encoder' weights"):
        load_vjepa2_encoder(hf_dir, _fresh_encoder(), key="target_encoder")


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_truncated_file_fails_naming_the_file(tmp_path, suffix):
    path = tmp_path / f"weights{suffix}"
    if suffix == ".pt":
        torch.save({"encoder": _prefixed(vit_tiny().state_dict())}, path)
    else:
        from safetensors.torch import save_file

        save_file(convert_hf_state_dict(_hf_model().state_dict()), str(path))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=f"weights{suffix}"):
        load_vjepa2_encoder(path, vit_tiny())


def test_missing_unexpected_and_misshaped_keys_are_all_named_in_one_error(tmp_path):
    state = vit_tiny().state_dict()
    del state["blocks.1.mlp.fc1.bias"]
    state["blocks.0.attn.qkv.weight"] = torch.zeros(10, 64)
    state["pos_embed"] = torch.zeros(1, 16, 64)
    path = tmp_path / "bad.pt"
    _write_meta_checkpoint(path, state, state)
    with pytest.raises(CheckpointError) as error:
        load_vjepa2_encoder(path, vit_tiny())
    message = str(error.value)
    assert "bad.pt" in message
    assert "missing (1): blocks.1.mlp.fc1.bias" in message
    assert "unexpected (1): pos_embed" in message
    assert "blocks.0.attn.qkv.weight: checkpoint (10, 64) vs model (192, 64)" in message


@pytest.mark.parametrize("problem", ["missing", "wrong_shape"])
def test_single_bad_key_fails_with_a_message_naming_it(tmp_path, problem):
    state = vit_tiny().state_dict()
    if problem == "missing":
        del state["norm.weight"]
    else:
        state["norm.weight"] = torch.ones(65)
    path = tmp_path / "one_bad.pt"
    torch.save({"encoder": _prefixed(state)}, path)
    with pytest.raises(CheckpointError, match=r"norm\.weight"):
        load_vjepa2_encoder(path, vit_tiny())


def test_encoder_of_a_different_size_is_refused(tmp_path):
    path = tmp_path / "tiny.pt"
    torch.save({"encoder": _prefixed(vit_tiny().state_dict())}, path)
    with pytest.raises(CheckpointError, match=r"missing \(12\): blocks\.2\."):
        load_vjepa2_encoder(path, vit_tiny(depth=3))


class _NotATensor:
    pass


def test_pickled_objects_are_refused_by_weights_only_loading(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"encoder": {"norm.weight": _NotATensor()}}, path)
    with pytest.raises(CheckpointError, match="evil.pt"):
        load_vjepa2_encoder(path, vit_tiny())


def test_nonexistent_path_and_empty_directory_fail_clearly(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_vjepa2_encoder(tmp_path / "nope.pt", vit_tiny())
    with pytest.raises(CheckpointError, match="model.safetensors"):
        load_vjepa2_encoder(tmp_path, vit_tiny())


def test_convert_hf_state_dict_fuses_query_key_value_in_order_and_drops_predictor_keys():
    hf_state = _hf_model().state_dict()
    assert any(name.startswith("predictor.") for name in hf_state)
    converted = convert_hf_state_dict(hf_state)
    assert set(converted) == set(_fresh_encoder().state_dict())
    for kind in ("weight", "bias"):
        fused = converted[f"blocks.1.attn.qkv.{kind}"]
        for j, part in enumerate(("query", "key", "value")):
            assert torch.equal(fused[j * HIDDEN : (j + 1) * HIDDEN], hf_state[f"encoder.layer.1.attention.{part}.{kind}"])


def test_convert_hf_state_dict_handles_the_classifier_prefix_and_reports_incomplete_qkv():
    hf_state = _hf_model().state_dict()
    classifier_state = {f"vjepa2.{name}": tensor for name, tensor in hf_state.items()}
    classifier_state["pooler.query_tokens"] = torch.zeros(1, 1, HIDDEN)
    classifier_state["classifier.weight"] = torch.zeros(3, HIDDEN)
    assert set(convert_hf_state_dict(classifier_state)) == set(_fresh_encoder().state_dict())

    del hf_state["encoder.layer.0.attention.value.weight"]
    converted = convert_hf_state_dict(hf_state)
    assert "blocks.0.attn.qkv.weight" not in converted
    assert {"blocks.0.attn.query.weight", "blocks.0.attn.key.weight"} <= set(converted)


def test_loading_keeps_the_file_untouched(tmp_path):
    path = tmp_path / "meta.pt"
    state = vit_tiny().state_dict()
    _write_meta_checkpoint(path, state, state)
    before = (os.path.getsize(path), path.read_bytes())
    load_vjepa2_encoder(path, vit_tiny())
    assert (os.path.getsize(path), path.read_bytes()) == before
