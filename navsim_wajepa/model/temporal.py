"""Temporal representation metrics of predicted future scene tokens (paper appendix
"Temporal Representation Metrics").

Both metrics compare predicted future latents z_hat with the EMA-target latents z in the
projected scene-token space, at the K locations where the *target* changes most:

- directional similarity collapse gap Delta_dir = C(z_hat) - C(z) (lower is better), where
  C is the mean cosine similarity over ordered pairs of distinct future steps;
- change-magnitude ratio R_Delta = D(z_hat) / max(D(z), eps) (closer to 1 is better), where
  D is the mean adjacent-step L2 change.

Sums run over instances i, selected locations r in A_i and step pairs, and are divided by
the number of valid terms (global averaging, not a mean of per-instance means). A term is
valid when its instance is valid (optional ``instance_mask``) and its value is finite.

Inputs are ``[B, C, T', H', W', D]`` (cameras, future token steps, token grid, width) or
``[B, T', S, D]`` with S = C * H' * W' camera-spatial locations; a location is one (c, h, w).
Paper setting: F = T' = 4 future token steps (8 frames, tubelet 2), K = 64, eps = 1e-6.
Functions return 0-dim float tensors (call ``.item()`` to log them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Optional, Union

import numpy as np
import torch

EPS = 1e-6
PAPER_TOP_K = 64


def as_step_location_tokens(latents: Any) -> torch.Tensor:
    """[B, C, T', H', W', D] -> [B, T', C*H'*W', D]; [B, T', S, D] is returned unchanged.

    Locations are flattened in (camera, row, column) order.
    """
    tensor = torch.as_tensor(latents)
    if not torch.is_floating_point(tensor):
        tensor = tensor.double()
    elif tensor.dtype in (torch.float16, torch.bfloat16):
        tensor = tensor.float()  # norms and cosines of bf16 activations are too coarse to compare
    if tensor.ndim == 6:
        b, c, t, h, w, d = tensor.shape
        return tensor.permute(0, 2, 1, 3, 4, 5).reshape(b, t, c * h * w, d)
    if tensor.ndim == 4:
        return tensor
    raise ValueError(
        f"latents: expected [B, C, T', H', W', D] or [B, T', S, D], got shape {tuple(tensor.shape)}"
    )


def resolve_top_k(top_k: Union[int, float], num_locations: int) -> int:
    """K as a count (int, capped at the number of locations) or a fraction of them (float in (0, 1])."""
    if isinstance(top_k, bool):
        raise ValueError(f"top_k: expected an int count or a float fraction, got {top_k!r}")
    if isinstance(top_k, float):
        if not 0.0 < top_k <= 1.0:
            raise ValueError(f"top_k: a fraction must be in (0, 1], got {top_k}")
        return max(1, int(round(top_k * num_locations)))
    if int(top_k) < 1:
        raise ValueError(f"top_k: a count must be >= 1, got {top_k}")
    return min(int(top_k), num_locations)


def target_change_scores(target: Any) -> torch.Tensor:
    """Eq. (dynamic-token-selection), first line: s_{i,r} = 1/(F-1) sum_t ||z_{i,r,t+1} - z_{i,r,t}||_2.

    [B, T', S, D] (or 6-D) -> [B, S].
    """
    z = as_step_location_tokens(target)
    if z.shape[1] < 2:
        raise ValueError(f"target: need at least 2 future token steps to measure change, got {z.shape[1]}")
    return torch.linalg.vector_norm(z[:, 1:] - z[:, :-1], dim=-1).mean(dim=1)


def dynamic_token_selection(target: Any, top_k: Union[int, float] = PAPER_TOP_K) -> torch.Tensor:
    """Eq. (dynamic-token-selection): A_i = TopK_r s_{i,r}, chosen independently per instance i.

    Returns the selected location indices, LongTensor [B, K].
    """
    scores = target_change_scores(target)
    k = resolve_top_k(top_k, scores.shape[1])
    return torch.topk(scores, k, dim=1).indices


def gather_locations(latents: Any, locations: torch.Tensor) -> torch.Tensor:
    """[B, T', S, D] (or 6-D) and indices [B, K] -> [B, T', K, D]."""
    z = as_step_location_tokens(latents)
    index = locations[:, None, :, None].expand(z.shape[0], z.shape[1], locations.shape[1], z.shape[3])
    return torch.gather(z, 2, index)


def _instance_weights(instance_mask: Optional[Any], batch: int, device: torch.device) -> torch.Tensor:
    if instance_mask is None:
        return torch.ones(batch, dtype=torch.bool, device=device)
    mask = torch.as_tensor(instance_mask, device=device).bool().reshape(-1)
    if mask.shape[0] != batch:
        raise ValueError(f"instance_mask: expected {batch} entries, got {mask.shape[0]}")
    return mask


def _global_mean(terms: torch.Tensor, instance_valid: torch.Tensor) -> torch.Tensor:
    """Sum of the valid terms / number of valid terms; NaN when there are none."""
    valid = torch.isfinite(terms) & instance_valid.reshape(-1, *([1] * (terms.ndim - 1)))
    count = valid.sum()
    if count == 0:
        return torch.tensor(float("nan"), dtype=terms.dtype, device=terms.device)
    return torch.where(valid, terms, torch.zeros_like(terms)).sum() / count


def mean_pairwise_cosine(
    selected: torch.Tensor, instance_mask: Optional[Any] = None, eps: float = EPS
) -> torch.Tensor:
    """C(q) of Eq. (directional-similarity-collapse-gap):
    1/N_cos sum_i sum_{r in A_i} sum_{t != u} cos(q_{i,r,t}, q_{i,r,u}),
    cos(a, b) = a.b / (max(||a||, eps) max(||b||, eps)).

    ``selected`` is [B, T', K, D] (already restricted to A_i).
    """
    steps = selected.shape[1]
    unit = selected / torch.linalg.vector_norm(selected, dim=-1, keepdim=True).clamp_min(eps)
    cosines = torch.einsum("btkd,bukd->bktu", unit, unit)  # [B, K, T', T']
    distinct = ~torch.eye(steps, dtype=torch.bool, device=selected.device)
    terms = cosines[..., distinct]  # [B, K, T'(T'-1)] ordered pairs t != u
    return _global_mean(terms, _instance_weights(instance_mask, selected.shape[0], selected.device))


def mean_adjacent_change(selected: torch.Tensor, instance_mask: Optional[Any] = None) -> torch.Tensor:
    """D(q) of Eq. (change-magnitude-collapse): 1/N_Delta sum_i sum_{r in A_i} sum_t ||q_{t+1} - q_t||_2.

    ``selected`` is [B, T', K, D] (already restricted to A_i).
    """
    terms = torch.linalg.vector_norm(selected[:, 1:] - selected[:, :-1], dim=-1)  # [B, T'-1, K]
    return _global_mean(terms, _instance_weights(instance_mask, selected.shape[0], selected.device))


def _selected_pair(pred: Any, target: Any, top_k: Union[int, float]):
    z_hat, z = as_step_location_tokens(pred), as_step_location_tokens(target)
    if z_hat.shape != z.shape:
        raise ValueError(f"pred {tuple(z_hat.shape)} and target {tuple(z.shape)} must have the same shape")
    z_hat = z_hat.to(z.dtype)
    locations = dynamic_token_selection(z, top_k)  # the target's A_i, shared by both
    return gather_locations(z_hat, locations), gather_locations(z, locations)


def directional_similarity_collapse_gap(
    pred: Any,
    target: Any,
    top_k: Union[int, float] = PAPER_TOP_K,
    eps: float = EPS,
    instance_mask: Optional[Any] = None,
) -> torch.Tensor:
    """Eq. (directional-similarity-collapse-gap): Delta_dir = C(z_hat) - C(z), on the target's A_i."""
    pred_selected, target_selected = _selected_pair(pred, target, top_k)
    return mean_pairwise_cosine(pred_selected, instance_mask, eps) - mean_pairwise_cosine(
        target_selected, instance_mask, eps
    )


def change_magnitude_ratio(
    pred: Any,
    target: Any,
    top_k: Union[int, float] = PAPER_TOP_K,
    eps: float = EPS,
    instance_mask: Optional[Any] = None,
) -> torch.Tensor:
    """Eq. (change-magnitude-collapse): R_Delta = D(z_hat) / max(D(z), eps), on the target's A_i."""
    pred_selected, target_selected = _selected_pair(pred, target, top_k)
    return mean_adjacent_change(pred_selected, instance_mask) / mean_adjacent_change(
        target_selected, instance_mask
    ).clamp_min(eps)


def temporal_metrics(
    pred: Any,
    target: Any,
    top_k: Union[int, float] = PAPER_TOP_K,
    eps: float = EPS,
    instance_mask: Optional[Any] = None,
) -> Dict[str, torch.Tensor]:
    """Both metrics and their parts from one target selection (for logging)."""
    pred_selected, target_selected = _selected_pair(pred, target, top_k)
    c_pred = mean_pairwise_cosine(pred_selected, instance_mask, eps)
    c_target = mean_pairwise_cosine(target_selected, instance_mask, eps)
    d_pred = mean_adjacent_change(pred_selected, instance_mask)
    d_target = mean_adjacent_change(target_selected, instance_mask)
    return {
        "delta_dir": c_pred - c_target,
        "r_delta": d_pred / d_target.clamp_min(eps),
        "cos_pred": c_pred,
        "cos_target": c_target,
        "change_pred": d_pred,
        "change_target": d_target,
    }


# --------------------------------------------------------------------------------------
# Target-referenced PCA (the paper's PCA visualisation of predicted vs target tokens)
# --------------------------------------------------------------------------------------


@dataclass
class PCAProjection:
    """Both latents projected on the target's principal axes.

    pred / target: the input shapes with D replaced by n_components (raw coordinates).
    pred_rgb / target_rgb: the same scaled by the *target's* per-component min/max to [0, 1]
    and clipped, so that equal colours mean equal coordinates in both (imshow-ready for
    6-D inputs: [B, C, T', H', W', 3]).
    """

    pred: np.ndarray
    target: np.ndarray
    pred_rgb: np.ndarray
    target_rgb: np.ndarray
    components: np.ndarray  # [n_components, D], orthonormal rows
    mean: np.ndarray  # [D], the target mean
    explained_variance_ratio: np.ndarray  # [n_components], of the target


def target_referenced_pca(pred: Any, target: Any, n_components: int = 3) -> PCAProjection:
    """Fit PCA on the target latents (all tokens pooled), apply the same map to both.

    Each axis's sign is fixed so that its largest-magnitude loading is positive, so
    figures do not flip between runs.
    """
    pred_array = np.asarray(torch.as_tensor(pred).detach().cpu().double())
    target_array = np.asarray(torch.as_tensor(target).detach().cpu().double())
    if pred_array.shape != target_array.shape:
        raise ValueError(f"pred {pred_array.shape} and target {target_array.shape} must have the same shape")
    width = target_array.shape[-1]
    flat_target = target_array.reshape(-1, width)
    if not 1 <= n_components <= min(width, flat_target.shape[0]):
        raise ValueError(
            f"n_components: expected 1..{min(width, flat_target.shape[0])} for {flat_target.shape[0]} tokens of width "
            f"{width}, got {n_components}"
        )
    mean = flat_target.mean(axis=0)
    _, singular_values, axes = np.linalg.svd(flat_target - mean, full_matrices=False)
    components = axes[:n_components]
    strongest = np.argmax(np.abs(components), axis=1)
    components = components * np.sign(components[np.arange(n_components), strongest])[:, None]
    variance = singular_values**2
    total = variance.sum()
    explained = variance[:n_components] / total if total > 0 else np.zeros(n_components)

    def project(array: np.ndarray) -> np.ndarray:
        coordinates = (array.reshape(-1, width) - mean) @ components.T
        return coordinates.reshape(*array.shape[:-1], n_components)

    target_coordinates, pred_coordinates = project(target_array), project(pred_array)
    low = target_coordinates.reshape(-1, n_components).min(axis=0)
    span = np.maximum(target_coordinates.reshape(-1, n_components).max(axis=0) - low, EPS)
    return PCAProjection(
        pred=pred_coordinates,
        target=target_coordinates,
        pred_rgb=np.clip((pred_coordinates - low) / span, 0.0, 1.0),
        target_rgb=np.clip((target_coordinates - low) / span, 0.0, 1.0),
        components=components,
        mean=mean,
        explained_variance_ratio=explained,
    )
