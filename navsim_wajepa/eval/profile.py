"""``wajepa profile``: what one agent configuration costs, measured, and what that projects to.

For any agent config (default: the paper's ``wa_jepa_agent``; ``key=value`` overrides of
``WAJEPAAgentConfig``), on the CPU or a GPU, it runs for real:

- one Stage-2 training step (agent ``forward`` + ``compute_loss`` + backward + AdamW step + EMA update);
- one Stage-1 step (``WAJEPA.stage1_loss`` + backward + AdamW step);
- one 10-seed sampling pass for one scene (``sample_trajectories``: encoder once, 4 steps, seeds batched).

Per part it reports FLOPs (torch's operator formulas, counted by ``counters.count_flops``: total, per
component (online encoder, EMA target encoder, predictor; forward, backward and recomputation alike) and in
attention), peak memory (``max_memory_allocated`` on CUDA;
the process's peak resident set on the CPU, reset per part through ``/proc/self/clear_refs``), wall
time, and on a GPU the model FLOPs utilisation against the device's dense bf16 peak. From those it
projects GPU-hours at a given MFU::

    hours = samples x FLOPs per sample / (peak FLOP/s x MFU) / 3600

for one navtrain epoch (Stage 2), one Stage-1 epoch over ``--stage1-clips`` clips, and 10-seed scoring
of navtest; and the batch size that fits a given memory, from where the memory of the batch-1 step
goes (weights, gradients, optimiser state, EMA target: fixed; the rest: activations, per sample).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import torch

from .counters import count_flops

# Dense (no sparsity) bf16 tensor-core peaks in TFLOP/s, from the vendors' data sheets.
BF16_PEAK_TFLOPS: Dict[str, float] = {
    "H200": 989.0, "H100 SXM": 989.0, "H100 PCIe": 756.0, "H100 NVL": 835.0, "H800": 989.0, "H20": 148.0,
    "A100": 312.0, "A800": 312.0, "L40S": 362.0, "L40": 181.0, "A10G": 70.0, "RTX 4090": 165.0,
}
NAVTRAIN_SAMPLES = 103_288  # navtrain scenes: one Stage-2 epoch
NAVTEST_SCENES = 12_146  # navtest scenes: one 10-seed scoring pass
# `--tiny`: the tiny agent preset at 32x64 images, so that the test profiles in seconds
TINY_IMAGE_SIZE = (32, 64)


@dataclass
class PartCost:
    """What one measured part cost."""

    name: str
    batch: int
    flops: float
    flops_by_component: Dict[str, float]
    attention_flops: float
    seconds: float
    peak_memory_bytes: int
    memory_kind: str  # "cuda max_memory_allocated" | "cpu peak resident set"
    mfu: Optional[float] = None
    memory_breakdown: Dict[str, int] = field(default_factory=dict)


def tiny_overrides() -> Dict[str, Any]:
    """``--tiny``: the tiny agent preset (``wa_jepa_agent_tiny``) at ``TINY_IMAGE_SIZE``."""
    from ..agent.config import agent_preset_overrides

    return {**agent_preset_overrides("wa_jepa_agent_tiny"), "image_size": TINY_IMAGE_SIZE}


def device_peak_tflops(device: torch.device, override: Optional[float] = None) -> Optional[float]:
    """The bf16 peak of a CUDA device from ``BF16_PEAK_TFLOPS`` (longest matching name), or ``override``."""
    if override:
        return float(override)
    if device.type != "cuda":
        return None
    name = torch.cuda.get_device_name(device)
    matches = [key for key in BF16_PEAK_TFLOPS if all(part.lower() in name.lower() for part in key.split())]
    return BF16_PEAK_TFLOPS[max(matches, key=len)] if matches else None


def _reset_peak(device: torch.device) -> int:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        return int(torch.cuda.memory_allocated(device))
    try:  # Linux: writing 5 resets the VmHWM high-water mark of this process
        Path("/proc/self/clear_refs").write_text("5")
    except OSError:
        pass
    return _resident_peak()


def _resident_peak() -> int:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def _peak(device: torch.device) -> int:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        return int(torch.cuda.max_memory_allocated(device))
    return _resident_peak()


def seconds(fn: Callable[[], Any], device: torch.device) -> float:
    """Wall time of one call of ``fn``, with the device synchronised before and after."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start


def random_inputs(cfg, batch: int, device: torch.device, generator: torch.Generator) -> Dict[str, torch.Tensor]:
    """Random features and targets of ``batch`` scenes for an agent config (uint8 cameras, ego state, history,
    future cameras, trajectory), on ``device``."""
    h, w = cfg.image_size

    def frames(n):
        return torch.randint(0, 256, (batch, len(cfg.cameras), n, 3, h, w), dtype=torch.uint8, generator=generator)

    features = {"cameras": frames(cfg.history_frames), "ego_state": torch.randn(batch, 8, generator=generator),
                "history_actions": torch.randn(batch, cfg.history_frames, 3, generator=generator)}
    targets = {"future_cameras": frames(cfg.future_frames), "trajectory": torch.randn(batch, 8, 3, generator=generator)}
    return {k: v.to(device) for k, v in {**features, **targets}.items()}


def components_of(model) -> Dict[str, torch.nn.Module]:
    """The parts a WA-JEPA's FLOPs are counted to: the online encoder, the EMA target encoder (when built)
    and the predictor (scene projector included); the rest (losses, wrappers) is ``other``."""
    named = {"online encoder": model.encoder.backbone, "EMA target encoder": model.target_encoder,
             "predictor": model.predictor}
    return {name: module for name, module in named.items() if module is not None}


def _measure(name: str, batch: int, step: Callable[[], Any], device: torch.device, peak_tflops: Optional[float],
             warmup: Any, baseline: int, components: Dict[str, torch.nn.Module]) -> PartCost:
    """``baseline``: on the CPU, the resident set before any model existed (the Python and torch
    runtime), subtracted from the part's peak. ``warmup``: True (3 passes: FLOP count, warm-up, timed),
    False (2: FLOP count, timed), or "single" (1: the FLOP-counting pass is also the timed one; its time
    includes the FLOP counter's per-operator overhead, small beside full-size matrix products).
    ``components``: what the FLOPs are counted to (``components_of``)."""
    if warmup == "single":
        counted: Dict[str, Any] = {}
        _reset_peak(device)
        elapsed = seconds(lambda: counted.update(count_flops(step, components)), device)
        flops = counted
    else:
        flops = count_flops(step, components)  # also the warm-up of kernels and allocator
        if warmup:
            step()
        _reset_peak(device)
        elapsed = seconds(step, device)
    # On the CPU the resident set is the process's: meaningful for the first profile of a process (what
    # `wajepa profile` runs); later ones in the same process reuse memory the allocator kept.
    peak = max(0, _peak(device) - (baseline if device.type != "cuda" else 0))
    mfu = flops["total"] / elapsed / (peak_tflops * 1e12) if peak_tflops else None
    kind = "cuda max_memory_allocated" if device.type == "cuda" else "cpu peak resident set over the runtime's"
    return PartCost(name, batch, flops["total"], flops["by_component"], flops["attention"], elapsed, peak, kind, mfu)


def _release_memory(device: torch.device) -> None:
    """Return freed memory: to the CUDA allocator's pool's owner, or (glibc) to the OS, so that the
    next part's resident-set peak starts from what is really in use."""
    import gc

    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
    elif sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL("libc.so.6").malloc_trim(0)
        except (OSError, AttributeError):  # not glibc: the peak then includes memory kept by the allocator
            pass


def _bytes(params: Sequence[torch.nn.Parameter]) -> int:
    return int(sum(p.numel() * p.element_size() for p in params))


def autocast_for(device: torch.device, dtype: Optional[str]):
    """What Lightning's precision=bf16-mixed does on a GPU; nothing on the CPU."""
    if device.type != "cuda" or dtype is None:
        return contextlib.nullcontext()
    return torch.autocast("cuda", dtype=getattr(torch, dtype))


def build_agent(cfg, device: torch.device):
    """The agent of ``cfg`` on ``device``, with NAVSIM's default trajectory sampling (8 poses at 0.5 s)."""
    from ..agent.agent import WAJEPAAgent
    from ..devkit import TrajectorySampling

    return WAJEPAAgent(TrajectorySampling(time_horizon=4, interval_length=0.5), cfg).to(device)


def _profile_agent(cfg, data: Dict[str, torch.Tensor], seeds: int, dev: torch.device, peak: Optional[float],
                   warmup: bool, baseline: int, sample: bool = True):
    """The Stage-2 training step, then the sampling pass on the same agent without its training state.
    Returns (stage-2 cost, sampling cost or None without ``sample``, parameter counts); the agent is freed
    on return, so that on a
    24 GB machine the full-size Stage-1 model and its optimiser never sit beside the Stage-2 ones."""
    agent = build_agent(cfg, dev)
    optimizer = agent.get_optimizers()["optimizer"]
    groups: Dict[str, int] = {}
    for group in optimizer.param_groups:  # decay and no-decay halves of the paper's three learning-rate groups
        name = group["name"].replace("_no_decay", "")
        groups[name] = groups.get(name, 0) + int(sum(p.numel() for p in group["params"]))
    target = agent.model.target_encoder

    def stage2_step():
        agent.train()
        optimizer.zero_grad(set_to_none=True)
        with autocast_for(dev, cfg.autocast_dtype):
            loss = agent.compute_loss(data, data, agent.forward(data))
        loss.backward()
        optimizer.step()
        if target is not None:
            agent.model.update_target_encoder(cfg.ema_momentum_start)

    stage2 = _measure("stage2_train_step", data["cameras"].shape[0], stage2_step, dev, peak, warmup, baseline,
                      components_of(agent.model))
    trainable = [p for p in agent.parameters() if p.requires_grad]
    fixed = {"parameters": _bytes(trainable), "gradients": _bytes(trainable),
             "adamw_state": 2 * _bytes(trainable), "ema_target_encoder": _bytes(list(target.parameters())) if target else 0}
    stage2.memory_breakdown = {**fixed, "activations_and_workspace": max(0, stage2.peak_memory_bytes - sum(fixed.values()))}
    parameters = {"optimiser_groups": groups, "ema_target_encoder": int(sum(p.numel() for p in target.parameters())) if target else 0,
                  "total": int(sum(p.numel() for p in agent.parameters()))}

    if not sample:
        return stage2, None, parameters
    optimizer.zero_grad(set_to_none=True)
    optimizer.state.clear()
    agent.eval()
    # Inference needs no parameter gradients; without them FlopCounterMode's module tracker does not trip
    # over the views that no_grad makes of parameters (requires_grad but no grad_fn).
    agent.requires_grad_(False)
    _release_memory(dev)
    one_scene = {k: v[:1] for k, v in data.items()}

    def sampling_pass():
        agent.sample_trajectories(one_scene, list(range(seeds)))

    sampling = _measure(f"sampling_{seeds}_seeds_one_scene", 1, sampling_pass, dev, peak, warmup, baseline,
                        components_of(agent.model))
    return stage2, sampling, parameters


def _profile_stage1(cfg, data: Dict[str, torch.Tensor], dev: torch.device, peak: Optional[float], warmup: bool,
                    baseline: int) -> PartCost:
    """One Stage-1 step (hybrid masks, flow loss, AdamW) of the same model size."""
    from dataclasses import replace

    from ..model.wajepa import WAJEPA

    model = WAJEPA(replace(cfg.model_config(), stage=1), build_target_encoder=True).to(dev)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def stage1_step():
        optimizer.zero_grad(set_to_none=True)
        with autocast_for(dev, cfg.autocast_dtype):
            loss, _ = model.stage1_loss(data["cameras"], data["future_cameras"],
                                        generator=torch.Generator(device=dev).manual_seed(0))
        loss.backward()
        optimizer.step()

    return _measure("stage1_train_step", data["cameras"].shape[0], stage1_step, dev, peak, warmup, baseline,
                    components_of(model))


def profile_config(overrides: Dict[str, Any], batch: int = 1, seeds: int = 10, device: str = "cpu",
                   peak_tflops: Optional[float] = None, warmup: Any = True,
                   compare_checkpointing: bool = False,
                   on_part: Optional[Callable[[Dict[str, Any]], None]] = None) -> Dict[str, Any]:
    """Measure the three parts for one agent config; returns a JSON-able dict. The parts run one after
    another, each freeing what it built: the Stage-2 step, the sampling pass, the Stage-1 step; with
    ``compare_checkpointing``, last, the Stage-2 step again with activation checkpointing flipped.
    ``on_part(partial result)`` is called after each part (``wajepa profile --json`` saves it, so that a
    run stopped early keeps what it measured)."""
    from ..agent.config import WAJEPAAgentConfig

    dev = torch.device(device)
    baseline = _reset_peak(dev)
    cfg = WAJEPAAgentConfig(**overrides)
    peak = device_peak_tflops(dev, peak_tflops)
    data = random_inputs(cfg, batch, dev, torch.Generator().manual_seed(0))
    header = {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in overrides.items()},
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"cpu ({os.cpu_count()} cores, "
                                                                                 f"{torch.get_num_threads()} threads)",
        "peak_bf16_tflops": peak,
        "activation_checkpointing": cfg.activation_checkpointing,
    }
    stage2, sampling, parameters = _profile_agent(cfg, data, seeds, dev, peak, warmup, baseline)
    _release_memory(dev)
    if on_part is not None:
        on_part({**header, "parameters": parameters, "parts": [asdict(p) for p in (stage2, sampling)], "complete": False})
    stage1 = _profile_stage1(cfg, data, dev, peak, warmup, baseline)
    _release_memory(dev)
    other = None
    if compare_checkpointing:
        from dataclasses import replace

        flipped = replace(cfg, activation_checkpointing=not cfg.activation_checkpointing)
        other_step, _, _ = _profile_agent(flipped, data, seeds, dev, peak, warmup, baseline, sample=False)
        other = {"activation_checkpointing": flipped.activation_checkpointing, **asdict(other_step)}
        _release_memory(dev)
    return {
        **header,
        "parameters": parameters,
        "parts": [asdict(p) for p in (stage2, stage1, sampling)],
        "stage2_other_checkpointing": other,
    }


def projections(result: Dict[str, Any], mfu: float, peak_tflops: float, stage1_clips: int, memory_gb: float) -> Dict[str, Any]:
    """GPU-hours at ``mfu`` of ``peak_tflops``, and the largest batch that fits ``memory_gb``."""
    parts = {p["name"]: p for p in result["parts"]}
    rate = peak_tflops * 1e12 * mfu
    stage2, stage1 = parts["stage2_train_step"], parts["stage1_train_step"]
    sampling = next(p for name, p in parts.items() if name.startswith("sampling_"))
    per_sample2, per_sample1 = stage2["flops"] / stage2["batch"], stage1["flops"] / stage1["batch"]
    other = result.get("stage2_other_checkpointing")
    return {
        "formula": "hours = samples x FLOPs per sample / (peak FLOP/s x MFU) / 3600",
        "mfu": mfu, "peak_bf16_tflops": peak_tflops,
        "stage2_navtrain_epoch_gpu_hours": NAVTRAIN_SAMPLES * per_sample2 / rate / 3600,
        "stage1_epoch_gpu_hours": stage1_clips * per_sample1 / rate / 3600, "stage1_clips": stage1_clips,
        "navtest_10_seed_scoring_gpu_hours": NAVTEST_SCENES * sampling["flops"] / rate / 3600,
        "memory_gb": memory_gb, "stage2_batch_that_fits": batch_that_fits(stage2, memory_gb),
        "stage2_batch_that_fits_other_checkpointing": batch_that_fits(other, memory_gb) if other else None,
    }


def batch_that_fits(stage2: Dict[str, Any], memory_gb: float) -> Optional[int]:
    """The largest Stage-2 batch in ``memory_gb``: the fixed memory (weights, gradients, AdamW state, EMA
    target) plus the measured step's activations and workspace per sample, times the batch."""
    breakdown = stage2["memory_breakdown"]
    fixed = sum(v for k, v in breakdown.items() if k != "activations_and_workspace")
    per_sample_memory = breakdown["activations_and_workspace"] / stage2["batch"]
    return int((memory_gb * 2**30 - fixed) // per_sample_memory) if per_sample_memory > 0 else None


def parse_overrides(items: Sequence[str]) -> Dict[str, Any]:
    """``key=value`` command-line items (values as YAML) as ``WAJEPAAgentConfig`` overrides."""
    import yaml

    out: Dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"agent override {item!r} is not key=value (a WAJEPAAgentConfig field)")
        out[key.removeprefix("agent.config.")] = yaml.safe_load(value)
    for key in ("image_size", "cameras", "eval_seeds"):
        if key in out and isinstance(out[key], list):
            out[key] = tuple(out[key])
    _check_override_types(out)
    return out


def _check_override_types(overrides: Dict[str, Any]) -> None:
    """A field whose default is a number or a bool must get one (``predictor_width=abc`` failed deep in
    the model with a message that named no field); unknown fields are named too."""
    from dataclasses import MISSING, fields

    from ..agent.config import WAJEPAAgentConfig

    defaults = {f.name: f.default for f in fields(WAJEPAAgentConfig)}
    for key, value in overrides.items():
        if key not in defaults:
            raise ValueError(f"agent override {key}={value!r}: no such WAJEPAAgentConfig field")
        default = defaults[key]
        if default is MISSING or default is None or value is None:
            continue
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        else:
            continue
        if not ok:
            raise ValueError(f"agent override {key}={value!r}: expected {type(default).__name__} "
                             f"(the default is {default!r})")


def _human(value: float, unit: str) -> str:
    for scale, prefix in ((1e15, "P"), (1e12, "T"), (1e9, "G"), (1e6, "M")):
        if abs(value) >= scale:
            return f"{value / scale:.2f} {prefix}{unit}"
    return f"{value:.0f} {unit}"


def format_report(result: Dict[str, Any], projected: Dict[str, Any]) -> str:
    lines = [f"## wajepa profile: {result['device']}", "",
             f"activation checkpointing: {result['activation_checkpointing']}; parameters: "
             + ", ".join(f"{k} {v / 1e6:.1f}M" for k, v in result["parameters"]["optimiser_groups"].items())
             + f"; EMA target encoder {result['parameters']['ema_target_encoder'] / 1e6:.1f}M; total "
             f"{result['parameters']['total'] / 1e6:.1f}M", "",
             "| part | batch | FLOPs | per sample | by component (forward, backward and recomputation) | in attention "
             "| time [s] | peak memory | MFU |",
             "|---|---|---|---|---|---|---|---|---|"]
    for p in result["parts"]:
        modules = ", ".join(f"{k} {_human(v, 'FLOP')}" for k, v in sorted(p["flops_by_component"].items(), key=lambda kv: -kv[1]))
        mfu = f"{100 * p['mfu']:.1f}%" if p["mfu"] is not None else "–"
        lines.append(f"| {p['name']} | {p['batch']} | {_human(p['flops'], 'FLOP')} | {_human(p['flops'] / p['batch'], 'FLOP')} | "
                     f"{modules} | {_human(p['attention_flops'], 'FLOP')} | {p['seconds']:.2f} | "
                     f"{p['peak_memory_bytes'] / 2**30:.2f} GiB ({p['memory_kind']}) | {mfu} |")
    breakdown = result["parts"][0]["memory_breakdown"]
    other = result.get("stage2_other_checkpointing")
    lines += ["", "Stage-2 step memory: " + ", ".join(f"{k} {v / 2**30:.2f} GiB" for k, v in breakdown.items()), "",
              f"Projections ({projected['formula']}; MFU {100 * projected['mfu']:.0f}% of {projected['peak_bf16_tflops']:.0f} "
              "TFLOP/s bf16):",
              f"- Stage 2, one navtrain epoch ({NAVTRAIN_SAMPLES} samples): {projected['stage2_navtrain_epoch_gpu_hours']:.1f} GPU-hours",
              f"- Stage 1, one epoch of {projected['stage1_clips']} clips: {projected['stage1_epoch_gpu_hours']:.1f} GPU-hours",
              f"- 10-seed scoring of navtest ({NAVTEST_SCENES} scenes, model only): "
              f"{projected['navtest_10_seed_scoring_gpu_hours']:.2f} GPU-hours",
              f"- Stage-2 batch that fits {projected['memory_gb']:.0f} GB: {projected['stage2_batch_that_fits']} "
              f"with activation checkpointing {'on' if result['activation_checkpointing'] else 'off'}"
              + (f", {projected['stage2_batch_that_fits_other_checkpointing']} with it "
                 f"{'on' if other['activation_checkpointing'] else 'off'} (step {other['seconds']:.2f} s, peak "
                 f"{other['peak_memory_bytes'] / 2**30:.2f} GiB)" if other else "")
              + " (fixed memory plus the batch-1 activations times the batch; CPU resident sets include the runtime)"]
    return "\n".join(lines) + "\n"


def _check_projection_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The projection options, checked before anything is measured (a zero MFU divided by zero after
    minutes of measuring; a negative one gave negative GPU-hours)."""
    if not 0 < args.mfu <= 1:
        parser.error(f"--mfu must be in (0, 1] (a fraction of the peak), got {args.mfu}")
    for flag, value in (("--peak-tflops", args.peak_tflops), ("--projection-peak-tflops", args.projection_peak_tflops),
                        ("--memory-gb", args.memory_gb)):
        if value is not None and not (math.isfinite(value) and value > 0):
            parser.error(f"{flag} must be a positive number, got {value}")
    if args.stage1_clips < 1:
        parser.error(f"--stage1-clips must be positive, got {args.stage1_clips}")


def profile_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="wajepa profile", description=__doc__.split("\n\n")[0])
    parser.add_argument("overrides", nargs="*", help="WAJEPAAgentConfig fields as key=value (default: the paper's config)")
    parser.add_argument("--tiny", action="store_true", help="the CPU-sized config (seconds), before the overrides")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--peak-tflops", type=float, default=None, help="override the device's bf16 peak (TFLOP/s)")
    parser.add_argument("--mfu", type=float, default=0.4, help="MFU assumed by the projections (default 0.4)")
    parser.add_argument("--projection-peak-tflops", type=float, default=989.0,
                        help="peak of the GPU the projections are for (default 989: H100/H200 bf16)")
    parser.add_argument("--stage1-clips", type=int, default=NAVTRAIN_SAMPLES, help="clips in one Stage-1 epoch")
    parser.add_argument("--memory-gb", type=float, default=80.0, help="memory the batch-size estimate is for")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    parser.add_argument("--force", action="store_true", help="let --json replace an existing file that is not JSON")
    parser.add_argument("--compare-checkpointing", action="store_true",
                        help="also run the Stage-2 step with activation checkpointing flipped, for its memory and time")
    parser.add_argument("--single-pass", action="store_true",
                        help="one pass per part: the FLOP-counting pass is also the timed one (the full-size config "
                             "on a CPU in about half the time of --no-warmup)")
    parser.add_argument("--no-warmup", action="store_true",
                        help="time the pass right after the FLOP-counting one (2 passes per part instead of 3: the "
                             "full-size config on a CPU)")
    args = parser.parse_args(argv)
    if args.batch < 1 or args.seeds < 1:
        parser.error("--batch and --seeds must be positive")
    _check_projection_args(parser, args)
    if args.json is not None:
        from ..fileio import check_output_file

        check_output_file(args.json, kinds=("JSON",), force=args.force, option="--json")
    try:
        overrides = {**(tiny_overrides() if args.tiny else {}), **parse_overrides(args.overrides)}
        if torch.device(args.device).type == "cpu":
            overrides.setdefault("autocast_dtype", None)  # bf16 autocast is a CUDA setting of the agent
        from ..fileio import atomic_write_text

        def save_partial(partial: Dict[str, Any]) -> None:
            if args.json is not None:
                atomic_write_text(args.json, json.dumps(partial, indent=1) + "\n")

        warmup: Any = "single" if args.single_pass else not args.no_warmup
        result = profile_config(overrides, args.batch, args.seeds, args.device, args.peak_tflops, warmup=warmup,
                                compare_checkpointing=args.compare_checkpointing, on_part=save_partial)
        result["complete"] = True
    except (ValueError, TypeError) as error:
        print(f"wajepa profile: error: {error}", file=sys.stderr)
        return 2
    peak = result["peak_bf16_tflops"] or args.projection_peak_tflops
    projected = projections(result, args.mfu, peak, args.stage1_clips, args.memory_gb)
    result["projections"] = projected
    print(format_report(result, projected))
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(profile_cli())
