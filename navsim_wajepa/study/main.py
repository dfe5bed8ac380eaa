"""``wajepa study`` (``python scripts/run_study.py``): runs the study of ``study.run`` and writes its
outputs (``study.report``), with NAVSIM's PDMS where asked (``study.pdms``)."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import torch

from ..fileio import check_output_dir
from .protocol import PLANNER_KEYS, StudySettings, planner
from .run import StudyRunner


def run_study(out_dir: Path, settings: StudySettings, progress: bool = True, pdms: bool = False,
              pdms_seeds: Optional[Sequence[int]] = None) -> Dict[str, Any]:
    """The whole study; writes its outputs into ``out_dir`` and returns the results dict."""
    from . import report

    runner = StudyRunner(out_dir, settings, progress)
    results = runner.run()
    if pdms:
        from .pdms import score_planners

        t = time.time()
        results["pdms"] = score_planners(runner, seeds=pdms_seeds or settings.sampling_seeds)
        results["timings_s"]["pdms"] = round(time.time() - t, 1)
    results["plots"] = report.write_plots(Path(out_dir), results, runner)
    report.write_outputs(Path(out_dir), results)
    return results


def study_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="wajepa study", description="Does WA-JEPA learn to drive from its cameras? The toy-scale study of the paper's claims.")
    parser.add_argument("--out", type=Path, default=Path("wajepa_study"), help="output folder (default ./wajepa_study)")
    parser.add_argument("--quick", action="store_true", help="the same protocol on a small world, short training (minutes)")
    parser.add_argument("--planners", default=",".join(PLANNER_KEYS), help=f"comma-separated subset of {','.join(PLANNER_KEYS)}")
    parser.add_argument("--training-seeds", default=None, help="comma-separated training seeds (default 0,1,2; quick 0,1)")
    parser.add_argument("--pdms", action="store_true", help="also score with NAVSIM's own scorer (needs the NAVSIM devkit)")
    parser.add_argument("--pdms-seeds", default=None, help="sampling seeds scored by NAVSIM (default: all sampling seeds)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: the CPU count, at most 4)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    check_output_dir(args.out)
    torch.set_num_threads(args.threads or max(1, min(os.cpu_count() or 1, 4)))
    settings = StudySettings.quick() if args.quick else StudySettings.full()
    keys = tuple(k for k in args.planners.split(",") if k)
    for k in keys:
        planner(k)  # a clear error for an unknown name
    settings = settings.with_overrides(planners=keys)
    if args.training_seeds:
        settings = settings.with_overrides(training_seeds=tuple(int(v) for v in args.training_seeds.split(",")))
    if args.pdms:
        from ..devkit import HAVE_NAVSIM

        if not HAVE_NAVSIM:
            parser.error("--pdms needs the NAVSIM devkit (see the README's install section); without it, leave --pdms out")
    pdms_seeds = tuple(int(v) for v in args.pdms_seeds.split(",")) if args.pdms_seeds else None
    results = run_study(args.out, settings, progress=not args.no_progress, pdms=args.pdms, pdms_seeds=pdms_seeds)
    print()
    print(results["table"])
    print()
    print(f"results.json, results.md and the plots are in {args.out.resolve()} ({results['timings_s']['total']} s)")
    return 0



__all__ = ["run_study", "study_cli"]
