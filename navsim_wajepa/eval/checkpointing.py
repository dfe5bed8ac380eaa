"""What activation checkpointing saves, for the encoder and the predictor separately.

One Stage-2 forward and backward pass of the agent with checkpointing off everywhere (the reference), on in
the encoder only (online encoder; the EMA target runs without gradient and holds nothing), on in the
predictor only, and on in both, on the same model, weights and batch. Per setting: the activation memory
(the bytes autograd holds between the forward and the backward pass, counted by ``LiveTensorBytes``: exact on
any device, without the allocator's caching), the peak of the bytes allocated during the pass (activations,
the EMA target's outputs, gradients, workspace), and the wall time. ``scripts/bench_checkpointing.py`` is
the command; ``scripts/gpu_check.sh`` runs it on a GPU.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Optional, Sequence, Tuple

import torch

from .counters import LiveTensorBytes
from .profile import autocast_for, build_agent, random_inputs, seconds

SETTINGS: Dict[str, Tuple[bool, bool]] = {  # name: (encoder, predictor) checkpointed
    "off": (False, False), "encoder": (True, False), "predictor": (False, True), "both": (True, True),
}


def set_checkpointing(agent, encoder: bool, predictor: bool) -> None:
    """Checkpointing per component on one built agent (the config's single switch,
    ``activation_checkpointing``, sets both)."""
    backbone = agent.model.encoder.backbone
    if not hasattr(backbone, "activation_checkpointing"):
        raise ValueError(f"checkpointing per component: the {type(backbone).__name__} encoder has no per-block "
                         "switch; use encoder_family=vjepa2")
    backbone.activation_checkpointing = encoder
    agent.model.predictor.cfg.activation_checkpointing = predictor


def measure_pass(agent, data: Dict[str, torch.Tensor], device: torch.device,
                 autocast_dtype: Optional[str]) -> Dict[str, float]:
    """One forward + loss + backward pass, under the agent's CUDA autocast dtype as in training: bytes held
    for the backward, peak bytes allocated, seconds."""
    tracked = LiveTensorBytes()
    held: Dict[str, int] = {}

    def forward_backward() -> None:
        with tracked:
            with autocast_for(device, autocast_dtype):
                loss = agent.compute_loss(data, data, agent.forward(data))
            held["bytes"] = tracked.live
            loss.backward()

    agent.zero_grad(set_to_none=True)
    elapsed = seconds(forward_backward, device)
    agent.zero_grad(set_to_none=True)
    return {"activation_bytes": held["bytes"], "peak_allocated_bytes": tracked.peak, "seconds": elapsed}


def checkpointing_savings(overrides: Dict[str, Any], device: torch.device, batch: int = 1,
                          settings: Sequence[str] = tuple(SETTINGS), warmup: int = 1,
                          on_setting: Optional[Callable[[Dict[str, Any]], None]] = None) -> Dict[str, Any]:
    """Measure ``settings`` (names of ``SETTINGS``) on one agent built from ``overrides``; ``warmup`` untimed
    passes first. ``on_setting(partial result)`` after each setting (to save what a stopped run measured)."""
    from ..agent.config import WAJEPAAgentConfig

    unknown = sorted(set(settings) - set(SETTINGS))
    if unknown or not settings:
        raise ValueError(f"checkpointing settings: got {list(settings)}; expected names from {list(SETTINGS)}")
    cfg = WAJEPAAgentConfig(**overrides)
    torch.manual_seed(0)
    agent = build_agent(cfg, device).train()
    data = random_inputs(cfg, batch, device, torch.Generator().manual_seed(0))
    result: Dict[str, Any] = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "threads": torch.get_num_threads(), "batch": batch, "image_size": list(cfg.image_size),
        "cameras": len(cfg.cameras), "encoder_arch": cfg.encoder_arch, "predictor_width": cfg.predictor_width,
        "predictor_depth": cfg.predictor_depth, "autocast_dtype": cfg.autocast_dtype if device.type == "cuda" else None,
        "settings": {},
    }
    for _ in range(warmup):  # kernels, allocator and lazy initialisation, outside the timed passes
        set_checkpointing(agent, *SETTINGS[settings[0]])
        measure_pass(agent, data, device, cfg.autocast_dtype)
    for name in settings:
        set_checkpointing(agent, *SETTINGS[name])
        result["settings"][name] = measure_pass(agent, data, device, cfg.autocast_dtype)
        if on_setting is not None:
            on_setting(result)
    set_checkpointing(agent, cfg.activation_checkpointing, cfg.activation_checkpointing)
    return result


def _bytes_text(n: float) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def format_table(settings: Dict[str, Dict[str, float]]) -> str:
    """Markdown: one row per setting, with its ratio to ``off`` where that was measured."""
    reference = settings.get("off")
    lines = ["| checkpointed | activations held for backward | peak allocated in the pass | step time |",
             "|---|---|---|---|"]
    for name, row in settings.items():
        cells = []
        for key in ("activation_bytes", "peak_allocated_bytes", "seconds"):
            cell = f"{row[key]:.2f} s" if key == "seconds" else _bytes_text(row[key])
            if reference is not None and name != "off":
                cell += f" ({row[key] / reference[key]:.2f}x)"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
