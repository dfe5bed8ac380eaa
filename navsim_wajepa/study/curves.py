"""Learning curves of the study: held-out open-loop metrics at chosen training steps.

A study's budgets come from its learning curves, not from a clock: ``--curve 250,500,...`` evaluates
every trained planner on all held-out scenes at those steps (WA-JEPA's Stage-2 optimiser steps, the
MLPs' own steps), so one can see whether a planner is still learning when its budget ends. A planner
has *converged* when its held-out ADE changes by less than ``CONVERGED_CHANGE`` between its last two
curve points (``converged``).

A curve point is measured by the same sampler as the final evaluation (``sample``), with the curve's
sampling seeds, in eval mode; the global RNG state is saved and restored around it, so training with
curve points follows exactly the trajectory it follows without them.

Stage 1 has its own curve (``--stage1-curve``, ``Stage1CurveRecorder``): the Stage-1 loss on a fixed set
of held-out clips, with the same masks, flow times and noise at every point (a generator seeded per
batch), so two points differ only by the weights. ``budget_step`` applies the budget rule of
``docs/study.md`` to a set of curves.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import pytorch_lightning as pl
import torch

from ..eval.stats import seed_statistics

CONVERGED_CHANGE = 0.02  # relative change of held-out ADE between the last two curve points
CURVE_GROUPS = ("all", "vision", "free")

Evaluate = Callable[[Any], Dict[str, Dict[str, Optional[float]]]]  # trained model -> group -> metric -> value


class _AtSteps(pl.Callback):
    """A measurement (``measure``: one curve point's fields) at each of the given optimiser steps of a
    Lightning fit, once per step, after that step's EMA update."""

    def __init__(self, steps: Sequence[int]):
        self.steps = sorted({int(s) for s in steps})
        self.points: List[Dict[str, Any]] = []

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        step = int(trainer.global_step)
        if step in self.steps and not any(p["step"] == step for p in self.points):
            self.points.append({"step": step, **self.measure(trainer, pl_module, step)})

    def measure(self, trainer: pl.Trainer, pl_module: pl.LightningModule, step: int) -> Dict[str, Any]:
        raise NotImplementedError

    def state_dict(self) -> Dict[str, Any]:  # the points so far travel with a resume point (``resume.py``)
        return {"points": self.points}

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        self.points = list(state_dict["points"])


class LossRecorder(pl.Callback):
    """The training loss of every optimiser step of a Lightning fit."""

    def __init__(self):
        self.losses: List[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses.append(float(outputs["loss"]) if isinstance(outputs, dict) else float(outputs))

    def state_dict(self) -> Dict[str, Any]:  # the losses so far travel with a resume point (``resume.py``)
        return {"losses": self.losses}

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        self.losses = list(state_dict["losses"])


class CurveRecorder(_AtSteps):
    """Evaluates the agent at the given optimiser steps of a Lightning fit (after the EMA update of that
    step) and, with ``checkpoint_dir``, saves the checkpoint of each of those steps."""

    def __init__(self, steps: Sequence[int], evaluate: Evaluate, checkpoint_dir: Optional[Path] = None):
        super().__init__(steps)
        self.evaluate = evaluate
        self.checkpoint_dir = checkpoint_dir

    def measure(self, trainer: pl.Trainer, pl_module: pl.LightningModule, step: int) -> Dict[str, Any]:
        if self.checkpoint_dir is not None:
            trainer.save_checkpoint(str(Path(self.checkpoint_dir) / f"step_{step}.ckpt"), weights_only=False)
        agent = getattr(pl_module, "agent", pl_module)
        return {"groups": measure_without_side_effects(self.evaluate, agent)}


def measure_without_side_effects(evaluate: Evaluate, model: torch.nn.Module) -> Dict[str, Any]:
    """``evaluate(model)`` in eval mode, with the model's training mode and the global RNG restored."""
    was_training = model.training
    rng = torch.get_rng_state()
    try:
        model.eval()
        return evaluate(model)
    finally:
        torch.set_rng_state(rng)
        model.train(was_training)


class Stage1CurveRecorder(_AtSteps):
    """The Stage-1 loss on held-out clips (``heldout_stage1_loss``) at the given optimiser steps of a
    ``wajepa pretrain`` fit (after that step's EMA update of the target encoder)."""

    def __init__(self, steps: Sequence[int], clips: torch.Tensor, seed: int, batch_size: int = 32):
        super().__init__(steps)
        self.clips, self.seed, self.batch_size = clips, int(seed), int(batch_size)

    def measure(self, trainer: pl.Trainer, pl_module: pl.LightningModule, step: int) -> Dict[str, Any]:
        return {"loss": measure_without_side_effects(
            lambda m: heldout_stage1_loss(m, self.clips, self.seed, self.batch_size), pl_module.model)}


def heldout_stage1_loss(model: torch.nn.Module, clips: torch.Tensor, seed: int, batch_size: int = 32) -> float:
    """L_Stage1 (``WAJEPA.stage1_loss``) averaged over ``clips`` (uint8 ``[N, C, H+K, 3, h, w]``), without
    gradients; batch ``i`` draws its masks, flow times and noise from a generator seeded by (seed, i), so
    the same clips give the same draws at every curve point."""
    h = model.cfg.history_frames
    device = next(model.parameters()).device
    total, count = 0.0, 0
    with torch.no_grad():
        for i, start in enumerate(range(0, clips.shape[0], batch_size)):
            batch = clips[start:start + batch_size].to(device)
            g = torch.Generator(device=device)
            g.manual_seed(seed * 7919 + i)
            loss, _ = model.stage1_loss(batch[:, :, :h], batch[:, :, h:], generator=g)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"held-out Stage-1 loss of batch {i} is {float(loss)}: the weights have diverged")
            total += float(loss) * batch.shape[0]
            count += batch.shape[0]
    return total / max(1, count)


def budget_step(runs: Sequence[Sequence[Mapping[str, Any]]], value: Callable[[Mapping[str, Any]], Optional[float]],
                tolerance: float = CONVERGED_CHANGE) -> Optional[int]:
    """The budget rule: the smallest curve step from which every run (training seed) stays converged, i.e.
    ``value`` changes by at most ``tolerance`` (relative) from the previous curve point at that step and at
    every later one (a plateau followed by a drop is not convergence); None when no step of the curves
    qualifies (a budget is then not found, and says so)."""
    qualifying = []
    for points in runs:
        ordered = sorted((p["step"], value(p)) for p in points if value(p) is not None)
        steps = set()
        for i in range(len(ordered) - 1, 0, -1):  # from the last step back, while every change stays small
            (_, before), (step, after) = ordered[i - 1], ordered[i]
            if abs(after - before) > tolerance * abs(before):
                break
            steps.add(step)
        qualifying.append(steps)
    common = set.intersection(*qualifying) if qualifying else set()
    return min(common) if common else None


def curve_steps(text: str, option: str = "--curve") -> tuple:
    """``"250,500,1000"`` -> (250, 500, 1000): positive, strictly increasing optimiser steps."""
    try:
        steps = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"{option}: expected comma-separated positive integers (optimiser steps), got {text!r}") from None
    if not steps or any(s <= 0 for s in steps) or list(steps) != sorted(set(steps)):
        raise ValueError(f"{option}: expected strictly increasing positive optimiser steps, got {text!r}")
    return steps


def converged(points: Sequence[Mapping[str, Any]], group: str = "all", metric: str = "ade",
              tolerance: float = CONVERGED_CHANGE) -> Optional[bool]:
    """Whether the metric changed by less than ``tolerance`` (relative) between the last two points;
    None with fewer than two points."""
    return settled([p["groups"][group][metric] for p in points if p["groups"].get(group, {}).get(metric) is not None],
                   tolerance)


def settled(values: Sequence[float], tolerance: float = CONVERGED_CHANGE) -> Optional[bool]:
    """Whether the last value is within ``tolerance`` (relative) of the one before; None with fewer than two."""
    if len(values) < 2:
        return None
    return abs(values[-1] - values[-2]) <= tolerance * abs(values[-2])


def curve_summary(runs: Sequence[Sequence[Mapping[str, Any]]], samples_per_step: int,
                  groups: Sequence[str] = CURVE_GROUPS, metric: str = "ade") -> Dict[str, Any]:
    """Per curve step, over the training seeds' runs: samples seen, and per group the seed statistics."""
    steps = sorted({p["step"] for points in runs for p in points})
    out: Dict[str, Any] = {"steps": steps, "samples": [s * samples_per_step for s in steps], "groups": {}}
    for group in groups:
        rows = []
        for step in steps:
            values = [p["groups"][group][metric] for points in runs for p in points
                      if p["step"] == step and p["groups"].get(group, {}).get(metric) is not None]
            rows.append(None if not values else asdict(seed_statistics(values)))
        out["groups"][group] = rows
    out["converged"] = [converged(points) for points in runs]
    out["budget_step"] = budget_step(runs, lambda p: (p["groups"].get("all") or {}).get(metric))
    return out


def stage1_curve_summary(runs: Sequence[Sequence[Mapping[str, Any]]], samples_per_step: int) -> Dict[str, Any]:
    """Per Stage-1 curve step, over the training seeds' runs: samples seen and the held-out loss's seed
    statistics (in ``curve_summary``'s shape, one group ``held-out``), each run's convergence and the
    budget step (``budget_step``)."""
    steps = sorted({p["step"] for points in runs for p in points})
    rows = []
    for step in steps:
        values = [p["loss"] for points in runs for p in points if p["step"] == step]
        rows.append(asdict(seed_statistics(values)) if values else None)
    return {"steps": steps, "samples": [s * samples_per_step for s in steps], "groups": {"held-out": rows},
            "converged": [settled([p["loss"] for p in sorted(points, key=lambda p: p["step"])]) for points in runs],
            "budget_step": budget_step(runs, lambda p: p["loss"])}


__all__ = ["CurveRecorder", "Stage1CurveRecorder", "curve_steps", "converged", "settled", "curve_summary", "stage1_curve_summary",
           "budget_step", "heldout_stage1_loss", "measure_without_side_effects", "CONVERGED_CHANGE", "CURVE_GROUPS"]
