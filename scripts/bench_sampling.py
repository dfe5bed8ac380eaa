#!/usr/bin/env python
"""Cost of 10 seeds vs 1 seed for ``WAJEPAAgent.sample_trajectories``, in one run.

The history is encoded once per scene and the seeds are a batch axis of the predictor, whose
causal context keys/values are computed once and reused over all steps and seeds (DESIGN.md
5.3, 5.4). Printed: median time per call for 1 and for S seeds, the ratio (S seeds cost / 1
seed cost; S independent runs would cost S), and the reference of running the S seeds one by
one, all on the same inputs and machine.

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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--scenes", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default=None, help="autocast dtype on CUDA, e.g. bfloat16")
    args = parser.parse_args(argv)
    cfg = WAJEPAAgentConfig(activation_checkpointing=False, autocast_dtype=args.dtype, **PRESETS[args.preset])
    agent = WAJEPAAgent(TrajectorySampling(time_horizon=4, interval_length=0.5), cfg, checkpoint_path="<bench>")
    agent = agent.to(args.device).eval()
    h, w = cfg.image_size
    g = torch.Generator().manual_seed(0)
    features = {
        "cameras": torch.randint(0, 256, (args.scenes, len(cfg.cameras), cfg.history_frames, 3, h, w),
                                 dtype=torch.uint8, generator=g),
        "ego_state": torch.randn(args.scenes, 8, generator=g),
        "history_actions": torch.randn(args.scenes, cfg.history_frames, 3, generator=g),
    }
    seeds = list(range(args.seeds))
    one = timed(lambda: agent.sample_trajectories(features, seeds[:1]), args.repeat)
    many = timed(lambda: agent.sample_trajectories(features, seeds), args.repeat)
    sequential = timed(lambda: [agent.sample_trajectories(features, [s]) for s in seeds], max(1, args.repeat // 2))
    print(f"preset {args.preset}, {args.scenes} scenes, device {args.device}, torch threads {torch.get_num_threads()}")
    print(f"1 seed:               {one * 1e3:9.1f} ms")
    print(f"{args.seeds} seeds, batched:    {many * 1e3:9.1f} ms  -> {many / one:.2f}x the cost of 1 seed")
    print(f"{args.seeds} seeds, one by one: {sequential * 1e3:9.1f} ms  -> {sequential / one:.2f}x "
          f"(batched is {sequential / many:.2f}x faster)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
