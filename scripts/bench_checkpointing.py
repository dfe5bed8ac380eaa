"""What activation checkpointing saves, for the encoder and the predictor separately: one Stage-2 forward and
backward pass of the agent with checkpointing off everywhere (the reference), on in the encoder only, on in
the predictor only, and on in both, measured in the same run.

Per setting it prints the activation memory (bytes of the tensors autograd holds between the forward and the
backward pass, counted by ``navsim_wajepa.eval.profile.LiveTensorBytes``: exact on any device, without the
allocator's caching), the peak of the bytes allocated during the pass (activations, the EMA target's
outputs, gradients and workspace), and the wall time, each with its ratio to the reference.

    python scripts/bench_checkpointing.py --tiny                     # CPU-sized config, seconds
    python scripts/bench_checkpointing.py image_size=[128,256]       # the paper's model at 1/4 of the tokens
    python scripts/bench_checkpointing.py --device cuda --json ckpt.json   # the paper's config on a GPU

Every setting runs on the same model, weights and batch; ``--json`` is rewritten after each setting, so an
interrupted run keeps what it measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Tuple

import torch

from navsim_wajepa.eval.profile import LiveTensorBytes, parse_overrides, random_inputs, tiny_overrides
from navsim_wajepa.fileio import atomic_write_text

SETTINGS: Dict[str, Tuple[bool, bool]] = {  # name: (encoder, predictor) checkpointed
    "off": (False, False), "encoder": (True, False), "predictor": (False, True), "both": (True, True),
}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", help="WAJEPAAgentConfig fields as key=value (default: the paper's)")
    parser.add_argument("--tiny", action="store_true", help="the CPU-sized config of `wajepa profile --tiny`")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--settings", default=",".join(SETTINGS), help=f"comma-separated subset of {list(SETTINGS)}")
    parser.add_argument("--warmup", type=int, default=1, help="untimed passes before the first setting (default 1)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    return parser.parse_args()


def set_checkpointing(agent, encoder: bool, predictor: bool) -> None:
    """Checkpointing per component on one built agent (the config's single switch sets both)."""
    backbone = agent.model.encoder.backbone
    if not hasattr(backbone, "activation_checkpointing"):
        raise ValueError(f"bench_checkpointing: the {type(backbone).__name__} encoder has no per-block checkpointing "
                         "switch; use encoder_family=vjepa2")
    backbone.activation_checkpointing = encoder
    agent.model.predictor.cfg.activation_checkpointing = predictor


def measure(agent, data: Dict[str, torch.Tensor], device: torch.device, autocast_dtype) -> Dict[str, float]:
    """One forward + loss + backward pass (under the agent's CUDA autocast dtype, as in training): bytes held
    for the backward, peak bytes allocated, seconds."""
    agent.zero_grad(set_to_none=True)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    with LiveTensorBytes() as tracked:
        with torch.autocast("cuda", dtype=getattr(torch, autocast_dtype or "float32"),
                            enabled=device.type == "cuda" and autocast_dtype is not None):
            loss = agent.compute_loss(data, data, agent.forward(data))
        held = tracked.live
        loss.backward()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    elapsed = time.perf_counter() - start
    agent.zero_grad(set_to_none=True)
    return {"activation_bytes": held, "peak_allocated_bytes": tracked.peak, "seconds": elapsed}


def _bytes_text(n: float) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def format_table(results: Dict[str, Dict[str, float]]) -> str:
    reference = results.get("off")
    lines = ["| checkpointed | activations held for backward | peak allocated in the pass | step time |",
             "|---|---|---|---|"]
    for name, row in results.items():
        cells = []
        for key in ("activation_bytes", "peak_allocated_bytes", "seconds"):
            cell = f"{row[key]:.2f} s" if key == "seconds" else _bytes_text(row[key])
            if reference is not None and name != "off":
                cell += f" ({row[key] / reference[key]:.2f}x)"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    args = parse_args()
    names: List[str] = [n.strip() for n in args.settings.split(",") if n.strip()]
    unknown = sorted(set(names) - set(SETTINGS))
    if unknown:
        print(f"bench_checkpointing: --settings has {unknown}; expected names from {list(SETTINGS)}", file=sys.stderr)
        return 2
    from navsim_wajepa.agent.agent import WAJEPAAgent
    from navsim_wajepa.agent.config import WAJEPAAgentConfig
    from navsim_wajepa.devkit import TrajectorySampling

    device = torch.device(args.device)
    overrides: Dict[str, Any] = {**(tiny_overrides() if args.tiny else {}), **parse_overrides(args.overrides)}
    if device.type == "cpu":
        overrides.setdefault("autocast_dtype", None)  # fp32 on the CPU, as `wajepa profile`
    cfg = WAJEPAAgentConfig(**overrides)
    torch.manual_seed(0)
    agent = WAJEPAAgent(TrajectorySampling(time_horizon=4, interval_length=0.5), cfg).to(device)
    agent.train()
    data = random_inputs(cfg, args.batch, device, torch.Generator().manual_seed(0))
    header = {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
              "threads": torch.get_num_threads(), "batch": args.batch, "image_size": list(cfg.image_size),
              "cameras": len(cfg.cameras), "encoder_arch": cfg.encoder_arch, "predictor_depth": cfg.predictor_depth}
    print(f"# activation checkpointing, Stage-2 forward + backward: {json.dumps(header)}", flush=True)
    for _ in range(args.warmup):  # kernels, allocator and lazy initialisation, outside the timed passes
        set_checkpointing(agent, *SETTINGS[names[0]])
        measure(agent, data, device, cfg.autocast_dtype)
    results: Dict[str, Dict[str, float]] = {}
    for name in names:
        set_checkpointing(agent, *SETTINGS[name])
        results[name] = measure(agent, data, device, cfg.autocast_dtype)
        print(f"{name}: {json.dumps(results[name])}", flush=True)
        if args.json is not None:
            atomic_write_text(args.json, json.dumps({**header, "settings": results}, indent=1) + "\n")
    print(format_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
