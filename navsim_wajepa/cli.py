"""The ``wajepa`` command line.

Each sub-command lives next to the code it drives and is imported only when it runs, so
``wajepa --help`` stays fast and a missing optional dependency only affects its own command.
Every target is a function ``f(argv: list[str]) -> int`` that parses its own arguments; a
``fileio.UsageError`` it raises (a bad argument, input or output path) is printed as
``wajepa COMMAND: error: ...`` with exit code 2, without a traceback.
"""

from __future__ import annotations

import importlib
import sys
from typing import Dict, List, Optional, Tuple

# name -> (module:function, one-line help)
COMMANDS: Dict[str, Tuple[str, str]] = {
    "make-world": ("navsim_wajepa.world.write:make_world_cli", "write a synthetic OpenScene-format world"),
    "pretrain": ("navsim_wajepa.train.pretrain:pretrain_cli", "Stage-1 hybrid future-masked pre-training"),
    "action-stats": ("navsim_wajepa.agent.normalization:action_stats_cli", "compute trajectory normalisation statistics"),
    "check-data": ("navsim_wajepa.data.check:check_data_cli", "pre-flight check of an OpenScene/NAVSIM data tree (no pickle runs)"),
    "score": ("navsim_wajepa.scoring.cli:score_cli", "10-seed NAVSIM scoring through NAVSIM's evaluator"),
    "stats": ("navsim_wajepa.scoring.score_csv:stats_cli", "seed statistics of NAVSIM score CSVs"),
    "demo": ("navsim_wajepa.demo:demo_cli", "the whole pipeline on the embedded synthetic world (CPU)"),
    "study": ("navsim_wajepa.study.main:study_cli", "does it learn from its cameras? the toy-scale study of the paper's claims"),
    "footprint": ("navsim_wajepa.study.footprint:footprint_cli", "pixels a study's people take at the model's image size, and whom the plans hit"),
    "hugsim-stats": ("navsim_wajepa.closed_loop.hugsim_stats:hugsim_stats_cli", "HD-Score tables of HUGSIM closed-loop results"),
    "closed-loop": ("navsim_wajepa.closed_loop.drive:closed_loop_cli", "closed loop on the synthetic world, HUGSIM's protocol and HD-Score"),
    "profile": ("navsim_wajepa.eval.profile:profile_cli", "FLOPs, memory, time and GPU-hour projections of an agent config"),
    "navsim-searchpath": ("navsim_wajepa.searchpath:searchpath_cli", "print the hydra.searchpath override for NAVSIM"),
    "doctor": ("navsim_wajepa.doctor:doctor_cli", "which devkits, versions, data roots, maps, torch/CUDA and simplejpeg were found"),
}


def _usage() -> str:
    lines = ["usage: wajepa [--version] COMMAND [ARGS...]", "", "commands:"]
    width = max(len(name) for name in COMMANDS)
    for name, (_, help_text) in COMMANDS.items():
        lines.append(f"  {name.ljust(width)}  {help_text}")
    lines.append("")
    lines.append("Run 'wajepa COMMAND --help' for the options of one command.")
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        from .doctor import version_line

        print(version_line())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"wajepa: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, func_name = COMMANDS[name][0].split(":")
    func = getattr(importlib.import_module(module_name), func_name)
    from .fileio import UsageError

    try:
        return int(func(rest) or 0)
    except UsageError as error:  # a bad argument or path, named by the message: no traceback
        print(f"wajepa {name}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
