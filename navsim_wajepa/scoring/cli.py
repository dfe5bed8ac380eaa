"""``wajepa score --out DIR [options] <NAVSIM overrides>`` (docs/scoring.md)."""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from ..fileio import check_output_dir
from .errors import DevkitMissingError, ScoringError, require_devkit
from .identity import check_identity, check_scored_tokens, run_identity, split_token_count
from .navsim_runner import (
    NAVSIM_MAIN_MODULES,
    PROTOCOLS,
    append_failed_rows,
    check_metric_cache,
    compose_navsim_config,
    detect_epdms_variant,
    detect_protocol,
    navsim_commit,
    navsim_source_root,
    resolved_config_value,
    run_navsim_main,
    scoring_overrides,
    split_name,
    without_failed_tokens_overrides,
)
from .plan import (
    FAILURES_FILE,
    SPLIT_TOKENS_FILE,
    SUBMISSION_FILE,
    SUMMARY_STEM,
    execute_plan,
    find_seed_csv,
    plan_seeds,
    seed_dir,
    write_seed_metadata,
    write_summary,
)
from .sampling import SamplingOptions, compute_trajectories_with_devkit, distinct_seeds
from .score_csv import sidecar_path
from .submission import TeamInfo

logger = logging.getLogger(__name__)


@dataclass
class ScoreOptions:
    """Everything ``wajepa score`` takes besides NAVSIM's overrides (the options of the same names)."""

    out: Path
    seeds: Optional[List[int]] = None  # None: the agent config's eval_seeds
    protocol: str = "auto"
    with_filter_off: bool = False
    epdms_variant: str = "auto"
    trajectories_only: bool = False
    overwrite: bool = False
    resume: bool = False
    allow_missing_tokens: bool = False
    quiet_navsim: bool = False
    sampling: SamplingOptions = field(default_factory=SamplingOptions)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ScoreOptions:
        team = TeamInfo(args.team_name, args.authors, args.email, args.institution, args.country)
        sampling = SamplingOptions(device=args.device, batch_size=args.batch_size, loader_workers=args.loader_workers,
                                   save_every=args.save_every, progress=not args.no_progress,
                                   fail_fast=args.fail_fast, team=team)
        return cls(out=Path(args.out), seeds=args.seeds, protocol=args.protocol, with_filter_off=args.with_filter_off,
                   epdms_variant=args.epdms_variant, trajectories_only=args.trajectories_only,
                   overwrite=args.overwrite, resume=args.resume, allow_missing_tokens=args.allow_missing_tokens,
                   quiet_navsim=args.quiet_navsim, sampling=sampling)


def parse_seeds(text: str) -> List[int]:
    """``"0-4,7"`` -> ``[0, 1, 2, 3, 4, 7]`` (non-negative seeds)."""
    seeds: List[int] = []
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not match:
            raise argparse.ArgumentTypeError(f"--seeds: {part!r} is not a non-negative integer or a range a-b")
        low = int(match.group(1))
        high = int(match.group(2)) if match.group(2) is not None else low
        if high < low:
            raise argparse.ArgumentTypeError(f"--seeds: the range {part.strip()!r} is empty (write it low-high, e.g. {high}-{low})")
        seeds.extend(range(low, high + 1))
    if not distinct_seeds(seeds):
        raise argparse.ArgumentTypeError(f"--seeds must list distinct seeds, got {text!r}")
    return seeds


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wajepa score",
        description="Multi-seed NAVSIM scoring of a WA-JEPA checkpoint through NAVSIM's own evaluator. "
        "Options below; every other argument is a NAVSIM hydra override, as for run_pdm_score*.py, e.g. "
        "train_test_split=navtest metric_cache_path=... agent=wa_jepa_agent agent.checkpoint_path=... "
        "experiment_name=... worker=single_machine_thread_pool synthetic_sensor_path=... synthetic_scenes_path=...",
    )
    parser.add_argument("--out", required=True, help="output folder: seed_<k>/{submission.pkl, <timestamp>.csv}, summary.md")
    parser.add_argument("--seeds", type=parse_seeds, default=None,
                        help="comma-separated seeds or ranges, e.g. 0,1,2 or 0-9 (default: the agent config's "
                        "eval_seeds, 0..9)")
    parser.add_argument("--batch-size", type=int, default=16, help="scenes per batched sampling pass (default 16)")
    parser.add_argument("--device", default="auto", help="device of the agent: auto | cpu | cuda | cuda:1 ... (default auto)")
    parser.add_argument("--loader-workers", type=int, default=4, help="DataLoader workers reading scenes (default 4)")
    parser.add_argument("--save-every", type=int, default=25,
                        help="checkpoint sampled trajectories every N batches for resuming (0: never; default 25)")
    parser.add_argument("--protocol", choices=("auto", *PROTOCOLS), default="auto",
                        help="NAVSIM scoring main: one-stage (run_pdm_score_one_stage.py) or two-stage "
                        "(run_pdm_score.py); auto picks from the split (default)")
    parser.add_argument("--with-filter-off", action="store_true",
                        help="also score every seed with scorer.config.human_penalty_filter=false (seed_<k>/filter_off/)")
    parser.add_argument("--epdms-variant", choices=("auto", "EPDMS", "EPDMS*"), default="auto",
                        help="label of the evaluator: EPDMS (>= 359c7f7) or EPDMS* (before the human-filter fix); "
                        "auto detects it from the installed devkit")
    parser.add_argument("--trajectories-only", action="store_true", help="write the per-seed submission pickles, do not score")
    parser.add_argument("--overwrite", action="store_true",
                        help="the folder holds results of another checkpoint, config, split, metric cache or devkit: "
                        "delete them and score again")
    parser.add_argument("--resume", action="store_true",
                        help="keep the folder's earlier results even though what determines them changed (recorded)")
    parser.add_argument("--allow-missing-tokens", action="store_true",
                        help="summarise even if a CSV lacks some of the split's tokens (a loud warning instead of an error)")
    parser.add_argument("--fail-fast", action="store_true", help="stop at the first token whose input fails to load")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--quiet-navsim", action="store_true", help="do not echo NAVSIM's output (it is always in the log)")
    for name, default in (("team-name", "navsim-wajepa"), ("authors", "navsim-wajepa"), ("email", ""),
                          ("institution", ""), ("country", "")):
        parser.add_argument(f"--{name}", default=default, help=f"submission field (default {default!r})")
    return parser


def parse_score_args(argv: Sequence[str]) -> Tuple[argparse.Namespace, List[str]]:
    parser = _parser()
    args, rest = parser.parse_known_args(list(argv))
    not_overrides = [a for a in rest if "=" not in a and not a.startswith("~")]
    if not_overrides:
        parser.error(f"unrecognized arguments {not_overrides}: options start with --, NAVSIM overrides are key=value")
    unquoted = [a for a in rest if "=" in a.split("=", 1)[-1] and a.split("=", 1)[-1][:1] not in ("'", '"')]
    if unquoted:  # hydra's own message is "mismatched input '=' expecting <EOF>"
        key = unquoted[0].split("=", 1)[0]
        parser.error(f"NAVSIM override {unquoted[0]!r}: its value has an '=', which hydra reads only inside quotes "
                     f"(Lightning names checkpoints epoch=N-step=M.ckpt); write \"{key}='{unquoted[0].split('=', 1)[1]}'\"")
    return args, rest


# overrides that name a file ``wajepa score`` reads: --out must not be one of them
CHECKPOINT_KEYS = ("agent.checkpoint_path", "agent.config.stage1_checkpoint", "metric_cache_path")


def score_cli(argv: Sequence[str]) -> int:
    """``wajepa score --out DIR [options] <NAVSIM overrides>``; see docs/scoring.md."""
    args, overrides = parse_score_args(argv)
    checkpoints = [a.split("=", 1)[1].strip("'\"") for a in overrides if a.split("=", 1)[0].lstrip("+") in CHECKPOINT_KEYS]
    check_output_dir(args.out, inputs=checkpoints)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        require_devkit()
        return score(ScoreOptions.from_args(args), overrides)
    except DevkitMissingError as error:
        print(f"wajepa score: error: {error}", file=sys.stderr)
        return 2
    except ScoringError as error:
        print(f"wajepa score: error: {error}", file=sys.stderr)
        return 1


def score(options: ScoreOptions, overrides: List[str]) -> int:
    """Sample every seed's trajectories, score each seed with NAVSIM, summarise; returns the exit code."""
    from omegaconf import OmegaConf

    cfg = compose_navsim_config(overrides)
    protocol = detect_protocol(cfg) if options.protocol == "auto" else options.protocol
    split = split_name(cfg)
    if (protocol == "two-stage" and not options.trajectories_only
            and OmegaConf.select(cfg, "train_test_split.reactive_all_mapping", default=None) is None):
        raise ScoringError(f"split {split} has no reactive_all_mapping, which NAVSIM's two-stage scoring needs "
                           "(a split without local ground truth?); submit it with NAVSIM's "
                           "run_create_submission_pickle*.py instead (docs/scoring.md)")
    out_dir = Path(options.out).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds = options.seeds
    if seeds is None:
        from ..agent.config import DEFAULT_SEEDS

        seeds = list(OmegaConf.select(cfg, "agent.config.eval_seeds", default=None) or DEFAULT_SEEDS)
    seeds = [int(s) for s in seeds]
    if not distinct_seeds(seeds):
        raise ScoringError(f"--seeds has duplicates: {seeds}")
    if protocol == "v1" and options.with_filter_off:
        raise ScoringError("--with-filter-off: NAVSIM v1 PDMS has no human-penalty filter")
    if options.overwrite and options.resume:
        raise ScoringError("--overwrite and --resume exclude each other")
    metric_cache_path = resolved_config_value(cfg, "metric_cache_path")
    root = navsim_source_root()
    commit = navsim_commit(root)
    identity = run_identity(cfg, overrides, split, protocol, None if options.trajectories_only else metric_cache_path, commit)
    accepted_changes = check_identity(out_dir, identity, options.overwrite, options.resume)
    plan = plan_seeds(out_dir, seeds, with_filter_off=options.with_filter_off)
    print(f"wajepa score: split {split} ({protocol}), seeds {seeds}; to sample: {plan.need_trajectories}, "
          f"to score: {plan.need_scoring}" + (f", filter-off: {plan.need_scoring_filter_off}" if options.with_filter_off else ""))

    if options.trajectories_only:
        if plan.need_trajectories:
            compute_trajectories_with_devkit(cfg, protocol, out_dir, plan.need_trajectories, options.sampling)
        print(f"wajepa score: submission pickles in {out_dir}/seed_<k>/{SUBMISSION_FILE}")
        return 0

    needs_scoring = bool(plan.need_scoring or plan.need_scoring_filter_off)

    def check_cache() -> None:
        """The cache exists, and holds the split's tokens once the trajectory pass has listed them."""
        if needs_scoring:
            record = out_dir / SPLIT_TOKENS_FILE
            check_metric_cache(metric_cache_path, split, json.loads(record.read_text())["stage_one"] if record.is_file() else None)

    check_cache()  # before any sampling: a missing cache fails fast
    variant = detect_epdms_variant(root) if options.epdms_variant == "auto" else options.epdms_variant
    if protocol == "v1":
        variant = None  # v1 PDMS has neither EPDMS variant nor a human-penalty filter
    human_filter = bool(OmegaConf.select(cfg, "scorer.config.human_penalty_filter", default=None))
    module = NAVSIM_MAIN_MODULES[protocol]

    def seed_metadata(seed: int, filter_off: bool) -> Dict[str, Any]:
        """The sidecar of one seed's CSV (filter-off runs score with human_penalty_filter=false)."""
        return {
            "split": split,
            "epdms_variant": variant,
            "seed": seed,
            "navsim_commit": commit,
            "protocol": protocol,
            "navsim_main": module,
            "metric_cache_path": metric_cache_path,
            "submission": str(seed_dir(out_dir, seed) / SUBMISSION_FILE),
            "human_penalty_filter": None if protocol == "v1" else (False if filter_off else human_filter),
            "checkpoint": identity["checkpoint"],
            "split_tokens": split_token_count(out_dir),
            "accepted_changes": accepted_changes,
        }

    def score_seed(seed: int, output_dir: Path, filter_off: bool) -> Path:
        submission = seed_dir(out_dir, seed) / SUBMISSION_FILE
        failures_file = out_dir / FAILURES_FILE
        failed = sorted(json.loads(failures_file.read_text())) if failures_file.is_file() else []
        navsim_overrides = list(overrides)
        if failed:
            if protocol == "two-stage":
                raise ScoringError(f"{len(failed)} token(s) failed to load ({failures_file}); NAVSIM's two-stage scorer "
                                   "cannot score a split with missing stage-one tokens: repair the inputs or drop the "
                                   "tokens from the split, then delete the seed folders and rerun")
            navsim_overrides = without_failed_tokens_overrides(cfg, overrides, out_dir, failed)
        run_navsim_main(module, scoring_overrides(navsim_overrides, submission, output_dir, filter_off),
                        output_dir / "navsim_score.log", echo=not options.quiet_navsim)
        csv = find_seed_csv(output_dir)
        if csv is None:
            raise ScoringError(f"seed {seed}: NAVSIM finished but wrote no CSV in {output_dir}")
        if failed:
            added = append_failed_rows(csv, failed)
            logger.warning("seed %d: %d token(s) that failed to load are recorded as valid=False in %s", seed, added, csv)
        write_seed_metadata(csv, seed_metadata(seed, filter_off))
        return csv

    def compute_trajectories(todo: List[int]) -> None:
        compute_trajectories_with_devkit(cfg, protocol, out_dir, todo, options.sampling)
        check_cache()  # the split's tokens are listed now: a cache of another split is named before NAVSIM runs

    main_csvs, off_csvs = execute_plan(out_dir, plan, compute_trajectories, score_seed)
    check_scored_tokens(out_dir, list(main_csvs) + list(off_csvs), options.allow_missing_tokens)
    # A run interrupted between NAVSIM's CSV and our sidecar leaves a CSV without metadata.
    for filter_off, csvs in ((False, main_csvs), (True, off_csvs)):
        for seed, csv in zip(plan.seeds, csvs):
            if not Path(sidecar_path(str(csv))).is_file():
                write_seed_metadata(csv, seed_metadata(seed, filter_off))
    markdown = write_summary(out_dir, main_csvs, off_csvs)
    print(markdown)
    print(f"wajepa score: per-seed CSVs in {out_dir}/seed_<k>/, summary in {out_dir}/{SUMMARY_STEM}.md and .json")
    return 0
