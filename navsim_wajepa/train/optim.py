"""Optimiser of both stages: AdamW with the paper's per-module learning rates and a
warm-up + cosine schedule stepped per optimiser step."""

from __future__ import annotations

import math
from typing import Any, Callable, Dict

import torch
from torch import nn


def no_weight_decay(name: str, param: nn.Parameter) -> bool:
    """Norms, biases, embeddings and the mask token take no weight decay (as V-JEPA 2: all
    1-D parameters are excluded)."""
    return param.ndim <= 1 or name.endswith(".bias") or "embedding" in name or name.endswith("mask_token")


def warmup_cosine(warmup_steps: int, total_steps: int, min_ratio: float) -> Callable[[int], float]:
    """Linear warm-up to the base learning rate, then cosine decay to ``min_ratio`` of it."""

    def factor(step: int) -> float:
        if warmup_steps > 0 and step < warmup_steps:
            return (step + 1) / warmup_steps
        span = max(total_steps - warmup_steps, 1)
        progress = min((step - warmup_steps) / span, 1.0)
        return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return factor


def build_optimizer(model: nn.Module, lr_encoder: float, lr_scene_projector: float, lr_predictor: float,
                    weight_decay: float, warmup_steps: int, total_steps: int, min_lr_ratio: float) -> Dict[str, Any]:
    """AdamW over ``model.parameter_groups()`` (encoder / scene projector / predictor) with
    weight decay except on norms, biases and embeddings; returns Lightning's optimiser dict."""
    lrs = {"encoder": lr_encoder, "scene_projector": lr_scene_projector, "predictor": lr_predictor}
    groups = []
    for group, named in model.parameter_groups().items():
        decay = [p for n, p in named if not no_weight_decay(n, p)]
        no_decay = [p for n, p in named if no_weight_decay(n, p)]
        for params, wd, suffix in ((decay, weight_decay, ""), (no_decay, 0.0, "_no_decay")):
            if params:
                groups.append({"params": params, "lr": lrs[group], "weight_decay": wd, "name": group + suffix})
    # foreach: one multi-tensor kernel per AdamW operation instead of a loop over parameters (the same maths;
    # torch picks it by itself only for CUDA parameters, and small models on a CPU spend much of a step there)
    optimizer = torch.optim.AdamW(groups, betas=(0.9, 0.999), eps=1e-8, foreach=True)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, warmup_cosine(warmup_steps, total_steps, min_lr_ratio))
    return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}
