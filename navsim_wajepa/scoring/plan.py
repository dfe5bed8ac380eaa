"""The output folder of ``wajepa score`` and what is left to do in it.

Layout: ``<out>/seed_<k>/submission.pkl`` and NAVSIM's ``<timestamp>.csv`` (with our
``<csv>.meta.json`` sidecar) per seed, ``seed_<k>/filter_off/`` for the filter-off runs, and
``summary.md`` / ``summary.json`` over the seeds. A seed whose CSV is complete is not scored again;
a seed whose pickle exists is not sampled again.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from ..eval.stats import format_table
from ..fileio import atomic_write_text
from .errors import ScoringError
from .score_csv import ScoreCSVError, read_score_csv, sidecar_path, summarize_score_csvs

logger = logging.getLogger(__name__)

SUBMISSION_FILE = "submission.pkl"
PARTIAL_FILE = "trajectories.partial.pkl"
FAILURES_FILE = "trajectory_failures.json"
IDENTITY_FILE = "run_identity.json"  # what determines this folder's results (checkpoint, config, split, cache, devkit)
SPLIT_TOKENS_FILE = "split_tokens.json"  # the split's stage-one / stage-two tokens, written with the trajectories
FILTER_OFF_DIR = "filter_off"
SUMMARY_STEM = "summary"


def seed_dir(out_dir: Path, seed: int) -> Path:
    return Path(out_dir) / f"seed_{int(seed)}"


def find_seed_csv(directory: Path) -> Optional[Path]:
    """The NAVSIM score CSV of a seed folder (``<timestamp>.csv`` directly inside it), newest
    first if a seed was scored more than once; None if there is none."""
    directory = Path(directory)
    if not directory.is_dir():
        return None
    csvs = sorted((p for p in directory.glob("*.csv") if p.is_file()), key=lambda p: (p.stat().st_mtime, p.name))
    if len(csvs) > 1:
        logger.warning("%s holds %d score CSVs; using the newest, %s", directory, len(csvs), csvs[-1].name)
    return csvs[-1] if csvs else None


@dataclass
class SeedPlan:
    """What is left to do per seed: ``need_trajectories`` (no submission.pkl yet) and
    ``need_scoring`` (no CSV yet, for the main run or for the filter-off run)."""

    seeds: List[int]
    with_filter_off: bool = False
    need_trajectories: List[int] = field(default_factory=list)
    need_scoring: List[int] = field(default_factory=list)
    need_scoring_filter_off: List[int] = field(default_factory=list)
    # the CSVs found while planning, {seed: path}, so that execute_plan does not look again
    csvs: Dict[int, Path] = field(default_factory=dict)
    csvs_filter_off: Dict[int, Path] = field(default_factory=dict)


def complete_seed_csv(directory: Path) -> Optional[Path]:
    """``find_seed_csv``, counting only a CSV that parses as a complete NAVSIM score file (header,
    per-scenario rows, summary row). A CSV cut short (NAVSIM killed while writing it) is renamed to
    ``<name>.incomplete`` so that the seed is scored again."""
    csv = find_seed_csv(directory)
    if csv is None:
        return None
    try:
        read_score_csv(str(csv))
    except ScoreCSVError as error:
        aside = csv.with_name(csv.name + ".incomplete")
        csv.rename(aside)
        logger.warning("%s is not a complete score CSV (%s); moved to %s, the seed is scored again", csv, error, aside.name)
        return complete_seed_csv(directory)
    return csv


def plan_seeds(out_dir: Path, seeds: Sequence[int], with_filter_off: bool = False) -> SeedPlan:
    plan = SeedPlan(seeds=[int(s) for s in seeds], with_filter_off=with_filter_off)
    for seed in plan.seeds:
        directory = seed_dir(out_dir, seed)
        csv = complete_seed_csv(directory)
        off_csv = complete_seed_csv(directory / FILTER_OFF_DIR) if with_filter_off else None
        has_csv, has_off_csv = csv is not None, off_csv is not None
        if has_csv:
            plan.csvs[seed] = csv
        if has_off_csv:
            plan.csvs_filter_off[seed] = off_csv
        needs_scoring = not has_csv or (with_filter_off and not has_off_csv)
        if needs_scoring and not (directory / SUBMISSION_FILE).is_file():
            plan.need_trajectories.append(seed)
        if not has_csv:
            plan.need_scoring.append(seed)
        if with_filter_off and not has_off_csv:
            plan.need_scoring_filter_off.append(seed)
    return plan


def execute_plan(
    out_dir: Path,
    plan: SeedPlan,
    compute_trajectories: Callable[[List[int]], None],
    score_seed: Callable[[int, Path, bool], Path],
) -> Tuple[List[Path], List[Path]]:
    """Run what ``plan`` says is missing and return (main CSVs, filter-off CSVs) of all seeds.

    ``compute_trajectories(seeds)`` must write ``seed_<k>/submission.pkl`` for those seeds (one
    batched pass for all of them); ``score_seed(seed, output_dir, filter_off)`` runs NAVSIM on the
    seed's pickle and returns the CSV it wrote."""
    if plan.need_trajectories:
        compute_trajectories(list(plan.need_trajectories))
        missing = [s for s in plan.need_trajectories if not (seed_dir(out_dir, s) / SUBMISSION_FILE).is_file()]
        if missing:
            raise ScoringError(f"trajectory pass finished without writing submission.pkl for seed(s) {missing}")

    def scored(seed: int, output_dir: Path, filter_off: bool) -> Optional[Path]:
        csv = score_seed(seed, output_dir, filter_off)
        return Path(csv) if csv is not None else find_seed_csv(output_dir)

    found, found_off = dict(plan.csvs), dict(plan.csvs_filter_off)
    for seed in plan.need_scoring:
        found[seed] = scored(seed, seed_dir(out_dir, seed), False)
    for seed in plan.need_scoring_filter_off:
        found_off[seed] = scored(seed, seed_dir(out_dir, seed) / FILTER_OFF_DIR, True)
    main_csvs: List[Path] = []
    off_csvs: List[Path] = []
    for seed in plan.seeds:
        csv = found.get(seed)
        if csv is None:
            raise ScoringError(f"seed {seed}: no score CSV in {seed_dir(out_dir, seed)} after scoring")
        main_csvs.append(csv)
        if plan.with_filter_off:
            off = found_off.get(seed)
            if off is None:
                raise ScoringError(f"seed {seed}: no filter-off score CSV in {seed_dir(out_dir, seed) / FILTER_OFF_DIR}")
            off_csvs.append(off)
    return main_csvs, off_csvs


def write_seed_metadata(csv_path: Path, metadata: Dict[str, Any]) -> Path:
    """The ``<csv>.meta.json`` sidecar that ``score_csv.read_metadata`` reads."""
    target = Path(sidecar_path(str(csv_path)))
    atomic_write_text(target, json.dumps(metadata, indent=2, sort_keys=True) + "\n")
    return target


def write_summary(out_dir: Path, main_csvs: Sequence[Path], off_csvs: Sequence[Path] = ()) -> str:
    """Seed statistics over the per-seed CSVs: ``<out>/summary.md`` and ``summary.json``; returns the md."""
    summary = summarize_score_csvs([str(p) for p in main_csvs], [str(p) for p in off_csvs])
    markdown = format_table(summary.stats_by_metric, "md", meta=summary.meta())
    atomic_write_text(Path(out_dir) / f"{SUMMARY_STEM}.md", markdown)
    atomic_write_text(
        str(Path(out_dir) / f"{SUMMARY_STEM}.json"), format_table(summary.stats_by_metric, "json", meta=summary.meta())
    )
    return markdown
