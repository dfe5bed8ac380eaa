from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from navsim_wajepa.model.temporal import (
    as_step_location_tokens,
    change_magnitude_ratio,
    directional_similarity_collapse_gap,
    dynamic_token_selection,
    mean_pairwise_cosine,
    resolve_top_k,
    target_change_scores,
    target_referenced_pca,
    temporal_metrics,
)

SQRT2 = math.sqrt(2.0)


def hand_built():
    """B=1, F=3 future steps, S=2 locations, D=2.

    target location 0 is static:   (1,0), (1,0), (1,0)
    target location 1 turns:       (1,0), (0,1), (-1,0)
    pred   location 0 is wild (never selected when K=1): (5,5), (-7,2), (0,9)
    pred   location 1:             (1,0), (1,1), (0,1)
    """
    target = torch.tensor([[[[1.0, 0.0], [1.0, 0.0]], [[1.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [-1.0, 0.0]]]])
    pred = torch.tensor([[[[5.0, 5.0], [1.0, 0.0]], [[-7.0, 2.0], [1.0, 1.0]], [[0.0, 9.0], [0.0, 1.0]]]])
    return pred.double(), target.double()  # [B=1, T'=3, S=2, D=2]


def test_dynamic_selection_scores_by_mean_adjacent_target_change():
    _, target = hand_built()
    # s_0 = (0 + 0) / 2 = 0; s_1 = (||(-1, 1)|| + ||(-1, -1)||) / 2 = (sqrt2 + sqrt2) / 2 = sqrt2
    assert target_change_scores(target)[0].tolist() == pytest.approx([0.0, SQRT2])
    assert dynamic_token_selection(target, top_k=1).tolist() == [[1]]


def test_hand_computed_directional_gap_and_change_ratio_with_k_1():
    pred, target = hand_built()
    # target at location 1, cosines: cos(z0,z1)=0, cos(z0,z2)=-1, cos(z1,z2)=0;
    # ordered pairs t != u count each twice: sum = 2 * (0 - 1 + 0) = -2 over N_cos = 6 -> C(z) = -1/3
    # pred at location 1: cos((1,0),(1,1)) = 1/sqrt2, cos((1,0),(0,1)) = 0, cos((1,1),(0,1)) = 1/sqrt2;
    # sum = 2 * (2/sqrt2) = 2 sqrt2 over 6 -> C(z_hat) = sqrt2 / 3
    c_target, c_pred = -1.0 / 3.0, SQRT2 / 3.0
    assert directional_similarity_collapse_gap(pred, target, top_k=1).item() == pytest.approx(c_pred - c_target)
    # D(z) = (sqrt2 + sqrt2) / 2 = sqrt2; D(z_hat) = (||(0,1)|| + ||(-1,0)||) / 2 = 1 -> R = 1 / sqrt2
    assert change_magnitude_ratio(pred, target, top_k=1).item() == pytest.approx(1.0 / SQRT2)
    parts = temporal_metrics(pred, target, top_k=1)
    assert parts["cos_target"].item() == pytest.approx(c_target)
    assert parts["cos_pred"].item() == pytest.approx(c_pred)
    assert parts["change_target"].item() == pytest.approx(SQRT2)
    assert parts["change_pred"].item() == pytest.approx(1.0)


def test_averaging_is_global_over_all_valid_terms_not_per_location():
    pred, target = hand_built()
    # K=2 selects both locations. Target location 0: all six ordered cosines are 1 (sum 6);
    # with location 1's sum of -2: C(z) = (6 - 2) / 12 = 1/3.
    # Pred location 0: cos((5,5),(-7,2)) = (-35+10)/(sqrt50 sqrt53), cos((5,5),(0,9)) = 45/(sqrt50*9),
    # cos((-7,2),(0,9)) = 18/(sqrt53*9).
    a = -25.0 / (math.sqrt(50) * math.sqrt(53))
    b = 45.0 / (math.sqrt(50) * 9.0)
    c = 18.0 / (math.sqrt(53) * 9.0)
    c_pred = (2 * (a + b + c) + 2 * SQRT2) / 12.0
    assert directional_similarity_collapse_gap(pred, target, top_k=2).item() == pytest.approx(c_pred - 1.0 / 3.0)
    # D: target terms 0, 0, sqrt2, sqrt2 -> sqrt2 / 2; pred terms ||(-12,-3)||, ||(7,7)||, 1, 1
    d_pred = (math.sqrt(153) + math.sqrt(98) + 2.0) / 4.0
    assert change_magnitude_ratio(pred, target, top_k=2).item() == pytest.approx(d_pred / (SQRT2 / 2.0))


def test_selection_is_per_instance_and_the_instance_mask_drops_whole_instances():
    pred, target = hand_built()
    swapped_target, swapped_pred = target.flip(2), pred.flip(2)  # the dynamic location is now index 0
    pred2, target2 = torch.cat([pred, swapped_pred]), torch.cat([target, swapped_target])
    assert dynamic_token_selection(target2, top_k=1).tolist() == [[1], [0]]
    # both instances hold the same selected sequences, so the global value equals the single one
    single = directional_similarity_collapse_gap(pred, target, top_k=1).item()
    assert directional_similarity_collapse_gap(pred2, target2, top_k=1).item() == pytest.approx(single)
    garbage_target = torch.randn(1, 3, 2, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    garbage_pred = torch.randn(1, 3, 2, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    mixed_pred, mixed_target = torch.cat([pred, garbage_pred]), torch.cat([target, garbage_target])
    masked = directional_similarity_collapse_gap(mixed_pred, mixed_target, top_k=1, instance_mask=[True, False])
    assert masked.item() == pytest.approx(single)
    ratio = change_magnitude_ratio(mixed_pred, mixed_target, top_k=1, instance_mask=torch.tensor([1, 0]))
    assert ratio.item() == pytest.approx(1.0 / SQRT2)


def test_prediction_equal_to_target_gives_zero_gap_and_unit_ratio():
    target = torch.randn(2, 3, 4, 2, 3, 8, generator=torch.Generator().manual_seed(0))  # [B, C, T', H', W', D]
    assert directional_similarity_collapse_gap(target.clone(), target).item() == pytest.approx(0.0, abs=1e-6)
    assert change_magnitude_ratio(target.clone(), target).item() == pytest.approx(1.0, abs=1e-6)


def test_scaling_the_prediction_keeps_directions_and_scales_the_change():
    target = torch.randn(2, 4, 10, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    assert directional_similarity_collapse_gap(2.5 * target, target, top_k=4).item() == pytest.approx(0.0, abs=1e-12)
    assert change_magnitude_ratio(2.5 * target, target, top_k=4).item() == pytest.approx(2.5)
    # a constant-in-time prediction has no change and maximal similarity
    frozen = target[:, :1].expand_as(target)
    assert change_magnitude_ratio(frozen, target, top_k=4).item() == pytest.approx(0.0)
    gap = directional_similarity_collapse_gap(frozen, target, top_k=4).item()
    cos_target = temporal_metrics(frozen, target, top_k=4)["cos_target"].item()
    assert gap == pytest.approx(1.0 - cos_target)


def test_six_dim_layout_equals_flattened_camera_spatial_locations():
    latents = torch.randn(2, 3, 4, 2, 5, 7, generator=torch.Generator().manual_seed(1))  # B C T H W D
    flat = as_step_location_tokens(latents)
    assert flat.shape == (2, 4, 3 * 2 * 5, 7)
    # location index r = (c * H + h) * W + w
    assert torch.equal(flat[1, 2, (2 * 2 + 1) * 5 + 3], latents[1, 2, 2, 1, 3])
    pred = latents + 0.3 * torch.randn(latents.shape, generator=torch.Generator().manual_seed(2))
    six = temporal_metrics(pred, latents, top_k=5)
    four = temporal_metrics(as_step_location_tokens(pred), flat, top_k=5)
    for name in six:
        assert six[name].item() == pytest.approx(four[name].item())
    with pytest.raises(ValueError, match=r"\[B, C, T', H', W', D\]"):
        as_step_location_tokens(torch.zeros(2, 3, 4))


def test_epsilon_guards_zero_vectors_and_a_static_target():
    zeros = torch.zeros(1, 3, 1, 2, dtype=torch.float64)
    # cos(0, 0) = 0 / (eps * eps) = 0: no NaN
    assert mean_pairwise_cosine(zeros).item() == 0.0
    moving = torch.tensor([[[[0.0, 0.0]], [[1.0, 0.0]], [[2.0, 0.0]]]], dtype=torch.float64)
    # target never changes: D(z) = 0, so R = D(z_hat) / eps = 1 / 1e-6
    assert change_magnitude_ratio(moving, zeros, top_k=1).item() == pytest.approx(1e6)


def test_top_k_count_fraction_and_paper_default():
    assert resolve_top_k(64, 4 * 16 * 32) == 64
    assert resolve_top_k(64, 10) == 10  # fewer locations than K: all of them
    assert resolve_top_k(0.25, 10) == 2  # round(2.5) = 2 (banker's rounding of Python)
    assert resolve_top_k(0.01, 10) == 1
    for bad in (0, -1, 0.0, 1.5, True):
        with pytest.raises(ValueError, match="top_k"):
            resolve_top_k(bad, 10)
    target = torch.randn(1, 4, 200, 3, generator=torch.Generator().manual_seed(0))
    assert dynamic_token_selection(target).shape == (1, 64)
    scores = target_change_scores(target)[0]
    chosen = set(dynamic_token_selection(target)[0].tolist())
    assert scores[list(chosen)].min() >= scores[[r for r in range(200) if r not in chosen]].max()


def test_target_referenced_pca_uses_the_targets_axes_for_both():
    rng = np.random.default_rng(0)
    # target varies along e0 (std 3), e1 (std 2), e2 (std 1) of a 5-D space, around mean m
    mean = np.array([1.0, -2.0, 0.5, 4.0, 0.0])
    coordinates = rng.normal(size=(2, 4, 6, 3)) * np.array([3.0, 2.0, 1.0])
    target = np.concatenate([coordinates, np.zeros((2, 4, 6, 2))], axis=-1) + mean
    shift = np.array([0.0, 0.0, 0.0, 0.0, 7.0])  # orthogonal to the target's axes
    pred = target + 0.5 * np.eye(5)[0] + shift
    result = target_referenced_pca(pred, target)
    assert result.target.shape == (2, 4, 6, 3) and result.pred_rgb.shape == (2, 4, 6, 3)
    assert result.components @ result.components.T == pytest.approx(np.eye(3), abs=1e-10)
    assert result.components[:, 3:] == pytest.approx(np.zeros((3, 2)), abs=1e-10)  # axes span e0, e1, e2
    # the target lies in that 3-D subspace, so its 3 coordinates reconstruct it exactly
    assert result.target @ result.components + result.mean == pytest.approx(target, abs=1e-9)
    assert result.explained_variance_ratio.sum() == pytest.approx(1.0)
    # the pred is projected with the target's mean and axes: the +0.5 e0 offset moves every token by
    # components @ (0.5 e0); the shift along e4 (not a target axis) is invisible
    expected_offset = np.broadcast_to(0.5 * result.components[:, 0], result.pred.shape)
    assert result.pred - result.target == pytest.approx(expected_offset, abs=1e-9)
    assert result.target_rgb.min() == pytest.approx(0.0) and result.target_rgb.max() == pytest.approx(1.0)
    same = target_referenced_pca(torch.from_numpy(target), torch.from_numpy(target))
    assert np.array_equal(same.pred, same.target)
    assert np.all(same.components[np.arange(3), np.argmax(np.abs(same.components), axis=1)] > 0)
    with pytest.raises(ValueError, match="same shape"):
        target_referenced_pca(pred[:1], target)
