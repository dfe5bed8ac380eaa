#!/usr/bin/env python
"""Sampling and training-step cost of the full-joint default against the causal speed variant, and
of 10 seeds against 1, all in one run on the same inputs and machine.

Full joint attention (the paper's MMDiT, the default): the context is a flow-time-modulated stream, so
its keys/values change with the flow time and are recomputed at every sampling step. Causal context
(``causal_context=true``, ``wa_jepa_agent_causal``): the context attends only to itself and is not
modulated, so its keys/values are computed once per scene and reused over the 4 steps and all seeds.
Printed per design: median time of 1 seed, of S seeds as a batch and of S seeds one by one, and of
one training step (forward + backward, no optimiser); then the causal variant's speed-up.

    python scripts/bench_sampling.py                       # small CPU config
    python scripts/bench_sampling.py --preset paper --device cuda --dtype bfloat16
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from navsim_wajepa.agent.agent import WAJEPAAgent
from navsim_wajepa.agent.config import WAJEPAAgentConfig
from navsim_wajepa.devkit import TrajectorySampling

PRESETS = {
    "tiny": dict(encoder_arch="vit_tiny", image_size=(64, 128), predictor_width=64, predictor_depth=2, predictor_heads=4),
    "small": dict(encoder_arch="vit_tiny", image_size=(128, 256), predictor_width=192, predictor_depth=4,
                  predictor_heads=6),
    "paper": dict(),  # ViT-L/16, 256x512, predictor 768 x 12
}


def timed(fn, repeat: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(cfg: WAJEPAAgentConfig, features, args) -> dict:
    # no checkpoint path: the training modules (EMA target encoder) are built too, for the training step
    agent = WAJEPAAgent(TrajectorySampling(time_horizon=4, interval_length=0.5), cfg)
    agent = agent.to(args.device).eval()
    seeds = list(range(args.seeds))
    out = {
        "one": timed(lambda: agent.sample_trajectories(features, seeds[:1]), args.repeat),
        "many": timed(lambda: agent.sample_trajectories(features, seeds), args.repeat),
        "sequential": timed(lambda: [agent.sample_trajectories(features, [s]) for s in seeds], max(1, args.repeat // 2)),
    }
    targets = {"trajectory": torch.randn(features["ego_state"].shape[0], 8, 3, device=args.device),
               "future_cameras": features["future_cameras"]}

    def train_step():
        agent.zero_grad(set_to_none=True)
        agent.compute_loss(features, targets, agent.forward(features)).backward()

    agent.train()
    out["train"] = timed(train_step, args.repeat)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default=None, help="autocast dtype on CUDA, e.g. bfloat16")
    args = parser.parse_args(argv)
    base = dict(activation_checkpointing=False, autocast_dtype=args.dtype, **PRESETS[args.preset])
    cfg = WAJEPAAgentConfig(**base)
    h, w = cfg.image_size
    g = torch.Generator().manual_seed(0)

    def frames(n):
        return torch.randint(0, 256, (args.scenes, len(cfg.cameras), n, 3, h, w), dtype=torch.uint8, generator=g)

    features = {"cameras": frames(cfg.history_frames), "future_cameras": frames(cfg.future_frames),
                "ego_state": torch.randn(args.scenes, 8, generator=g),
                "history_actions": torch.randn(args.scenes, cfg.history_frames, 3, generator=g)}
    features = {k: v.to(args.device) for k, v in features.items()}
    print(f"preset {args.preset}, {args.scenes} scenes, device {args.device}, torch threads {torch.get_num_threads()}")
    results = {}
    for name, causal in (("full joint (default)", False), ("causal context", True)):
        r = results[name] = measure(WAJEPAAgentConfig(**base, causal_context=causal), features, args)
        print(f"\n{name}")
        print(f"  1 seed:               {r['one'] * 1e3:9.1f} ms")
        print(f"  {args.seeds} seeds, batched:    {r['many'] * 1e3:9.1f} ms  -> {r['many'] / r['one']:.2f}x the cost of 1 seed")
        print(f"  {args.seeds} seeds, one by one: {r['sequential'] * 1e3:9.1f} ms  -> {r['sequential'] / r['one']:.2f}x "
              f"(batched is {r['sequential'] / r['many']:.2f}x faster)")
        print(f"  training step:        {r['train'] * 1e3:9.1f} ms  (forward + backward, {args.scenes} scenes)")
    full, causal = results["full joint (default)"], results["causal context"]
    print(f"\ncausal speed-up over full joint: {full['many'] / causal['many']:.2f}x for {args.seeds} batched seeds, "
          f"{full['one'] / causal['one']:.2f}x for 1 seed, {full['train'] / causal['train']:.2f}x per training step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
