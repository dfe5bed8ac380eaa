from __future__ import annotations

import pytest
import torch

from navsim_wajepa.model.masking import (
    MaskBlockGroup,
    MaskingConfig,
    fill_and_scatter,
    masked_mse,
    sample_future_masks,
)

GRID = (4, 16, 32)  # paper defaults: T'f = 4, H' = 16, W' = 32
N_F = 4 * 16 * 32


def test_full_mask_hides_every_future_token_and_no_history_token():
    masks = sample_future_masks(3, 4, GRID, MaskingConfig(strategy="full"), generator=torch.Generator().manual_seed(0))
    # The masks cover the future grid only (C x N_f per sample): history tokens have no mask entry.
    assert masks.target.shape == (3, 4, N_F)
    assert bool(masks.target.all())
    assert masks.patch_rows.numel() == 0 and masks.keep.shape == (0, 4, 0)
    assert bool(masks.is_full.all())
    mask_token = torch.randn(8)
    cond = fill_and_scatter(mask_token, None, masks)
    assert cond.shape == (3, 4 * N_F, 8)
    assert bool((cond == mask_token).all())


def test_patch_mask_hides_the_configured_fraction_within_tolerance_with_equal_sorted_keep():
    cfg = MaskingConfig(strategy="patch", patch_mask_ratio=0.7, ratio_tolerance=0.1)
    masks = sample_future_masks(6, 4, GRID, cfg, generator=torch.Generator().manual_seed(1))
    ratio = masks.target.float().mean(-1)  # [B, C]
    assert bool((ratio >= 0.6 - 1e-6).all()) and bool((ratio <= 0.8 + 1e-6).all()), ratio
    assert masks.patch_rows.tolist() == list(range(6))
    bp, c, k = masks.keep.shape
    assert (bp, c) == (6, 4) and k == int((~masks.target[0, 0]).sum())
    assert bool((masks.keep[..., 1:] > masks.keep[..., :-1]).all())  # sorted, no duplicates
    # target is False exactly at the kept indices.
    rebuilt = torch.ones_like(masks.target)
    rebuilt.scatter_(-1, masks.keep, False)
    assert torch.equal(rebuilt, masks.target)


def test_patch_blocks_span_the_whole_future_time_before_equal_k_trimming():
    # One sample, one camera: no trimming, so the mask is exactly the block union (tubes in time).
    masks = sample_future_masks(1, 1, GRID, MaskingConfig(strategy="patch"), generator=torch.Generator().manual_seed(2))
    grid_mask = masks.target.view(*GRID)
    assert bool((grid_mask == grid_mask[:1]).all())
    assert 0 < int((~grid_mask[0]).sum()) < 16 * 32


def test_hybrid_masking_chooses_full_mask_per_sample_with_the_configured_probability():
    cfg = MaskingConfig(strategy="hybrid", full_probability=0.3,
                        block_groups=(MaskBlockGroup(num_blocks=2, spatial_scale=(0.4, 0.4)),),
                        patch_mask_ratio=0.5, ratio_tolerance=0.3)
    masks = sample_future_masks(400, 2, (2, 4, 8), cfg, generator=torch.Generator().manual_seed(3))
    full = masks.is_full
    assert abs(float(full.float().mean()) - 0.3) < 0.07  # ~3 sigma of a binomial(400, 0.3)
    assert torch.equal(torch.nonzero(~full).squeeze(1), masks.patch_rows)
    # Patch rows always keep some future tokens visible and mask some.
    patch_target = masks.target[masks.patch_rows]
    assert bool((~patch_target).any(-1).all()) and bool(patch_target.any(-1).all())
    again = sample_future_masks(400, 2, (2, 4, 8), cfg, generator=torch.Generator().manual_seed(3))
    assert torch.equal(again.target, masks.target)


def test_fill_and_scatter_puts_visible_tokens_back_at_their_positions():
    cfg = MaskingConfig(strategy="hybrid", full_probability=0.5)
    gen = torch.Generator().manual_seed(4)
    masks = sample_future_masks(5, 2, (2, 4, 8), cfg, generator=gen)
    while not 0 < masks.patch_rows.numel() < 5:  # want both Full and Patch rows in the batch
        masks = sample_future_masks(5, 2, (2, 4, 8), cfg, generator=gen)
    bp, c, k = masks.keep.shape
    d = 6
    mask_token = torch.randn(d, requires_grad=True)
    visible = torch.randn(bp, c, k, d, requires_grad=True)
    cond = fill_and_scatter(mask_token, visible, masks).view(5, c, -1, d)
    for i, row in enumerate(masks.patch_rows.tolist()):
        for cam in range(c):
            torch.testing.assert_close(cond[row, cam, masks.keep[i, cam]], visible[i, cam])
    assert bool((cond[masks.target] == mask_token).all())
    assert int((cond == mask_token).all(-1).sum()) == int(masks.target.sum())
    # [Bp, C*K, D] input is accepted too and gives the same sequence.
    torch.testing.assert_close(fill_and_scatter(mask_token, visible.flatten(1, 2), masks).view(5, c, -1, d), cond)
    # Gradients: each visible token gets the gradient of its slot; the mask token of the rest.
    (cond * 2.0).sum().backward()
    torch.testing.assert_close(visible.grad, torch.full_like(visible, 2.0))
    torch.testing.assert_close(mask_token.grad, torch.full((d,), 2.0 * float(masks.target.sum())))
    with pytest.raises(ValueError, match="visible"):
        fill_and_scatter(mask_token, None, masks)


def test_masked_mse_is_the_mean_over_masked_tokens_and_channels_and_ignores_unmasked_tokens():
    gen = torch.Generator().manual_seed(6)
    pred = torch.randn(2, 10, 4, generator=gen, requires_grad=True)
    target = torch.randn(2, 10, 4, generator=gen)
    mask = torch.rand(2, 10, generator=gen) < 0.5
    mask[0, 0], mask[1, 0] = True, False
    loss = masked_mse(pred, target, mask)
    expected = ((pred - target) ** 2)[mask].mean()
    torch.testing.assert_close(loss, expected)
    # Changing unmasked predictions leaves the loss unchanged; their gradient is exactly zero.
    moved = pred.detach().clone()
    moved[~mask] += 100.0
    torch.testing.assert_close(masked_mse(moved, target, mask), loss.detach())
    loss.backward()
    assert bool((pred.grad[~mask] == 0).all()) and bool((pred.grad[mask] != 0).any())
    # [B, C, N_f, D] with [B, C, N_f] masks is the same loss.
    torch.testing.assert_close(masked_mse(pred.view(2, 2, 5, 4), target.view(2, 2, 5, 4), mask.view(2, 2, 5)), loss)
    zero = masked_mse(pred, target, torch.zeros_like(mask))
    assert float(zero.detach()) == 0.0 and zero.requires_grad


def test_masking_config_rejects_bad_values():
    with pytest.raises(ValueError, match="strategy"):
        MaskingConfig(strategy="tube")
    with pytest.raises(ValueError, match="patch_mask_ratio"):
        MaskingConfig(patch_mask_ratio=0.95, ratio_tolerance=0.1)
    with pytest.raises(ValueError, match="spatial_scale"):
        MaskBlockGroup(num_blocks=2, spatial_scale=(0.0, 0.5))
    cfg = MaskingConfig(block_groups=[{"num_blocks": 4, "spatial_scale": [0.2, 0.3]}])  # yaml style
    assert cfg.block_groups[0] == MaskBlockGroup(num_blocks=4, spatial_scale=(0.2, 0.3))
