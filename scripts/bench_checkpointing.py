"""What activation checkpointing saves, for the encoder and the predictor separately: one Stage-2 forward and
backward pass with checkpointing off (the reference), in the encoder only, in the predictor only, and in both,
measured in the same run on the same model, weights and batch (``navsim_wajepa.eval.checkpointing``).

Per setting: the activations held for the backward pass (exact bytes, any device), the peak allocated during
the pass, the wall time, each with its ratio to the reference.

    python scripts/bench_checkpointing.py --tiny                     # CPU-sized config, seconds
    python scripts/bench_checkpointing.py image_size=[128,256]       # the paper's model at 1/4 of the tokens
    python scripts/bench_checkpointing.py --device cuda --json ckpt.json   # the paper's config on a GPU

``--json`` is rewritten after each setting, so an interrupted run keeps what it measured.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict

import torch

from navsim_wajepa.eval.checkpointing import SETTINGS, checkpointing_savings, format_table
from navsim_wajepa.eval.profile import parse_overrides, tiny_overrides
from navsim_wajepa.fileio import atomic_write_text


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


def main() -> int:
    args = parse_args()
    device = torch.device(args.device)
    overrides: Dict[str, Any] = {**(tiny_overrides() if args.tiny else {}), **parse_overrides(args.overrides)}
    if device.type == "cpu":
        overrides.setdefault("autocast_dtype", None)  # fp32 on the CPU, as `wajepa profile`

    def report(partial: Dict[str, Any]) -> None:
        name, row = list(partial["settings"].items())[-1]
        print(f"{name}: {json.dumps(row)}", flush=True)
        if args.json is not None:
            atomic_write_text(args.json, json.dumps(partial, indent=1) + "\n")

    settings = [n.strip() for n in args.settings.split(",") if n.strip()]
    try:
        result = checkpointing_savings(overrides, device, args.batch, settings, args.warmup, on_setting=report)
    except (ValueError, TypeError) as error:
        print(f"bench_checkpointing: error: {error}", file=sys.stderr)
        return 2
    header = {k: v for k, v in result.items() if k != "settings"}
    print(f"# activation checkpointing, Stage-2 forward + backward: {json.dumps(header)}")
    print(format_table(result["settings"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
