"""Stage-1 hybrid future masking (Full-mask and Patch-mask), the fill-and-scatter Phi, and the
masked latent loss.

Only the **future** token grid is ever masked: the masks below cover the per-camera future grid
``(T'f, H', W')`` and nothing else, so history (context) tokens are always visible.

Token layout: per camera, future tokens are flattened in (t', h', w') row-major order
(``N_f = T'f * H' * W'``); across cameras the full future sequence is (camera, t', h', w'), i.e.
``[B, C * N_f, D]``.

- **Full-mask** rows: every future token is a prediction target; no future patch reaches the
  online encoder and Z_cond is all mask tokens.
- **Patch-mask** rows: V-JEPA-style multi-block masks per camera. A row draws one block group
  (V-JEPA 2's two generators: 8 blocks of spatial scale 0.15, or 2 blocks of scale 0.7; aspect
  ratio U[0.75, 1.5]; each block spans the whole future time, temporal scale 1.0), the union of
  its blocks is the target, the complement is visible. Placements are redrawn until the masked
  fraction lies in ``patch_mask_ratio +- ratio_tolerance`` (a rare fallback tops up or trims with
  random tokens). Every Patch row keeps the same number K of visible tokens per camera so the
  visible tokens batch through the encoder: as in V-JEPA, K is the minimum over the batch, but
  the tokens dropped to reach it are chosen at random (V-JEPA drops the last indices, which
  would bias visibility towards early time steps), and ``target`` marks them as masked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

MASK_STRATEGIES = ("hybrid", "full", "patch")


@dataclass
class MaskBlockGroup:
    """One V-JEPA multi-block generator: ``num_blocks`` blocks, each covering a fraction
    ``spatial_scale`` (range, uniform) of the H' x W' area with height/width ratio ``aspect_ratio``
    (range, uniform; in token units) and a fraction ``temporal_scale`` of the T'f future steps."""

    num_blocks: int
    spatial_scale: Tuple[float, float]
    aspect_ratio: Tuple[float, float] = (0.75, 1.5)
    temporal_scale: Tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        self.spatial_scale = _pair(self.spatial_scale, "spatial_scale")
        self.aspect_ratio = _pair(self.aspect_ratio, "aspect_ratio")
        self.temporal_scale = _pair(self.temporal_scale, "temporal_scale")
        if self.num_blocks < 1:
            raise ValueError(f"MaskBlockGroup.num_blocks must be >= 1, got {self.num_blocks}")
        for name in ("spatial_scale", "temporal_scale"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi <= 1.0:
                raise ValueError(f"MaskBlockGroup.{name} must satisfy 0 < min <= max <= 1, got {(lo, hi)}")
        lo, hi = self.aspect_ratio
        if not 0.0 < lo <= hi:
            raise ValueError(f"MaskBlockGroup.aspect_ratio must satisfy 0 < min <= max, got {(lo, hi)}")


def _pair(value, name: str) -> Tuple[float, float]:
    if isinstance(value, (int, float)):
        return (float(value), float(value))
    value = tuple(float(v) for v in value)
    if len(value) != 2:
        raise ValueError(f"MaskBlockGroup.{name} must be a number or a (min, max) pair, got {value}")
    return value  # type: ignore[return-value]


def _vjepa2_block_groups() -> Tuple[MaskBlockGroup, ...]:
    return (
        MaskBlockGroup(num_blocks=8, spatial_scale=(0.15, 0.15)),  # "short-range" blocks
        MaskBlockGroup(num_blocks=2, spatial_scale=(0.7, 0.7)),  # "long-range" blocks
    )


@dataclass
class MaskingConfig:
    """Stage-1 future masking.

    - ``strategy``: ``hybrid`` (per sample: Full-mask with probability ``full_probability``, else
      Patch-mask), ``full`` or ``patch``.
    - ``block_groups``: V-JEPA multi-block generators; each Patch row (sample, camera) uses one,
      drawn with ``group_probabilities`` (uniform by default). Defaults are V-JEPA 2's.
    - ``patch_mask_ratio`` / ``ratio_tolerance``: the masked fraction of a Patch row's future
      grid is kept in ``[ratio - tol, ratio + tol]``, also after the equal-K trimming. Default
      0.7 +- 0.1: on the paper's 4 x 16 x 32 future grid the unions of V-JEPA 2's blocks have a
      median masked fraction of about 0.63 (8 x 0.15) and 0.72 (2 x 0.7, clipped to 16 rows).
      Trimming to the batch's minimum K moves most rows of a large batch towards the top of
      the range.
    - ``max_attempts``: block placements tried per row before the random top-up/trim fallback.
    """

    strategy: str = "hybrid"
    full_probability: float = 0.5
    block_groups: Tuple[MaskBlockGroup, ...] = field(default_factory=_vjepa2_block_groups)
    group_probabilities: Optional[Tuple[float, ...]] = None
    patch_mask_ratio: float = 0.7
    ratio_tolerance: float = 0.1
    max_attempts: int = 20

    def __post_init__(self) -> None:
        if self.strategy not in MASK_STRATEGIES:
            raise ValueError(f"MaskingConfig.strategy must be one of {MASK_STRATEGIES}, got {self.strategy!r}")
        if not 0.0 <= self.full_probability <= 1.0:
            raise ValueError(f"MaskingConfig.full_probability must be in [0, 1], got {self.full_probability}")
        groups = []
        for g in self.block_groups:
            groups.append(MaskBlockGroup(**g) if isinstance(g, dict) else g)  # hydra/yaml gives dicts
        if not groups or not all(isinstance(g, MaskBlockGroup) for g in groups):
            raise ValueError("MaskingConfig.block_groups must be a non-empty list of MaskBlockGroup (or dicts)")
        self.block_groups = tuple(groups)
        if self.group_probabilities is not None:
            probs = tuple(float(p) for p in self.group_probabilities)
            if len(probs) != len(groups) or any(p < 0 for p in probs) or sum(probs) <= 0:
                raise ValueError(
                    f"MaskingConfig.group_probabilities must be {len(groups)} non-negative numbers with a positive "
                    f"sum, got {self.group_probabilities}"
                )
            self.group_probabilities = probs
        lo, hi = self.patch_mask_ratio - self.ratio_tolerance, self.patch_mask_ratio + self.ratio_tolerance
        if self.ratio_tolerance < 0 or lo <= 0.0 or hi >= 1.0:
            raise ValueError(
                "MaskingConfig needs 0 < patch_mask_ratio - ratio_tolerance and patch_mask_ratio + ratio_tolerance < 1 "
                f"(some future tokens masked, some visible), got ratio {self.patch_mask_ratio}, "
                f"tolerance {self.ratio_tolerance}"
            )
        if self.max_attempts < 1:
            raise ValueError(f"MaskingConfig.max_attempts must be >= 1, got {self.max_attempts}")

    @property
    def ratio_range(self) -> Tuple[float, float]:
        return (self.patch_mask_ratio - self.ratio_tolerance, self.patch_mask_ratio + self.ratio_tolerance)


@dataclass
class FutureMasks:
    """Masks over the future token grid of a batch (history tokens are never masked).

    - ``target [B, C, N_f]`` bool: True = masked = a prediction target (Full-mask rows all True).
    - ``patch_rows [Bp]`` int64: the batch indices of the Patch-mask rows, ascending.
    - ``keep [Bp, C, K]`` int64: per Patch row and camera, the sorted per-camera indices of the
      visible future tokens (the same K everywhere); ``target`` is False exactly there.
    - ``future_grid``: (T'f, H', W').
    """

    target: Tensor
    patch_rows: Tensor
    keep: Tensor
    future_grid: Tuple[int, int, int]

    @property
    def batch_size(self) -> int:
        return self.target.shape[0]

    @property
    def num_cameras(self) -> int:
        return self.target.shape[1]

    @property
    def tokens_per_camera(self) -> int:
        return self.target.shape[2]

    @property
    def is_full(self) -> Tensor:
        """``[B]`` bool: rows whose every future token is masked."""
        return self.target.flatten(1).all(dim=1)

    def to(self, device: Union[str, torch.device]) -> FutureMasks:
        return FutureMasks(self.target.to(device), self.patch_rows.to(device), self.keep.to(device), self.future_grid)


def _cpu_generator(generator: Optional[torch.Generator]) -> torch.Generator:
    """Masks are drawn on the CPU. A CUDA generator seeds a CPU one (one draw) to stay reproducible."""
    if generator is None:
        gen = torch.Generator()
        gen.manual_seed(int(torch.randint(0, 2**62, (1,)).item()))
        return gen
    if generator.device.type == "cpu":
        return generator
    seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device).item())
    gen = torch.Generator()
    gen.manual_seed(seed)
    return gen


def _uniform(lo: float, hi: float, gen: torch.Generator) -> float:
    return lo + (hi - lo) * float(torch.rand((), generator=gen))


def _randint(high_exclusive: int, gen: torch.Generator) -> int:
    return int(torch.randint(0, high_exclusive, (), generator=gen))


def _sample_block_union(group: MaskBlockGroup, grid: Tuple[int, int, int], gen: torch.Generator) -> Tensor:
    """Union of ``group.num_blocks`` random 3-D blocks on the grid ``(T, H, W)``: bool ``[T, H, W]``.

    Block size as V-JEPA: area ``scale * H * W`` split into h = sqrt(area * ar), w = sqrt(area / ar)
    (clipped to the grid), duration ``max(1, round(temporal_scale * T))``; uniform position.
    """
    t_len, h_len, w_len = grid
    mask = torch.zeros(grid, dtype=torch.bool)
    for _ in range(group.num_blocks):
        area = _uniform(*group.spatial_scale, gen) * h_len * w_len
        aspect = _uniform(*group.aspect_ratio, gen)
        bh = min(max(1, int(round(math.sqrt(area * aspect)))), h_len)
        bw = min(max(1, int(round(math.sqrt(area / aspect)))), w_len)
        bt = min(max(1, int(round(_uniform(*group.temporal_scale, gen) * t_len))), t_len)
        t0 = _randint(t_len - bt + 1, gen)
        h0 = _randint(h_len - bh + 1, gen)
        w0 = _randint(w_len - bw + 1, gen)
        mask[t0:t0 + bt, h0:h0 + bh, w0:w0 + bw] = True
    return mask


def _force_ratio(mask: Tensor, num_masked_range: Tuple[int, int], gen: torch.Generator) -> Tensor:
    """Fallback: flip random tokens until the masked count is inside ``num_masked_range``."""
    flat = mask.flatten().clone()
    lo, hi = num_masked_range
    count = int(flat.sum())
    if count < lo:
        free = torch.nonzero(~flat).squeeze(1)
        flat[free[torch.randperm(free.numel(), generator=gen)[: lo - count]]] = True
    elif count > hi:
        taken = torch.nonzero(flat).squeeze(1)
        flat[taken[torch.randperm(taken.numel(), generator=gen)[: count - hi]]] = False
    return flat.view_as(mask)


def _sample_patch_mask(cfg: MaskingConfig, grid: Tuple[int, int, int], gen: torch.Generator) -> Tensor:
    """One Patch-mask row (one camera): bool ``[N_f]``, True = masked, masked fraction in range."""
    n = grid[0] * grid[1] * grid[2]
    lo_ratio, hi_ratio = cfg.ratio_range
    num_range = (math.ceil(lo_ratio * n), math.floor(hi_ratio * n))
    if num_range[0] > num_range[1]:
        raise ValueError(f"MaskingConfig ratio range {cfg.ratio_range} holds no integer count of {n} future tokens")
    probs = torch.tensor(cfg.group_probabilities or [1.0] * len(cfg.block_groups), dtype=torch.float64)
    best, best_gap = None, None
    for _ in range(cfg.max_attempts):
        group = cfg.block_groups[int(torch.multinomial(probs, 1, generator=gen))]
        mask = _sample_block_union(group, grid, gen)
        count = int(mask.sum())
        gap = max(num_range[0] - count, count - num_range[1], 0)
        if gap == 0:
            return mask.flatten()
        if best_gap is None or gap < best_gap:
            best, best_gap = mask, gap
    return _force_ratio(best, num_range, gen).flatten()


def sample_future_masks(batch_size: int, num_cameras: int, future_grid: Sequence[int], cfg: MaskingConfig,
                        generator: Optional[torch.Generator] = None,
                        device: Union[str, torch.device, None] = None) -> FutureMasks:
    """Stage-1 hybrid future masks M^(m), m in {full, patch}, for a batch (see module docstring).

    Only the future grid ``(T'f, H', W')`` of each camera is masked; history tokens never are.
    The choice Full/Patch is per sample (all cameras of a sample share it); Patch blocks are drawn
    per camera. Drawn on the CPU (with ``generator``, or a CPU generator seeded from it), then
    moved to ``device``.
    """
    if len(future_grid) != 3 or any(int(s) < 1 for s in future_grid):
        raise ValueError(f"sample_future_masks: future_grid must be (T'f, H', W') positive ints, got {future_grid}")
    if batch_size < 0 or num_cameras < 1:
        raise ValueError(f"sample_future_masks: need batch_size >= 0 and num_cameras >= 1, got {batch_size}, {num_cameras}")
    grid = tuple(int(s) for s in future_grid)
    n = grid[0] * grid[1] * grid[2]
    gen = _cpu_generator(generator)

    if cfg.strategy == "full":
        is_full = torch.ones(batch_size, dtype=torch.bool)
    elif cfg.strategy == "patch":
        is_full = torch.zeros(batch_size, dtype=torch.bool)
    else:
        is_full = torch.rand(batch_size, generator=gen) < cfg.full_probability

    target = torch.ones(batch_size, num_cameras, n, dtype=torch.bool)
    patch_rows = torch.nonzero(~is_full).squeeze(1)
    if patch_rows.numel() == 0:
        keep = torch.zeros(0, num_cameras, 0, dtype=torch.int64)
    else:
        patch = torch.stack([
            torch.stack([_sample_patch_mask(cfg, grid, gen) for _ in range(num_cameras)]) for _ in patch_rows
        ])  # [Bp, C, N_f] True = masked
        visible = ~patch
        k = int(visible.sum(-1).min())
        # Equal K for batching: keep a random K-subset of each row's visible tokens, sorted.
        noise = torch.rand(visible.shape, generator=gen)
        score = torch.where(visible, noise, torch.full_like(noise, 2.0))  # visible tokens sort first
        keep = torch.sort(torch.argsort(score, dim=-1)[..., :k], dim=-1).values
        row_target = torch.ones_like(patch)
        row_target.scatter_(-1, keep, False)
        target[patch_rows] = row_target
    masks = FutureMasks(target=target, patch_rows=patch_rows.to(torch.int64), keep=keep, future_grid=grid)
    return masks.to(device) if device is not None else masks


def fill_and_scatter(mask_token: Tensor, visible: Optional[Tensor], masks: FutureMasks) -> Tensor:
    """Eq. (fill-and-scatter) Z_cond^(m) = Phi^(m)(Z_mask, E_theta(X_{H+1:H+K}, M^(m))).

    Starts from a full future sequence filled with the learnable ``mask_token [D]`` and writes
    the encoded visible future tokens ``visible`` (``[Bp, C, K, D]`` or ``[Bp, C * K, D]``, in
    the order of ``masks.keep``; None when there are no Patch rows or K = 0) back to their
    positions. Returns ``[B, C * N_f, D]`` in (camera, t', h', w') order; Full-mask rows are all
    mask tokens. Differentiable in both ``mask_token`` and ``visible``.
    """
    if mask_token.dim() != 1:
        raise ValueError(f"fill_and_scatter: mask_token must be [D], got {tuple(mask_token.shape)}")
    b, c, n = masks.target.shape
    d = mask_token.shape[0]
    bp, k = masks.keep.shape[0], masks.keep.shape[2]
    dtype = visible.dtype if visible is not None else mask_token.dtype
    filled = mask_token.to(dtype).view(1, 1, 1, d).expand(b, c, n, d)
    if bp == 0 or k == 0:
        if visible is not None and visible.numel() > 0:
            raise ValueError("fill_and_scatter: visible tokens given but the masks have no visible future token")
        return filled.reshape(b, c * n, d)
    if visible is None:
        raise ValueError(f"fill_and_scatter: masks have {bp} Patch rows with K={k} visible tokens but visible is None")
    if visible.dim() == 3:
        visible = visible.reshape(visible.shape[0], c, -1, visible.shape[-1])
    if tuple(visible.shape) != (bp, c, k, d):
        raise ValueError(f"fill_and_scatter: visible must be [Bp, C, K, D] = {(bp, c, k, d)}, got {tuple(visible.shape)}")
    keep = masks.keep.to(visible.device)
    rows = filled[:bp].scatter(2, keep.unsqueeze(-1).expand(bp, c, k, d), visible)  # out of place: autograd-safe
    out = filled.index_copy(0, masks.patch_rows.to(visible.device), rows)
    return out.reshape(b, c * n, d)


def masked_mse(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Eq. L_future = (1/N) || Z_hat_future - sg(Z*_future) ||_2^2 over the N masked future tokens.

    Exactly: ``sum_{masked (b, n)} sum_d (pred - target)^2 / (N * D)``, i.e. the mean over masked
    tokens *and* channels (the paper's 1/N per-token squared norm divided by the width D, so the
    scale does not depend on D). ``pred``/``target`` are ``[B, N, D]`` (or ``[B, C, N_f, D]``),
    ``mask`` ``[B, N]`` (or ``[B, C, N_f]``) bool, True = in the loss; ``target`` is detached
    (sg). Unmasked tokens get exactly zero gradient. Computed in float32. With no masked token
    the loss is 0 (still connected to ``pred``).
    """
    if pred.shape != target.shape:
        raise ValueError(f"masked_mse: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    pred_tokens = pred.reshape(pred.shape[0], -1, pred.shape[-1])
    mask_tokens = mask.reshape(mask.shape[0], -1)
    if mask_tokens.shape != pred_tokens.shape[:2]:
        raise ValueError(f"masked_mse: mask {tuple(mask.shape)} does not cover the tokens of pred {tuple(pred.shape)}")
    diff = pred_tokens.float() - target.detach().reshape(pred_tokens.shape).float()
    per_token = diff.pow(2).sum(-1)
    weight = mask_tokens.to(per_token.dtype)
    denom = weight.sum() * pred_tokens.shape[-1]
    return (per_token * weight).sum() / denom.clamp_min(1.0)


__all__ = [
    "FutureMasks",
    "MASK_STRATEGIES",
    "MaskBlockGroup",
    "MaskingConfig",
    "fill_and_scatter",
    "masked_mse",
    "sample_future_masks",
]
