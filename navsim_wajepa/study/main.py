"""``wajepa study`` (``python scripts/run_study.py``): runs the study of ``study.run`` and writes its
outputs (``study.report``), with NAVSIM's PDMS where asked (``study.pdms``)."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import torch

from ..fileio import check_output_dir, folder_lock
from .cells import StudyStateError
from .curves import curve_steps
from .protocol import OPEN_LOOP_NOISE, PLANNER_KEYS, StudySettings, planner
from .run import StudyRunner

STUDY_LOCK = "study.lock"  # in the study's folder, while a run of ``wajepa study`` writes it


def run_study(out_dir: Path, settings: StudySettings, progress: bool = True, pdms: bool = False,
              pdms_seeds: Optional[Sequence[int]] = None, resume: bool = False, jobs: int = 1,
              keep_curve_checkpoints: bool = False, stage1_only: bool = False) -> Dict[str, Any]:
    """The whole study (``stage1_only``: its Stage-1 cells alone); writes its outputs into ``out_dir`` and
    returns the results dict. The folder is locked while it runs (``STUDY_LOCK``): a second study in the same
    folder stops with ``FolderInUseError`` before it touches a cell."""
    from . import report

    runner = StudyRunner(out_dir, settings, progress, resume=resume, jobs=jobs, keep_curve_checkpoints=keep_curve_checkpoints)
    runner.check_state()  # a refused folder is left as it was, without a lock file
    with folder_lock(out_dir, "wajepa study", Path(out_dir) / STUDY_LOCK):
        results = runner.run(kinds=("stage1",) if stage1_only else None)
        if pdms:
            from .pdms import pdms_goals, score_planners

            t = time.time()
            results["pdms"] = score_planners(runner, seeds=pdms_seeds or settings.sampling_seeds)
            results["goals"] = results["goals"] + pdms_goals(results["pdms"]["planners"])
            results["timings_s"]["pdms"] = round(time.time() - t, 1)
            results["timings_s"]["total"] = round(results["timings_s"]["total"] + results["timings_s"]["pdms"], 1)
        results["plots"] = report.write_plots(Path(out_dir), results, runner)
        report.write_outputs(Path(out_dir), results)
    return results


def _integers(parser: argparse.ArgumentParser, option: str, text: str) -> tuple:
    """Comma-separated distinct non-negative integers (seeds), or a usage error naming ``option``."""
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        values = ()
    if not values or min(values) < 0 or len(set(values)) != len(values):
        parser.error(f"{option}: expected comma-separated distinct non-negative integers, got {text!r}")
    return values


STAGE1_OPTIM_KEYS = ("lr_encoder", "lr_scene_projector", "lr_predictor", "weight_decay", "warmup_steps", "min_lr_ratio")


def _setting_value(text: str, raw: str) -> Any:
    """A ``--set`` value: a number where it reads as one (YAML 1.1 would keep ``3e-3`` a string), else YAML."""
    import yaml

    for kind in (int, float):
        try:
            return kind(raw)
        except ValueError:
            pass
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as error:
        raise ValueError(f"--set {text!r}: the value {raw!r} is not YAML ({' '.join(str(error).split())})") from None
    if value is None:
        raise ValueError(f"--set {text!r}: expected a value after '='")
    return value


def apply_setting(settings: StudySettings, text: str) -> StudySettings:
    """``settings`` with one ``--set`` applied: ``agent.KEY=VALUE`` (a ``WAJEPAAgentConfig`` field of the
    toy configuration every WA-JEPA variant shares, e.g. ``agent.lr_encoder=3e-3`` or
    ``agent.encoder_overrides.patch_size=8``) or ``stage1_optim.KEY=VALUE`` (Stage 1's optimiser). The
    value is read as YAML (``8``, ``3e-3``, ``true``, ``[1, 2]``). A ``ValueError`` names what was wrong."""
    import dataclasses

    from ..agent.config import WAJEPAAgentConfig

    path, sep, raw = text.partition("=")
    keys = path.strip().split(".")
    if not sep or len(keys) < 2 or not all(keys):
        raise ValueError(f"--set {text!r}: expected agent.KEY=VALUE or stage1_optim.KEY=VALUE")
    group, key = keys[0], keys[1]
    if group == "agent":
        fixed = {"image_size": "the study's image size is StudySettings.image_size", "total_steps": "use --stage2-steps",
                 "stage1_checkpoint": "the study sets it per cell", "action_mean": "the study computes it",
                 "action_std": "the study computes it"}
        if key in fixed:
            raise ValueError(f"--set {text!r}: agent.{key} is not settable here ({fixed[key]})")
        settable = {f.name for f in dataclasses.fields(WAJEPAAgentConfig) if f.init} - set(fixed)
        nested = {"encoder_overrides"}
    elif group == "stage1_optim":
        settable, nested = set(STAGE1_OPTIM_KEYS), set()
    else:
        raise ValueError(f"--set {text!r}: expected agent.KEY=VALUE or stage1_optim.KEY=VALUE, got group {group!r}")
    if key not in settable:
        raise ValueError(f"--set {text!r}: {group}.{key} is not a setting; choose from {', '.join(sorted(settable))}")
    if len(keys) > 3 or (len(keys) == 3 and key not in nested):
        raise ValueError(f"--set {text!r}: only {', '.join(f'{group}.{n}.KEY' for n in sorted(nested)) or 'GROUP.KEY'} "
                         "takes a key inside it")
    value = _setting_value(text, raw)
    default = (getattr(settings, group).get(key) if key in getattr(settings, group) else
               {f.name: f.default for f in dataclasses.fields(WAJEPAAgentConfig)}.get(key))
    numeric = isinstance(default, (int, float)) and not isinstance(default, bool)
    if len(keys) == 2 and numeric and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise ValueError(f"--set {text!r}: {group}.{key} is a number (default {default}), got {raw!r}")
    tree = dict(getattr(settings, group))
    if len(keys) == 3:  # e.g. agent.encoder_overrides.patch_size
        tree[key] = {**(tree.get(key) or {}), keys[2]: value}
    else:
        tree[key] = value
    if group == "agent":  # the agent's own checks, now rather than in a cell an hour later
        try:
            WAJEPAAgentConfig(**{**tree, "image_size": settings.image_size})
        except (TypeError, ValueError) as error:
            raise ValueError(f"--set {text!r}: {error}") from None
        patch = (tree.get("encoder_overrides") or {}).get("patch_size")
        if patch is not None and (not isinstance(patch, int) or patch < 1
                                  or any(size % patch for size in settings.image_size)):
            raise ValueError(f"--set {text!r}: patch_size must be a positive integer dividing the study's image size "
                             f"{tuple(settings.image_size)}, got {patch!r}")
    return settings.with_overrides(**{group: tree})


def study_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="wajepa study", description="Does WA-JEPA learn to drive from its cameras? The toy-scale study of the paper's claims.")
    parser.add_argument("--out", type=Path, default=Path("wajepa_study"), help="output folder (default ./wajepa_study)")
    parser.add_argument("--quick", action="store_true", help="the same protocol on a small world, short training (minutes)")
    parser.add_argument("--planners", default=",".join(PLANNER_KEYS), help=f"comma-separated subset of {','.join(PLANNER_KEYS)}")
    parser.add_argument("--training-seeds", default=None, help="comma-separated training seeds (default 0,1,2; quick 0,1)")
    parser.add_argument("--pdms", action="store_true", help="also score with NAVSIM's own scorer (needs the NAVSIM devkit)")
    parser.add_argument("--pdms-seeds", default=None, help="sampling seeds scored by NAVSIM (default: all sampling seeds)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads in all (default: the CPU count, at most 4)")
    parser.add_argument("--jobs", type=int, default=None,
                        help="cells run at a time, each in its own process with threads/jobs torch threads (default: "
                             "--threads, i.e. one thread per cell: 1.7x the throughput of one 2-thread process on 2 cores)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the study in --out: done cells are kept, interrupted ones are redone")
    parser.add_argument("--curve", default=None, metavar="STEPS",
                        help="learning curve: held-out metrics at these Stage-2 steps, e.g. 250,500,1000,2000")
    parser.add_argument("--mlp-curve", default=None, metavar="STEPS", help="the MLPs' curve steps (default: --curve's)")
    parser.add_argument("--curve-seeds", default=None, metavar="SEEDS",
                        help="sampling seeds each curve point is measured with (default 0; the final evaluation uses "
                             "every sampling seed)")
    parser.add_argument("--open-loop-noise", choices=OPEN_LOOP_NOISE, default=None,
                        help="noise of the open-loop evaluation: 'shared' (default; every held-out scene of seed k draws "
                             "the same noise, as the agent in NAVSIM) or 'per_scene' (each scene its own: the same "
                             "expected error, measured with far less variance)")
    parser.add_argument("--train-logs", type=int, default=None, metavar="N",
                        help="training logs of the study's world (default 36; quick 6); the held-out logs stay the same")
    parser.add_argument("--probe-steps", type=int, default=None, metavar="N",
                        help="optimiser steps of the frozen-feature probe (default 400; 0: no probe cells)")
    parser.add_argument("--stage1-curve", default=None, metavar="STEPS",
                        help="Stage-1 curve: the Stage-1 loss on held-out clips at these Stage-1 steps")
    parser.add_argument("--stage1-only", action="store_true",
                        help="run the Stage-1 cells alone (with --stage1-curve: the run that sets the Stage-1 budget)")
    parser.add_argument("--keep-curve-checkpoints", action="store_true", help="save a checkpoint at every curve point")
    for name in ("stage1", "stage2", "mlp"):
        parser.add_argument(f"--{name}-steps", type=int, default=None, help=f"{name} training budget in optimiser steps")
    parser.add_argument("--set", action="append", default=[], metavar="GROUP.KEY=VALUE",
                        help="change the toy configuration every WA-JEPA variant shares (repeatable): agent.KEY=VALUE "
                             "(e.g. agent.encoder_overrides.patch_size=8, agent.lr_encoder=3e-3) or "
                             "stage1_optim.KEY=VALUE; recorded in results.json and in every cell's fingerprint")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    check_output_dir(args.out)
    threads = args.threads if args.threads is not None else max(1, min(os.cpu_count() or 1, 4))
    jobs = args.jobs if args.jobs is not None else threads
    if threads < 1 or jobs < 1:
        parser.error(f"--threads and --jobs must be positive, got {threads} and {jobs}")
    torch.set_num_threads(threads)
    settings = StudySettings.quick() if args.quick else StudySettings.full()
    try:
        for text in args.set:
            settings = apply_setting(settings, text)
    except ValueError as error:
        parser.error(str(error))
    budgets = {f"{n}_steps": getattr(args, f"{n}_steps") for n in ("stage1", "stage2", "mlp")}
    if any(v is not None and v < 1 for v in budgets.values()):
        parser.error(f"--stage1-steps, --stage2-steps and --mlp-steps must be positive, got {budgets}")
    try:
        curves = {}
        if args.curve:
            curves["curve"] = curve_steps(args.curve)
        if args.stage1_curve:
            curves["stage1_curve"] = curve_steps(args.stage1_curve, "--stage1-curve")
        mlp_text = args.mlp_curve or args.curve
        if mlp_text:
            mlp_budget = budgets["mlp_steps"] or settings.mlp_steps
            option = "--mlp-curve" if args.mlp_curve else "--curve"
            curves["mlp_curve"] = tuple(s for s in curve_steps(mlp_text, option) if args.mlp_curve or s <= mlp_budget)
        settings = settings.with_overrides(**{k: v for k, v in budgets.items() if v is not None}, **curves)
    except ValueError as error:
        parser.error(str(error))
    keys = tuple(k for k in args.planners.split(",") if k)
    try:
        for k in keys:
            planner(k)  # a clear error for an unknown name
    except ValueError as error:
        parser.error(f"--planners: {error}")
    settings = settings.with_overrides(planners=keys)
    if args.training_seeds:
        settings = settings.with_overrides(training_seeds=_integers(parser, "--training-seeds", args.training_seeds))
    if args.curve_seeds:
        settings = settings.with_overrides(curve_seeds=_integers(parser, "--curve-seeds", args.curve_seeds))
    try:
        if args.open_loop_noise:
            settings = settings.with_overrides(open_loop_noise=args.open_loop_noise)
        if args.train_logs is not None:
            settings = settings.with_overrides(train_logs=args.train_logs)
        if args.probe_steps is not None:
            settings = settings.with_overrides(probe_steps=args.probe_steps)
    except ValueError as error:
        parser.error(str(error))
    if args.stage1_only and (args.pdms or not any(planner(k).stage1 is not None for k in keys)):
        parser.error("--stage1-only: runs no planner, so no --pdms; and needs a planner with a Stage 1 in --planners "
                     "(e.g. --planners wajepa)")
    if args.pdms:
        from ..devkit import HAVE_NAVSIM

        if not HAVE_NAVSIM:
            parser.error("--pdms needs the NAVSIM devkit (see the README's install section); without it, leave --pdms out")
    pdms_seeds = _integers(parser, "--pdms-seeds", args.pdms_seeds) if args.pdms_seeds else None
    try:
        results = run_study(args.out, settings, progress=not args.no_progress, pdms=args.pdms, pdms_seeds=pdms_seeds,
                            resume=args.resume, jobs=jobs, keep_curve_checkpoints=args.keep_curve_checkpoints,
                            stage1_only=args.stage1_only)
    except StudyStateError as error:
        print(f"wajepa study: {error}", file=sys.stderr)
        return 2
    print()
    print(results["table"])
    print()
    print(f"results.json, results.md and the plots are in {args.out.resolve()} ({results['timings_s']['total']} s)")
    return 0



__all__ = ["apply_setting", "run_study", "study_cli"]
