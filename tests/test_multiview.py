"""MultiViewEncoder: pre-processing, per-camera shared-weight encoding, post-encoder embeddings, masks, errors."""

from __future__ import annotations

import copy

import pytest
import torch

from navsim_wajepa.model.encoder import vit_tiny
from navsim_wajepa.model.multiview import IMAGENET_MEAN, IMAGENET_STD, MultiViewEncoder

B, C, T, H, W = 2, 3, 4, 32, 64  # grid per camera: 2 x 2 x 4 = 16 tokens
GRID = (2, 2, 4)


def _wrapper(seed: int = 0, **kwargs) -> MultiViewEncoder:
    torch.manual_seed(seed)
    return MultiViewEncoder(vit_tiny(), num_cameras=C, **kwargs).eval()


def _uint8_clips(seed: int = 0, shape=(B, C, T, 3, H, W)) -> torch.Tensor:
    return torch.randint(0, 256, shape, dtype=torch.uint8, generator=torch.Generator().manual_seed(seed))


def _randomise_embeddings(wrapper: MultiViewEncoder) -> None:
    with torch.no_grad():
        wrapper.camera_embed.normal_()
        wrapper.time_embed.normal_()


def test_output_shapes_with_and_without_keep():
    wrapper = _wrapper()
    clips = _uint8_clips()
    keep = torch.randint(0, 16, (B, C, 5))
    with torch.no_grad():
        assert tuple(wrapper(clips).shape) == (B, C, *GRID, 64)
        assert tuple(wrapper(clips, keep=keep).shape) == (B, C, 5, 64)


def test_uint8_and_float_in_0_1_inputs_give_equal_tokens():
    wrapper = _wrapper()
    _randomise_embeddings(wrapper)
    clips = _uint8_clips()
    with torch.no_grad():
        assert torch.equal(wrapper(clips), wrapper(clips.float() / 255.0))


def test_each_camera_equals_the_backbone_on_that_camera_normalised_with_imagenet_statistics():
    wrapper = _wrapper()
    clips = _uint8_clips()
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1, 1)
    with torch.no_grad():
        tokens = wrapper(clips, add_embeddings=False)
        for camera in range(C):
            video = (clips[:, camera].permute(0, 2, 1, 3, 4).float() / 255.0 - mean) / std
            expected = wrapper.backbone(video).view(B, *GRID, -1)
            torch.testing.assert_close(tokens[:, camera], expected, rtol=0, atol=1e-5)


def test_changing_camera_0_pixels_leaves_camera_1_tokens_unchanged():
    wrapper = _wrapper()
    _randomise_embeddings(wrapper)
    clips = _uint8_clips()
    changed = clips.clone()
    changed[:, 0] = 255 - changed[:, 0]
    with torch.no_grad():
        before, after = wrapper(clips), wrapper(changed)
    torch.testing.assert_close(after[:, 1:], before[:, 1:], rtol=0, atol=1e-5)
    assert (after[:, 0] - before[:, 0]).abs().max().item() > 1e-2


def test_embeddings_are_zero_at_init_and_added_by_camera_and_absolute_tubelet_time():
    wrapper = _wrapper(max_time_tokens=6)
    clips = _uint8_clips()
    with torch.no_grad():
        raw = wrapper(clips, time_offset=2, add_embeddings=False)
        assert torch.equal(wrapper(clips, time_offset=2), raw)  # zero-initialised
        _randomise_embeddings(wrapper)
        embedded = wrapper(clips, time_offset=2)
    for camera in range(C):
        for t in range(GRID[0]):
            expected = raw[:, camera, t] + wrapper.camera_embed[camera] + wrapper.time_embed[2 + t]
            torch.testing.assert_close(embedded[:, camera, t], expected, rtol=0, atol=1e-6)


def test_keep_per_camera_equals_the_backbone_masked_per_camera_plus_embeddings():
    wrapper = _wrapper()
    _randomise_embeddings(wrapper)
    clips = _uint8_clips()
    generator = torch.Generator().manual_seed(1)
    keep = torch.stack([torch.stack([torch.randperm(16, generator=generator)[:6] for _ in range(C)]) for _ in range(B)])
    with torch.no_grad():
        tokens = wrapper(clips, keep=keep, time_offset=1)
        for camera in range(C):
            video = wrapper.normalise(clips[:, camera].transpose(1, 2))
            raw = wrapper.backbone(video, keep=keep[:, camera], time_offset=1)
            time_index = 1 + keep[:, camera] // (GRID[1] * GRID[2])
            expected = raw + wrapper.camera_embed[camera] + wrapper.time_embed[time_index]
            torch.testing.assert_close(tokens[:, camera], expected, rtol=0, atol=1e-5)


def test_time_offset_reaches_the_backbone_rope():
    wrapper = _wrapper()
    with torch.no_grad():
        for block in wrapper.backbone.blocks:  # sharper attention so positions matter
            block.attn.qkv.weight[:128].mul_(8.0)
        clips = _uint8_clips()
        shifted = wrapper(clips, time_offset=1, add_embeddings=False)
        video = wrapper.normalise(clips[:, 2].transpose(1, 2))
        torch.testing.assert_close(
            shifted[:, 2], wrapper.backbone(video, time_offset=1).view(B, *GRID, -1), rtol=0, atol=1e-5
        )
        assert (shifted - wrapper(clips, add_embeddings=False)).abs().max().item() > 1e-4


def test_backbone_override_runs_another_copy_through_the_same_preprocessing():
    wrapper = _wrapper()
    target = copy.deepcopy(wrapper.backbone)
    with torch.no_grad():
        for param in target.parameters():
            param.add_(0.05 * torch.randn_like(param))
        clips = _uint8_clips()
        with_override = wrapper(clips, backbone=target, add_embeddings=False)
        expected = target(wrapper.normalise(clips.transpose(2, 3).reshape(B * C, 3, T, H, W)))
    torch.testing.assert_close(with_override, expected.view(B, C, *GRID, -1), rtol=0, atol=1e-6)
    assert (with_override - wrapper(clips, add_embeddings=False)).abs().max().item() > 1e-3


def test_embeddings_get_gradients_and_are_the_only_new_parameters():
    wrapper = _wrapper().train()
    names = {name for name, _ in wrapper.named_parameters() if not name.startswith("backbone.")}
    assert names == {"camera_embed", "time_embed"}
    assert "mean" not in wrapper.state_dict()  # normalisation constants are not weights
    wrapper(_uint8_clips()).sum().backward()
    assert wrapper.camera_embed.grad.abs().sum() > 0
    assert wrapper.time_embed.grad[:2].abs().sum() > 0 and wrapper.time_embed.grad[2:].abs().sum() == 0


@pytest.mark.parametrize(
    "shape,match",
    [
        ((B, C, 3, H, W), r"\[B, C, T, 3, H, W\]"),
        ((B, C, 3, 3, H, W), "T=3"),
        ((B, C, T, 3, 40, W), "H=40"),
        ((B, C, T, 3, H, 24), "W=24"),
        ((B, C + 1, T, 3, H, W), "expected 3 cameras"),
        ((B, C, T, 4, H, W), "colour channels"),
    ],
)
def test_bad_clip_shapes_raise_clear_errors(shape, match):
    wrapper = _wrapper()
    with pytest.raises(ValueError, match=match):
        wrapper(torch.zeros(shape, dtype=torch.uint8))


def test_bad_keep_time_offset_and_dtype_raise_clear_errors():
    wrapper = _wrapper(max_time_tokens=4)
    clips = _uint8_clips()
    with pytest.raises(ValueError, match="keep: expected int64"):
        wrapper(clips, keep=torch.zeros(B, 5, dtype=torch.int64))
    with pytest.raises(ValueError, match="max_time_tokens=4"):
        wrapper(clips, time_offset=3)
    with pytest.raises(TypeError, match="uint8 or float"):
        wrapper(clips.to(torch.int32))
    wrapper(clips, time_offset=3, add_embeddings=False)  # no embedding lookup, no limit
