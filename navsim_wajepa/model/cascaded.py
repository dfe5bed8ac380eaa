"""The cascaded Stage-2 ablation (paper, ablation table c, rows 1 and 2): future first, then actions.

The paper's method is the joint predictor of ``wajepa.py``: one MMDiT with scene and action
streams that attend to each other. The cascaded baseline splits it in two:

- with a future objective (``future_objective`` flow or regression, row 2), a separate future
  predictor ``model.cascade_future`` (a predictor with a future stream and no action tokens)
  predicts the future latents from the history context; its predictions, detached, are appended
  to the context of the action predictor ``model.predictor``, camera by camera after the history
  tokens in time;
- without one (``future_objective=none``, row 1, "action only"), the action predictor sees the
  history context alone.

``WAJEPA`` calls the functions below where ``cfg.stage2_design == "cascaded"``; they use only
the model's public pieces, so that the joint path in ``wajepa.py`` reads as the paper does.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from .flow import euler_sample
from .losses import action_loss, future_loss
from .predictor import PredictorConfig

# ``model`` below is a ``wajepa.WAJEPA`` (not imported: that module imports this one)
WAJEPA = nn.Module


def action_context_grid(history_grid: Sequence[int], future_grid: Sequence[int]) -> Tuple[int, ...]:
    """Token grid of the action predictor's context: per camera, the history tokens followed by the
    predicted future tokens in time."""
    return (history_grid[0] + future_grid[0],) + tuple(history_grid[1:])


def future_predictor_config(joint: PredictorConfig, history_grid: Sequence[int]) -> PredictorConfig:
    """The separate future predictor: the joint predictor's size, the history as context, a future
    stream and no action stream."""
    return dataclasses.replace(joint, context_grid=tuple(history_grid), action_stream=False, future_stream=True)


def cascade_context(model: WAJEPA, z_ctx: Tensor, future_latents: Tensor) -> Tensor:
    """Per camera, append the predicted future tokens after the history tokens in time."""
    b, c = z_ctx.shape[0], model.cfg.num_cameras
    hist = z_ctx.reshape(b, c, -1, z_ctx.shape[-1])
    fut = future_latents.reshape(b, c, -1, future_latents.shape[-1]).to(hist.dtype)
    return torch.cat([hist, fut], dim=2).flatten(1, 2)


def _future_predictor(model: WAJEPA):
    if model.cascade_future is None:
        raise RuntimeError("the cascaded design without a future objective has no future predictor")
    return model.cascade_future


def stage2_losses(model: WAJEPA, z_ctx: Tensor, targets: Optional[Tensor], t: Tensor, y_t: Tensor, actions: Tensor,
                  history_actions: Tensor, ego_state: Tensor, generator: Optional[torch.Generator]
                  ) -> Tuple[Tensor, Tensor]:
    """(L_future, L_act) of one cascaded Stage-2 step at flow time ``t`` (the same t for both, as in
    the joint design); L_future is 0 without a future objective."""
    context = z_ctx
    l_future = z_ctx.new_zeros(())
    if targets is not None:
        batch = z_ctx.shape[0]
        pred_future, _ = model.predict_future(z_ctx, model.full_mask_condition(batch), targets, generator, t=t,
                                              predictor=_future_predictor(model))
        l_future = future_loss(pred_future, targets)
        context = cascade_context(model, z_ctx, pred_future.detach())
    out = model.predictor(context, t, y_t=y_t, history_actions=history_actions, ego_state=ego_state)
    return l_future, action_loss(out.action, actions)


def sample_future(model: WAJEPA, z_ctx: Tensor, noise: Optional[Tensor], seeds_per_scene: int) -> Tensor:
    """The future predictor's latents for every (scene, seed): Euler-integrated from ``noise`` (flow)
    or predicted directly (regression)."""
    predictor = _future_predictor(model)
    b = z_ctx.shape[0]
    cond = model.full_mask_condition(b * seeds_per_scene)
    ctx, cache = model.sampling_context(predictor, z_ctx, seeds_per_scene)
    if model.cfg.future_objective == "regression" or noise is None:
        return predictor(ctx, torch.ones(b * seeds_per_scene, device=z_ctx.device), future_cond=cond, z_t=None,
                         context_cache=cache).future

    def predict(state: Dict[str, Tensor], t: Tensor) -> Dict[str, Tensor]:
        return {"future": predictor(ctx, t, future_cond=cond, z_t=state["future"], context_cache=cache).future}

    return euler_sample(predict, {"future": noise}, num_steps=model.cfg.num_sampling_steps)["future"]


def sample_actions(model: WAJEPA, z_ctx: Tensor, noise: Dict[str, Tensor], history_actions: Tensor,
                   ego_state: Tensor, seeds_per_scene: int) -> Dict[str, Tensor]:
    """Cascaded planning inference: the future first (with a future objective), then the actions
    from ``noise["action"]``; ``history_actions`` and ``ego_state`` are already repeated per seed."""
    if model.cfg.needs_targets:
        future = sample_future(model, z_ctx, noise.get("future"), seeds_per_scene)
        context = cascade_context(model, z_ctx.repeat_interleave(seeds_per_scene, dim=0), future)
        ctx_arg, cache = model.sampling_context(model.predictor, context, 1)
    else:
        ctx_arg, cache = model.sampling_context(model.predictor, z_ctx, seeds_per_scene)

    def predict(state: Dict[str, Tensor], t: Tensor) -> Dict[str, Tensor]:
        out = model.predictor(ctx_arg, t, y_t=state["action"], history_actions=history_actions, ego_state=ego_state,
                              context_cache=cache)
        return {"action": out.action}

    return euler_sample(predict, {"action": noise["action"]}, num_steps=model.cfg.num_sampling_steps)
