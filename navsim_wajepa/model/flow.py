"""Conditional flow matching with the clean-latent (x-prediction) parameterisation.

Convention (paper, JiT): t = 0 is pure noise, t = 1 is clean data, and the path is the straight
line Z_t = (1 - t) eps + t Z*. The network predicts the clean endpoint x_hat; at inference the
prediction is turned into a velocity along the straight path and integrated with Euler steps
from t = 0 to t = 1. Future scene latents and normalised actions share this path (and, in one
training sample, the same t).

Seeds are a batch axis: :func:`make_noise` draws each batch element's noise from
its own generator, so seed k gives the same sample whether it runs alone or inside a batch.
"""

from __future__ import annotations

from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

FlowState = Union[Tensor, Tuple[Tensor, ...], List[Tensor], Dict[str, Tensor]]

TIME_SAMPLING_MODES = ("logit_normal", "uniform")
# Flow times are kept this far inside (0, 1): sigmoid(N(0, 1)) rounds to exactly 0 or 1 in float32
# for large |z|, and t = 1 would make the velocity conversion divide by zero during training.
TIME_MARGIN = 1e-5
# JiT's clamp of (1 - t) in the velocity conversion.
DEFAULT_T_EPS = 5e-2


def _broadcast_time(t: Tensor, like: Tensor) -> Tensor:
    """``t [B]`` (or a scalar) viewed as ``[B, 1, ..., 1]`` to broadcast against ``like``."""
    if t.dim() == 0:
        return t.to(like.dtype)
    if t.dim() != 1 or t.shape[0] != like.shape[0]:
        raise ValueError(f"flow time t must have shape [B] = [{like.shape[0]}], got {tuple(t.shape)}")
    return t.to(like.dtype).view(-1, *([1] * (like.dim() - 1)))


def interpolate(z_clean: Tensor, noise: Tensor, t: Tensor) -> Tensor:
    """Eq. (flow interpolation) Z_t = (1 - t) eps + t Z*.

    ``z_clean`` and ``noise`` have the same shape ``[B, ...]``; ``t [B]`` broadcasts over the
    trailing axes. t = 1 returns the clean data, t = 0 the noise. Used for the future latents
    (Z_t) and for the normalised actions (Y~_t) alike.
    """
    if z_clean.shape != noise.shape:
        raise ValueError(f"interpolate: z_clean {tuple(z_clean.shape)} and noise {tuple(noise.shape)} differ")
    tb = _broadcast_time(t, z_clean)
    return (1.0 - tb) * noise + tb * z_clean


def sample_flow_time(batch: int, device: Union[str, torch.device], mode: str = "logit_normal",
                     mean: float = 0.0, std: float = 1.0,
                     generator: Optional[torch.Generator] = None) -> Tensor:
    """Training flow times t in (0, 1), one per sample, float32 ``[batch]``.

    ``logit_normal`` (SD3 section 3.1, "rf/lognorm(0.00, 1.00)" by default): t = sigmoid(u),
    u ~ N(mean, std^2); ``uniform``: t ~ U(0, 1). The values are clamped into
    [TIME_MARGIN, 1 - TIME_MARGIN]. Random numbers are drawn on the generator's device (on
    ``device`` without a generator) and then moved to ``device``.
    """
    if mode not in TIME_SAMPLING_MODES:
        raise ValueError(f"sample_flow_time: mode must be one of {TIME_SAMPLING_MODES}, got {mode!r}")
    if batch < 0:
        raise ValueError(f"sample_flow_time: batch must be >= 0, got {batch}")
    draw_device = generator.device if generator is not None else torch.device(device)
    if mode == "logit_normal":
        if std <= 0:
            raise ValueError(f"sample_flow_time: std must be > 0, got {std}")
        u = torch.randn(batch, generator=generator, device=draw_device, dtype=torch.float32)
        t = torch.sigmoid(u * std + mean)
    else:
        t = torch.rand(batch, generator=generator, device=draw_device, dtype=torch.float32)
    return t.clamp(TIME_MARGIN, 1.0 - TIME_MARGIN).to(device)


def x_to_velocity(x_pred: Tensor, z_t: Tensor, t: Tensor, t_eps: float = DEFAULT_T_EPS) -> Tensor:
    """Eq. (x-prediction to velocity) v = (x_hat - Z_t) / max(1 - t, t_eps).

    On the straight path Z_t = (1 - t) eps + t x the true velocity is x - eps = (x - Z_t) / (1 - t).
    The clamp (JiT, t_eps = 0.05) only bites for t > 1 - t_eps, i.e. never in an Euler sampler
    with fewer than 1 / t_eps = 20 steps.
    """
    if x_pred.shape != z_t.shape:
        raise ValueError(f"x_to_velocity: x_pred {tuple(x_pred.shape)} and z_t {tuple(z_t.shape)} differ")
    tb = _broadcast_time(t, z_t)
    return (x_pred - z_t) / (1.0 - tb).clamp_min(t_eps)


def _flatten_state(state: FlowState) -> Tuple[List[Tensor], Callable[[Sequence[Tensor]], FlowState]]:
    """The tensors of a state (tensor, tuple/list or dict) and a function that rebuilds the structure."""
    if isinstance(state, Tensor):
        return [state], lambda ts: ts[0]
    if isinstance(state, dict):
        keys = list(state.keys())
        return [state[k] for k in keys], lambda ts: dict(zip(keys, ts))
    if isinstance(state, (tuple, list)):
        kind = type(state)
        return list(state), lambda ts: kind(ts)
    raise TypeError(f"flow state must be a Tensor, tuple/list or dict of Tensors, got {type(state).__name__}")


def euler_sample(predict_fn: Callable[[FlowState, Tensor], FlowState], initial_noise: FlowState,
                 num_steps: int = 4, t_eps: float = DEFAULT_T_EPS,
                 return_trajectory: bool = False) -> Union[FlowState, Tuple[FlowState, List[FlowState]]]:
    """Euler integration of the x-prediction flow from t = 0 (noise) to t = 1 in ``num_steps``
    equal steps (paper: 4): z <- z + dt * (x_hat - z) / max(1 - t, t_eps).

    ``initial_noise`` is one tensor, a tuple/list or a dict of tensors sharing the batch axis 0
    (e.g. ``{"future": [B, N_f, D], "action": [B, K, 3]}``, sampled jointly);
    ``predict_fn(state, t)`` gets the current state (same structure) and ``t [B]`` float32 and
    returns the clean predictions with the same structure. With ``t_eps <= 1 / num_steps`` the
    last step lands exactly on the last x-prediction. Returns the final state (and, with
    ``return_trajectory``, the list of states after each step, starting with the noise).
    """
    if num_steps < 1:
        raise ValueError(f"euler_sample: num_steps must be >= 1, got {num_steps}")
    tensors, rebuild = _flatten_state(initial_noise)
    if not tensors:
        raise ValueError("euler_sample: initial_noise holds no tensors")
    batch = tensors[0].shape[0]
    for x in tensors:
        if x.shape[0] != batch:
            raise ValueError(f"euler_sample: every state tensor needs batch {batch} on axis 0, got {tuple(x.shape)}")
    device = tensors[0].device
    trajectory = [rebuild(list(tensors))]
    dt = 1.0 / num_steps
    for step in range(num_steps):
        t_value = step * dt
        t = torch.full((batch,), t_value, device=device, dtype=torch.float32)
        pred_tensors, _ = _flatten_state(predict_fn(rebuild(list(tensors)), t))
        if len(pred_tensors) != len(tensors):
            raise ValueError(f"euler_sample: predict_fn returned {len(pred_tensors)} tensors, expected {len(tensors)}")
        # Scalar step size (all samples share t): no per-sample broadcast needed.
        scale = dt / max(1.0 - t_value, t_eps)
        tensors = [z + scale * (x_hat.to(z.dtype) - z) for z, x_hat in zip(tensors, pred_tensors)]
        if return_trajectory:
            trajectory.append(rebuild(list(tensors)))
    final = rebuild(tensors)
    return (final, trajectory) if return_trajectory else final


def seed_generators(seeds: Sequence[int], device: Union[str, torch.device] = "cpu") -> List[torch.Generator]:
    """One ``torch.Generator`` per seed on ``device``, each seeded by that seed alone."""
    gens = []
    for seed in seeds:
        gen = torch.Generator(device=device)
        gen.manual_seed(int(seed))
        gens.append(gen)
    return gens


def scene_stream_seed(seed: int, scene_seed: int) -> int:
    """The generator seed of one (sampling seed, scene) pair when scenes draw independent noise: both
    are mixed by numpy's ``SeedSequence``, so neighbouring scenes and seeds get unrelated streams."""
    import numpy as np

    if int(seed) < 0 or int(scene_seed) < 0:
        raise ValueError(f"scene_stream_seed: seed {seed} and scene seed {scene_seed} must be non-negative integers")
    return int(np.random.SeedSequence([int(seed), int(scene_seed)]).generate_state(1, dtype=np.uint64)[0])


def make_noise(shape_per_sample: Sequence[int], generators: Sequence[torch.Generator],
               device: Union[str, torch.device, None] = None, dtype: torch.dtype = torch.float32) -> Tensor:
    """Gaussian noise ``[len(generators), *shape_per_sample]``: row i is drawn from
    ``generators[i]`` alone (float32 on the generator's device, then moved/cast), so a seed is a
    batch element: seed k gives the same noise alone, inside any batch, in any order.

    Several variables drawn from the same generators (e.g. future latents, then actions) are
    reproducible as long as they are always drawn in the same order.
    """
    if len(generators) == 0:
        raise ValueError("make_noise: needs at least one generator")
    shape = tuple(int(s) for s in shape_per_sample)
    rows = [torch.randn(shape, generator=g, device=g.device, dtype=torch.float32) for g in generators]
    out = torch.stack([r.to(device) if device is not None else r for r in rows])
    return out.to(dtype)


__all__ = [
    "DEFAULT_T_EPS",
    "TIME_SAMPLING_MODES",
    "euler_sample",
    "interpolate",
    "make_noise",
    "scene_stream_seed",
    "sample_flow_time",
    "seed_generators",
    "x_to_velocity",
]
