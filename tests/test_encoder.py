"""V-JEPA 2 encoder: equivalence with Hugging Face transformers and with a naive reference of the released RoPE,
masking, time offset, released sizes, mixed precision."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from navsim_wajepa.model.checkpoint import convert_hf_state_dict
from navsim_wajepa.model.encoder import VJEPA2Encoder, vit_giant, vit_huge, vit_large, vit_tiny

transformers = pytest.importorskip("transformers")


def _random_video(batch: int, frames: int, height: int, width: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 3, frames, height, width, generator=generator)


def _randomise_norms(encoder: VJEPA2Encoder, seed: int = 1) -> VJEPA2Encoder:
    """Make a random encoder a sharp test subject: LayerNorms are initialised to (1, 0), so give them random affine
    values; and with std-0.02 weights attention is almost uniform and positions barely matter, so scale the q/k
    rows of qkv by 8 (attention logits of order 1, a wrong RoPE then changes outputs by ~0.5 instead of ~1e-3)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, param in encoder.named_parameters():
            if "norm" in name:
                param.copy_(torch.randn(param.shape, generator=generator) * 0.1 + (1.0 if "weight" in name else 0.0))
        for block in encoder.blocks:
            block.attn.qkv.weight[: 2 * encoder.embed_dim].mul_(8.0)
    return encoder


def _tiny(seed: int = 0, **kwargs) -> VJEPA2Encoder:
    torch.manual_seed(seed)
    return _randomise_norms(vit_tiny(**kwargs)).eval()


# ----------------------------------------------------------------------------------------------------------------
# A deliberately naive reference of V-JEPA 2's attention and 3D RoPE, written from the released code's definition in float64, sharing
# no code with the encoder (only its weights are read).


def _naive_positions(grid_t: int, grid_h: int, grid_w: int):
    positions = []
    for t in range(grid_t):
        for h in range(grid_h):
            for w in range(grid_w):
                positions.append((t, h, w))
    return torch.tensor(positions, dtype=torch.float64)  # [N, 3], row n = token n


def _naive_rope(u: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
    """u [..., N, head_dim], positions [..., N, 3]; loops over the three axes and the dims of each."""
    head_dim = u.shape[-1]
    d = 2 * ((head_dim // 3) // 2)
    m = d // 2
    out = u.clone()
    for axis in range(3):
        start = axis * d
        p = positions[..., axis]
        for i in range(d):
            theta = p * (10000.0 ** (-(i % m) / m))  # tiled angles: dim i uses theta_(i mod m)
            if i % 2 == 0:
                rotated = -u[..., start + i + 1]
            else:
                rotated = u[..., start + i - 1]
            out[..., start + i] = u[..., start + i] * torch.cos(theta) + rotated * torch.sin(theta)
    return out  # dims 3d.. are left unrotated


def _naive_layer_norm(x, weight, bias, eps):
    mean = x.mean(-1, keepdim=True)
    var = ((x - mean) ** 2).mean(-1, keepdim=True)
    return (x - mean) / torch.sqrt(var + eps) * weight + bias


def naive_encoder_forward(encoder: VJEPA2Encoder, x: torch.Tensor, keep=None, time_offset: int = 0):
    sd = {k: v.detach().double() for k, v in encoder.state_dict().items()}
    width, heads = encoder.embed_dim, encoder.num_heads
    head_dim = width // heads
    eps = 1e-6
    x = x.double()
    batch = x.shape[0]
    patches = F.conv3d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=(2, 16, 16))
    grid_t, grid_h, grid_w = patches.shape[2:]
    tokens = patches.permute(0, 2, 3, 4, 1).reshape(batch, -1, width)
    positions = _naive_positions(grid_t, grid_h, grid_w)
    positions[:, 0] += time_offset
    positions = positions.expand(batch, -1, -1)
    if keep is not None:
        tokens = torch.stack([tokens[b, keep[b]] for b in range(batch)])
        positions = torch.stack([positions[b, keep[b]] for b in range(batch)])
    for i in range(encoder.depth):
        p = f"blocks.{i}."
        h = _naive_layer_norm(tokens, sd[p + "norm1.weight"], sd[p + "norm1.bias"], eps)
        qkv = h @ sd[p + "attn.qkv.weight"].T + sd[p + "attn.qkv.bias"]
        q, k, v = (qkv[..., j * width : (j + 1) * width] for j in range(3))
        q, k, v = (t.reshape(batch, -1, heads, head_dim).transpose(1, 2) for t in (q, k, v))
        pos = positions.unsqueeze(1)
        q, k = _naive_rope(q, pos), _naive_rope(k, pos)
        attn = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(head_dim), dim=-1)
        out = (attn @ v).transpose(1, 2).reshape(batch, -1, width)
        tokens = tokens + out @ sd[p + "attn.proj.weight"].T + sd[p + "attn.proj.bias"]
        h = _naive_layer_norm(tokens, sd[p + "norm2.weight"], sd[p + "norm2.bias"], eps)
        h = h @ sd[p + "mlp.fc1.weight"].T + sd[p + "mlp.fc1.bias"]
        h = 0.5 * h * (1.0 + torch.erf(h / math.sqrt(2.0)))
        tokens = tokens + h @ sd[p + "mlp.fc2.weight"].T + sd[p + "mlp.fc2.bias"]
    return _naive_layer_norm(tokens, sd["norm.weight"], sd["norm.bias"], eps)


def _sorted_random_keep(batch: int, num_tokens: int, kept: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    rows = [torch.randperm(num_tokens, generator=generator)[:kept].sort().values for _ in range(batch)]
    return torch.stack(rows)


# Two head sizes: 16 (vit_tiny: 4 dims per axis, 4-dim tail) and 64 (the ViT-L / ViT-g split: 20 per axis).
NAIVE_CONFIGS = {
    "tiny_head16": dict(embed_dim=64, depth=2, num_heads=4),
    "head64": dict(embed_dim=128, depth=1, num_heads=2),
}


@pytest.mark.parametrize("config_name", sorted(NAIVE_CONFIGS))
@pytest.mark.parametrize("height,width", [(64, 128), (128, 64)])
@pytest.mark.parametrize("masked", [False, True])
def test_matches_naive_reference_of_released_rope_on_non_square_inputs(config_name, height, width, masked):
    torch.manual_seed(0)
    encoder = _randomise_norms(VJEPA2Encoder(**NAIVE_CONFIGS[config_name])).eval()
    x = _random_video(2, 4, height, width)
    keep = _sorted_random_keep(2, 2 * (height // 16) * (width // 16), 23) if masked else None
    with torch.no_grad():
        ours = encoder(x, keep=keep)
    reference = naive_encoder_forward(encoder, x, keep=keep)
    assert ours.shape == reference.shape
    assert (ours.double() - reference).abs().max().item() < 2e-5


# ----------------------------------------------------------------------------------------------------------------
# Hugging Face transformers VJEPA2Model as an independent reference (exact for unmasked square crop-size inputs).


def _tiny_hf_model(hidden: int, layers: int, heads: int, crop: int):
    config = transformers.VJEPA2Config(
        hidden_size=hidden,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        crop_size=crop,
        frames_per_clip=4,
        pred_hidden_size=32,
        pred_num_attention_heads=2,
        pred_num_hidden_layers=1,
    )
    torch.manual_seed(0)
    model = transformers.VJEPA2Model(config).eval()
    with torch.no_grad():  # sharpen attention, as _randomise_norms does for our encoders
        for layer in model.encoder.layer:
            layer.attention.query.weight.mul_(8.0)
            layer.attention.key.weight.mul_(8.0)
    return model


@pytest.mark.parametrize(
    "hidden,layers,heads,crop,batch,frames",
    [(64, 2, 4, 32, 2, 4), (128, 2, 2, 64, 1, 4), (128, 2, 2, 64, 2, 2), (128, 1, 2, 48, 1, 6)],
)
def test_matches_hf_transformers_vjepa2_with_converted_weights(hidden, layers, heads, crop, batch, frames):
    hf_model = _tiny_hf_model(hidden, layers, heads, crop)
    encoder = VJEPA2Encoder(hidden, layers, heads).eval()
    encoder.load_state_dict(convert_hf_state_dict(hf_model.state_dict()), strict=True)
    x = _random_video(batch, frames, crop, crop, seed=3)
    with torch.no_grad():
        ours = encoder(x)
        reference = hf_model.get_vision_features(x.permute(0, 2, 1, 3, 4))  # HF takes [B, T, C, H, W]
    assert ours.shape == reference.shape == (batch, (frames // 2) * (crop // 16) ** 2, hidden)
    assert (ours - reference).abs().max().item() < 1e-5


# ----------------------------------------------------------------------------------------------------------------
# Masking and time offset.


def test_keeping_every_token_equals_no_mask_exactly():
    encoder = _tiny()
    x = _random_video(2, 4, 32, 64)
    num_tokens = 2 * 2 * 4
    keep = torch.arange(num_tokens).expand(2, -1).clone()
    with torch.no_grad():
        assert torch.equal(encoder(x, keep=keep), encoder(x))


def test_keep_order_only_permutes_the_output_rows():
    encoder = _tiny()
    x = _random_video(1, 4, 32, 64)
    keep = torch.tensor([[0, 3, 5, 9, 14]])
    permutation = torch.tensor([3, 0, 4, 1, 2])
    with torch.no_grad():
        sorted_out = encoder(x, keep=keep)
        permuted_out = encoder(x, keep=keep[:, permutation])
    torch.testing.assert_close(permuted_out, sorted_out[:, permutation], rtol=0, atol=1e-6)


def test_masked_encoding_differs_from_gathering_the_unmasked_output():
    # Attention sees only the kept tokens (masked context encoding), it is not "encode then gather".
    encoder = _tiny()
    x = _random_video(1, 4, 32, 64)
    keep = torch.tensor([[1, 2, 6, 11]])
    with torch.no_grad():
        masked = encoder(x, keep=keep)
        gathered = encoder(x)[:, keep[0]]
    assert (masked - gathered).abs().max().item() > 1e-3


def test_time_offset_equals_naive_reference_with_shifted_temporal_positions_only():
    torch.manual_seed(0)
    encoder = _randomise_norms(VJEPA2Encoder(**NAIVE_CONFIGS["head64"])).eval()
    x = _random_video(1, 2, 32, 64)
    with torch.no_grad():
        shifted = encoder(x, time_offset=3)
        unshifted = encoder(x)
    reference = naive_encoder_forward(encoder, x, time_offset=3)
    assert (shifted.double() - reference).abs().max().item() < 2e-5
    # The released RoPE layout is not a true rotation, so a common temporal shift changes the features.
    assert (shifted - unshifted).abs().max().item() > 1e-4


def test_future_clip_with_time_offset_equals_its_tubelets_kept_inside_the_longer_clip():
    # Encoding the last tubelet on its own with time_offset=1 is the same as keeping exactly its tokens
    # in the two-tubelet clip: same pixels, same (t, h, w) positions.
    encoder = _tiny()
    x = _random_video(2, 4, 32, 64)
    tokens_per_tubelet = 2 * 4
    keep = torch.arange(tokens_per_tubelet, 2 * tokens_per_tubelet).expand(2, -1).clone()
    with torch.no_grad():
        inside = encoder(x, keep=keep)
        alone = encoder(x[:, :, 2:], time_offset=1)
    torch.testing.assert_close(alone, inside, rtol=0, atol=1e-5)


# ----------------------------------------------------------------------------------------------------------------
# Released sizes (meta device: no memory, no compute).


def test_vit_large_built_on_meta_device_has_303885312_parameters_and_metas_292_tensor_names():
    with torch.device("meta"):
        encoder = vit_large()
    assert sum(p.numel() for p in encoder.parameters()) == 303_885_312
    state = encoder.state_dict()
    assert len(state) == 292
    assert tuple(state["patch_embed.proj.weight"].shape) == (1024, 3, 2, 16, 16)
    assert tuple(state["blocks.23.attn.qkv.weight"].shape) == (3072, 1024)
    assert tuple(state["blocks.0.mlp.fc1.weight"].shape) == (4096, 1024)
    assert tuple(state["norm.bias"].shape) == (1024,)
    per_block = {
        "norm1.weight", "norm1.bias", "attn.qkv.weight", "attn.qkv.bias", "attn.proj.weight", "attn.proj.bias",
        "norm2.weight", "norm2.bias", "mlp.fc1.weight", "mlp.fc1.bias", "mlp.fc2.weight", "mlp.fc2.bias",
    }
    expected = {"patch_embed.proj.weight", "patch_embed.proj.bias", "norm.weight", "norm.bias"}
    expected |= {f"blocks.{i}.{name}" for i in range(24) for name in per_block}
    assert set(state) == expected


def test_four_frames_at_256x512_give_1024_tokens_per_camera_in_vit_large():
    with torch.device("meta"):
        encoder = vit_large()
        out = encoder(torch.empty(2, 3, 4, 256, 512))
    assert encoder.token_grid(4, 256, 512) == (2, 16, 32)
    assert tuple(out.shape) == (2, 1024, 1024)


def test_vit_giant_has_22_heads_of_64_and_mlp_6144_and_released_parameter_counts():
    with torch.device("meta"):
        giant = vit_giant()
        huge = vit_huge()
    assert giant.num_heads == 22 and giant.blocks[0].attn.num_heads == 22 and giant.head_dim == 64
    assert giant.blocks[0].mlp.fc1.out_features == 6144
    assert sum(p.numel() for p in giant.parameters()) == 1_012_173_952
    assert huge.head_dim == 80
    assert sum(p.numel() for p in huge.parameters()) == 631_648_000


# ----------------------------------------------------------------------------------------------------------------
# Precision, checkpointing, errors.


def test_bf16_autocast_runs_on_cpu_and_stays_within_bf16_tolerance_of_fp32():
    encoder = _tiny()
    x = _random_video(1, 4, 32, 64)
    with torch.no_grad():
        full = encoder(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            mixed = encoder(x)
    assert torch.isfinite(mixed).all()
    error = (mixed.float() - full).abs()
    assert error.max().item() < 0.1
    assert error.mean().item() < 0.02


def test_activation_checkpointing_gives_the_same_output_and_gradients():
    plain = _tiny().train()
    checkpointed = vit_tiny(activation_checkpointing=True).train()
    checkpointed.load_state_dict(plain.state_dict())
    x = _random_video(1, 4, 32, 32)
    keep = torch.tensor([[0, 2, 4, 5, 7]])
    out_plain = plain(x, keep=keep)
    out_checkpointed = checkpointed(x, keep=keep)
    torch.testing.assert_close(out_checkpointed, out_plain, rtol=0, atol=1e-6)
    out_plain.square().sum().backward()
    out_checkpointed.square().sum().backward()
    for (name, a), (_, b) in zip(plain.named_parameters(), checkpointed.named_parameters()):
        torch.testing.assert_close(b.grad, a.grad, rtol=1e-5, atol=1e-6, msg=name)


@pytest.mark.parametrize(
    "shape,match",
    [
        ((1, 3, 32, 32), r"\[B, 3, T, H, W\]"),
        ((1, 3, 3, 32, 32), "T=3"),
        ((1, 3, 2, 40, 32), "H=40"),
        ((1, 3, 2, 32, 24), "W=24"),
        ((1, 4, 2, 32, 32), r"\[B, 3, T, H, W\]"),
    ],
)
def test_bad_video_shapes_raise_errors_naming_the_dimension(shape, match):
    encoder = vit_tiny()
    with pytest.raises(ValueError, match=match):
        encoder(torch.zeros(shape))


def test_bad_keep_raises_errors_naming_keep():
    encoder = vit_tiny()
    x = torch.zeros(2, 3, 2, 32, 32)  # 4 tokens
    with pytest.raises(ValueError, match="keep: indices must lie in"):
        encoder(x, keep=torch.tensor([[0, 4], [1, 2]]))
    with pytest.raises(ValueError, match="keep: expected int64"):
        encoder(x, keep=torch.tensor([[0, 1], [1, 2]], dtype=torch.int32))
    with pytest.raises(ValueError, match="keep: expected int64"):
        encoder(x, keep=torch.tensor([[0, 1]]))
    with pytest.raises(TypeError, match="time_offset"):
        encoder(x, time_offset=1.0)
