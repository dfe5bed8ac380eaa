"""Forward time of our V-JEPA 2 encoder against Hugging Face transformers' VJEPA2 encoder (independent reference).

Both models get the same random weights (HF's, mapped by our converter) and the same square crop-size input, where
HF is exact; the script checks the outputs agree, then times interleaved forwards and
prints the median of each and the ratio ours / reference (goal <= 1.0), plus which SDPA kernel ran.

    python scripts/bench_encoder.py                       # CPU default, < 1 minute
    python scripts/bench_encoder.py --device cuda --dtype bf16 --embed-dim 1024 --depth 24 --heads 16 \
        --batch 4 --frames 16 --size 256                  # ViT-L on a GPU
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable, List

import torch

from navsim_wajepa.model.checkpoint import convert_hf_state_dict
from navsim_wajepa.model.encoder import VJEPA2Encoder


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--embed-dim", type=int, default=384)
    parser.add_argument("--depth", type=int, default=4)
    parser.add_argument("--heads", type=int, default=6)
    parser.add_argument("--batch", type=int, default=2)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--size", type=int, default=128, help="square side = HF crop_size")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32", help="bf16 = autocast")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: leave torch's default)")
    return parser.parse_args()


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def sdpa_kernels(run: Callable[[], torch.Tensor], device: torch.device) -> List[str]:
    """Names of the attention kernels a forward dispatches to (profiler op names)."""
    activities = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        activities.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=activities) as profiler:
        run()
        synchronize(device)
    names = {event.key for event in profiler.key_averages()}
    attention = sorted(n for n in names if "scaled_dot_product" in n or "flash" in n or "efficient_attention" in n)
    return [n for n in attention if n != "aten::scaled_dot_product_attention"] or attention


def main() -> None:
    args = parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    import transformers

    device = torch.device(args.device)
    config = transformers.VJEPA2Config(
        hidden_size=args.embed_dim,
        num_hidden_layers=args.depth,
        num_attention_heads=args.heads,
        crop_size=args.size,
        frames_per_clip=args.frames,
        pred_hidden_size=32,
        pred_num_attention_heads=2,
        pred_num_hidden_layers=1,
        attn_implementation="sdpa",
    )
    torch.manual_seed(0)
    reference = transformers.VJEPA2Model(config).eval().to(device)
    ours = VJEPA2Encoder(args.embed_dim, args.depth, args.heads).eval()
    ours.load_state_dict(convert_hf_state_dict(reference.state_dict()), strict=True)
    ours.to(device)

    x = torch.randn(args.batch, 3, args.frames, args.size, args.size, device=device)
    x_hf = x.permute(0, 2, 1, 3, 4)  # HF takes [B, T, C, H, W]; its internal permute gives back contiguous x
    autocast_dtype = torch.bfloat16 if args.dtype == "bf16" else None

    def run_ours() -> torch.Tensor:
        with torch.no_grad(), torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
            return ours(x)

    def run_reference() -> torch.Tensor:
        with torch.no_grad(), torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
            return reference.encoder(pixel_values_videos=x_hf).last_hidden_state

    difference = (run_ours().float() - run_reference().float()).abs().max().item()
    times = {"ours": [], "reference": []}
    for _ in range(args.repeats):  # interleaved, so drifts in machine load hit both alike
        for name, run in (("ours", run_ours), ("reference", run_reference)):
            synchronize(device)
            start = time.perf_counter()
            run()
            synchronize(device)
            times[name].append(time.perf_counter() - start)

    tokens = (args.frames // 2) * (args.size // 16) ** 2
    median_ours = statistics.median(times["ours"])
    median_reference = statistics.median(times["reference"])
    print(
        f"config: D={args.embed_dim} depth={args.depth} heads={args.heads} input [{args.batch}, 3, {args.frames}, "
        f"{args.size}, {args.size}] ({tokens} tokens/sample) device={device} dtype={args.dtype} "
        f"threads={torch.get_num_threads()} torch={torch.__version__} transformers={transformers.__version__}"
    )
    note = "  (bf16: we compute RoPE angles in fp32, HF in bf16, so a bf16-level gap is expected)"
    print(f"max |ours - reference| = {difference:.2e}{note if autocast_dtype is not None else ''}")
    print(f"ours      median {median_ours * 1e3:9.2f} ms over {args.repeats} repeats")
    print(f"reference median {median_reference * 1e3:9.2f} ms (HF VJEPA2 encoder, attn_implementation=sdpa)")
    print(f"ratio ours/reference = {median_ours / median_reference:.3f}  (goal <= 1.0)")
    print(f"SDPA kernels, ours:      {', '.join(sdpa_kernels(run_ours, device))}")
    print(f"SDPA kernels, reference: {', '.join(sdpa_kernels(run_reference, device))}")


if __name__ == "__main__":
    main()
