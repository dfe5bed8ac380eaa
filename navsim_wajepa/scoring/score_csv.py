"""NAVSIM score CSVs and their seed statistics: ``wajepa stats`` (the paper's seed-variability table).

The paper evaluates its stochastic flow sampler with ten fixed seeds: each seed is a full,
independent NAVSIM evaluation, and the table reports mean, standard deviation, standard
error, a 95% t-interval, median and range of EPDMS over seeds (appendix "Additional
Experimental Details", Table ``tab:seed_variability``). This module reads the CSVs that
NAVSIM's own scoring scripts write, one per seed, and computes those statistics (``eval.stats``) for the
score and for every sub-metric. It never re-scores anything.

Formats read (autonomousvision/navsim; all have a leading unnamed pandas index column):

- one-stage, ``run_pdm_score_one_stage.py`` (v2, navtest EPDMS): columns ``token, valid``,
  the nine sub-metrics, ``score``; summary row with token ``average_all_frames``.
- two-stage, ``run_pdm_score.py`` (v2, navhard EPDMS): ``token, valid``, ``<m>_stage_one``
  for the nine sub-metrics, ``<m>_stage_two``, ``score``; three summary rows
  ``extended_pdm_score_stage_one/_stage_two/_combined``. EPDMS is the ``score`` of
  ``extended_pdm_score_combined``.
- v1, ``run_pdm_score.py`` at v1.x (navtest PDMS): ``token, valid``, six sub-metrics,
  ``score``; summary row with token ``average``.

Scores in the CSVs are in [0, 1]; the table multiplies by ``scale`` (default 100, the
percent the paper prints).

Metadata (split name, human-penalty filter, EPDMS vs EPDMS*) is read, when present, from a
sidecar ``<file>.csv.meta.json`` (keys ``split``, ``human_penalty_filter``,
``epdms_variant`` in {"EPDMS", "EPDMS*"}, anything else is kept verbatim), else from the
Hydra files NAVSIM writes next to its CSV (``code/hydra/hydra.yaml``: the
``train_test_split`` choice; ``code/hydra/config.yaml``:
``scorer.config.human_penalty_filter``, where a missing key means off, as in NAVSIM's
``PDMScorerConfig``). Independently of metadata, every file's token set must be equal: files
that scored different scenario sets are "mixed splits" and are refused.

EPDMS* (pre-``359c7f7`` evaluator) and EPDMS are different protocols and are never mixed
(paper appendix "EPDMS* versus EPDMS"). Runs with the human-penalty filter off give honest,
unfiltered sub-metrics; they are accepted as a separate group (``--no-human-filter``) and
reported in their own columns suffixed "(filter off)", never averaged into the main group.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import pandas as pd

from ..eval.stats import SeedStats, format_table, seed_statistics
from ..fileio import atomic_write_text, check_output_file
from .score_rows import ScoreRowsError, check_distinct_files, check_scenario_rows, check_summary_agrees

# NAVSIM column -> the paper's abbreviation.
SUB_METRIC_NAMES: Dict[str, str] = {
    "no_at_fault_collisions": "NC",
    "drivable_area_compliance": "DAC",
    "driving_direction_compliance": "DDC",
    "traffic_light_compliance": "TLC",
    "ego_progress": "EP",
    "time_to_collision_within_bound": "TTC",
    "lane_keeping": "LK",
    "history_comfort": "HC",
    "two_frame_extended_comfort": "EC",
    "comfort": "Comf.",
}

V2_SUB_METRICS: Tuple[str, ...] = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
    "two_frame_extended_comfort",
)
V1_SUB_METRICS: Tuple[str, ...] = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "comfort",
    "driving_direction_compliance",
)

ONE_STAGE = "one-stage"
TWO_STAGE = "two-stage"
V1_PDMS = "v1-pdms"

# protocol -> the summary-row token that identifies it, which is also the row holding the score
SUMMARY_TOKENS: Dict[str, str] = {
    ONE_STAGE: "average_all_frames",
    TWO_STAGE: "extended_pdm_score_combined",
    V1_PDMS: "average",
}
ALL_SUMMARY_TOKENS = {
    "average_all_frames",
    "average",
    "extended_pdm_score_stage_one",
    "extended_pdm_score_stage_two",
    "extended_pdm_score_combined",
}
PROTOCOL_SCRIPTS = {
    ONE_STAGE: "run_pdm_score_one_stage.py",
    TWO_STAGE: "run_pdm_score.py (two-stage)",
    V1_PDMS: "run_pdm_score.py (NAVSIM v1)",
}
EPDMS_VARIANTS = ("EPDMS", "EPDMS*")


class ScoreCSVError(ValueError):
    """A score CSV, or a set of them, cannot be summarised; the message names the file(s)."""


# --------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------


@dataclass
class ScoreFile:
    """What one NAVSIM score CSV says: its protocol, per-metric summary values, its tokens."""

    path: str
    protocol: str
    values: Dict[str, float]  # NAVSIM column name ("score", "ego_progress_stage_one", ...) -> value in [0, 1]
    tokens: frozenset
    num_failed: int
    metadata: Dict[str, Any] = field(default_factory=dict)

    @property
    def split(self) -> Optional[str]:
        return self.metadata.get("split")

    @property
    def human_penalty_filter(self) -> Optional[bool]:
        return self.metadata.get("human_penalty_filter")

    @property
    def epdms_variant(self) -> Optional[str]:
        return self.metadata.get("epdms_variant")


def metric_columns(protocol: str) -> List[str]:
    """The NAVSIM CSV columns summarised for a protocol, score first."""
    if protocol == ONE_STAGE:
        return ["score", *V2_SUB_METRICS]
    if protocol == TWO_STAGE:
        return (
            ["score"]
            + [f"{m}_stage_one" for m in V2_SUB_METRICS]
            + [f"{m}_stage_two" for m in V2_SUB_METRICS]
        )
    if protocol == V1_PDMS:
        return ["score", *V1_SUB_METRICS]
    raise ValueError(f"unknown protocol {protocol!r}; expected one of {sorted(SUMMARY_TOKENS)}")


def display_name(column: str, score_name: str) -> str:
    """'score' -> EPDMS/PDMS; 'ego_progress_stage_two' -> 'EP (stage 2)'."""
    if column == "score":
        return score_name
    for suffix, label in (("_stage_one", " (stage 1)"), ("_stage_two", " (stage 2)")):
        if column.endswith(suffix):
            base = column[: -len(suffix)]
            return SUB_METRIC_NAMES.get(base, base) + label
    return SUB_METRIC_NAMES.get(column, column)


def _detect_protocol(path: str, tokens: pd.Series) -> str:
    present = set(tokens[tokens.isin(ALL_SUMMARY_TOKENS)])
    found = [protocol for protocol, marker in SUMMARY_TOKENS.items() if marker in present]
    if not found:
        raise ScoreCSVError(
            f"{path}: no summary row: expected a row whose 'token' is 'average_all_frames' "
            "(run_pdm_score_one_stage.py), 'extended_pdm_score_combined' (two-stage run_pdm_score.py) "
            "or 'average' (NAVSIM v1)"
        )
    if len(found) > 1:
        markers = [SUMMARY_TOKENS[p] for p in found]
        raise ScoreCSVError(f"{path}: summary rows of several protocols at once: {markers}")
    return found[0]


def _as_float(path: str, row_token: str, column: str, raw: Any) -> float:
    try:
        value = float(raw)
    except (TypeError, ValueError):
        raise ScoreCSVError(
            f"{path}: column {column!r} of summary row {row_token!r} is not numeric: {raw!r}"
        ) from None
    if not math.isfinite(value):
        raise ScoreCSVError(
            f"{path}: column {column!r} of summary row {row_token!r} is {raw!r}; expected a finite number "
            "(NAVSIM writes NaN when no scenario was scored, or when the two-stage aggregation failed)"
        )
    if not 0.0 <= value <= 1.0:
        raise ScoreCSVError(f"{path}: column {column!r} of summary row {row_token!r} is {raw!r}; NAVSIM's scores and "
                            "sub-metrics are in [0, 1]")
    return value


def _count_failed(valid: pd.Series) -> int:
    as_text = valid.astype(str).str.strip().str.lower()
    return int((~as_text.isin(["true", "1", "1.0"])).sum())


def read_score_csv(path: str) -> ScoreFile:
    """Parse one NAVSIM score CSV (any of the three formats) and its sidecar metadata."""
    path = str(path)
    if not os.path.isfile(path):
        raise ScoreCSVError(f"{path}: no such file")
    try:
        frame = pd.read_csv(path, dtype={"token": str})
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as error:
        raise ScoreCSVError(f"{path}: not a readable CSV: {error}") from None
    # NAVSIM writes with the pandas index; tolerate files saved without it.
    frame = frame.drop(columns=[c for c in frame.columns if str(c).startswith("Unnamed:")])
    for required in ("token", "valid"):
        if required not in frame.columns:
            raise ScoreCSVError(
                f"{path}: missing column {required!r}; found {list(frame.columns)}. "
                "Expected a CSV written by NAVSIM's run_pdm_score*.py"
            )
    tokens = frame["token"].astype(str)
    protocol = _detect_protocol(path, tokens)
    columns = metric_columns(protocol)
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ScoreCSVError(
            f"{path}: missing column(s) {missing} for the {protocol} format ({PROTOCOL_SCRIPTS[protocol]})"
        )
    summary_token = SUMMARY_TOKENS[protocol]
    summary_rows = frame[tokens == summary_token]
    if len(summary_rows) != 1:
        raise ScoreCSVError(f"{path}: expected one summary row {summary_token!r}, found {len(summary_rows)}")
    summary = summary_rows.iloc[0]
    values = {c: _as_float(path, summary_token, c, summary[c]) for c in columns}
    scenario_rows = frame[~tokens.isin(ALL_SUMMARY_TOKENS)]
    if len(scenario_rows) == 0:
        raise ScoreCSVError(f"{path}: summary row present but no per-scenario rows")
    try:
        check_scenario_rows(path, scenario_rows, columns)
        if protocol in (ONE_STAGE, V1_PDMS):  # the two-stage summary rows are weighted combinations
            check_summary_agrees(path, scenario_rows, values, summary_token, summary["valid"])
    except ScoreRowsError as error:
        raise ScoreCSVError(str(error)) from None
    return ScoreFile(
        path=path,
        protocol=protocol,
        values=values,
        tokens=frozenset(scenario_rows["token"].astype(str)),
        num_failed=_count_failed(scenario_rows["valid"]),
        metadata=read_metadata(path),
    )


# --------------------------------------------------------------------------------------
# Metadata next to a CSV
# --------------------------------------------------------------------------------------


def sidecar_path(csv_path: str) -> str:
    """Where our own scorer writes the metadata of one CSV: '<csv>.meta.json'."""
    return str(csv_path) + ".meta.json"


def _parse_bool(path: str, key: str, raw: Any) -> Optional[bool]:
    if raw is None or isinstance(raw, bool):
        return raw
    if isinstance(raw, str) and raw.strip().lower() in ("true", "false"):
        return raw.strip().lower() == "true"
    raise ScoreCSVError(f"{path}: {key!r} must be true, false or null, got {raw!r}")


def read_metadata(csv_path: str) -> Dict[str, Any]:
    """Split / human-filter / EPDMS-variant of a CSV, from its sidecar JSON or NAVSIM's Hydra files.

    Keys absent from every source are absent from the result (unknown, not guessed).
    """
    metadata: Dict[str, Any] = {}
    hydra_dir = Path(csv_path).parent / "code" / "hydra"
    hydra_yaml, config_yaml = hydra_dir / "hydra.yaml", hydra_dir / "config.yaml"
    if hydra_yaml.is_file() or config_yaml.is_file():
        import yaml  # PyYAML, installed with omegaconf; read without resolving interpolations

        try:
            if hydra_yaml.is_file():
                hydra_cfg = yaml.safe_load(hydra_yaml.read_text()) or {}
                choice = ((hydra_cfg.get("hydra") or {}).get("runtime") or {}).get("choices") or {}
                if choice.get("train_test_split"):
                    metadata["split"] = str(choice["train_test_split"])
            if config_yaml.is_file():
                run_cfg = yaml.safe_load(config_yaml.read_text()) or {}
                scorer_config = (run_cfg.get("scorer") or {}).get("config")
                if isinstance(scorer_config, dict):
                    raw = scorer_config.get("human_penalty_filter")
                    # PDMScorerConfig.human_penalty_filter defaults to None, which NAVSIM treats as off.
                    metadata["human_penalty_filter"] = bool(_parse_bool(str(config_yaml), "human_penalty_filter", raw))
        except yaml.YAMLError as error:
            raise ScoreCSVError(f"{hydra_dir}: unreadable Hydra metadata next to {csv_path}: {error}") from None
    sidecar = sidecar_path(csv_path)
    if os.path.isfile(sidecar):
        try:
            with open(sidecar) as handle:
                data = json.load(handle)
        except (OSError, json.JSONDecodeError) as error:
            raise ScoreCSVError(f"{sidecar}: unreadable metadata: {error}") from None
        if not isinstance(data, dict):
            raise ScoreCSVError(f"{sidecar}: expected a JSON object, got {type(data).__name__}")
        metadata.update(data)  # our own record wins over Hydra's
        if "human_penalty_filter" in data:
            metadata["human_penalty_filter"] = _parse_bool(sidecar, "human_penalty_filter", data["human_penalty_filter"])
        variant = data.get("epdms_variant")
        if variant is not None and variant not in EPDMS_VARIANTS:
            raise ScoreCSVError(f"{sidecar}: 'epdms_variant' must be one of {list(EPDMS_VARIANTS)}, got {variant!r}")
    return metadata


# --------------------------------------------------------------------------------------
# Checking a set of files and summarising them
# --------------------------------------------------------------------------------------


def _token_set_label(tokens: frozenset) -> str:
    digest = hashlib.sha1("\n".join(sorted(tokens)).encode()).hexdigest()[:10]
    return f"{len(tokens)} tokens, sha1 {digest}"


def _check_same_protocol(files: Sequence[ScoreFile]) -> None:
    protocols = {f.protocol for f in files}
    if len(protocols) > 1:
        listing = "; ".join(f"{f.path}: {f.protocol} ({PROTOCOL_SCRIPTS[f.protocol]})" for f in files)
        raise ScoreCSVError(f"mixed protocols, refusing to combine them: {listing}")
    variants = {f.epdms_variant for f in files if f.epdms_variant is not None}
    if len(variants) > 1:
        listing = "; ".join(f"{f.path}: {f.epdms_variant or 'unknown'}" for f in files)
        raise ScoreCSVError(
            f"mixed EPDMS and EPDMS* (pre-359c7f7 evaluator) files; they are different protocols: {listing}"
        )


def _check_same_split(files: Sequence[ScoreFile]) -> str:
    names = {f.split for f in files if f.split is not None}
    if len(names) > 1:
        listing = "; ".join(f"{f.path}: {f.split or 'unknown'}" for f in files)
        raise ScoreCSVError(f"mixed splits (from metadata): {listing}")
    reference = files[0].tokens
    differing = [f for f in files if f.tokens != reference]
    if differing:
        listing = "; ".join(f"{f.path}: {_token_set_label(f.tokens)}" for f in files)
        raise ScoreCSVError(
            f"mixed splits: the files scored different token sets ({listing}). "
            f"E.g. {differing[0].path} vs {files[0].path}: "
            f"{len(differing[0].tokens - reference)} tokens only in the first, "
            f"{len(reference - differing[0].tokens)} only in the second"
        )
    return next(iter(names)) if names else f"unnamed split ({_token_set_label(reference)})"


def _check_distinct_seeds(files: Sequence[ScoreFile]) -> None:
    """One file per seed: the same CSV twice, or two CSVs whose sidecars name the same seed, would
    count a seed twice (n too large, spread too small)."""
    by_path: Dict[str, str] = {}
    by_seed: Dict[int, str] = {}
    for f in files:
        real = os.path.realpath(f.path)
        if real in by_path:
            raise ScoreCSVError(f"the same score CSV is given twice: {by_path[real]} and {f.path}; give one CSV per seed")
        by_path[real] = f.path
        seed = f.metadata.get("seed")
        if seed is None:
            continue
        if int(seed) in by_seed:
            raise ScoreCSVError(f"seed {seed} is given twice: {by_seed[int(seed)]} and {f.path} (their sidecars both say "
                                f"seed {seed}); give one CSV per seed, e.g. the newest of each seed_<k> folder")
        by_seed[int(seed)] = f.path


def _check_filter_group(files: Sequence[ScoreFile], expected: bool) -> None:
    for f in files:
        if f.human_penalty_filter is None or f.human_penalty_filter == expected:
            continue
        if expected:
            raise ScoreCSVError(
                f"{f.path}: computed with the human-penalty filter OFF; its sub-metrics and score are not "
                "comparable with filtered EPDMS. Pass it under --no-human-filter instead"
            )
        raise ScoreCSVError(
            f"{f.path}: passed under --no-human-filter but its metadata says the human-penalty filter was ON"
        )


@dataclass
class ScoreSummary:
    """Statistics over seeds of every metric column, plus what the files were."""

    protocol: str
    split: str
    score_name: str
    files: List[str]
    no_human_filter_files: List[str]
    scale: float
    stats_by_metric: Dict[str, SeedStats]
    values_by_metric: Dict[str, List[float]]
    failed_scenarios: Dict[str, int]
    scored_tokens: int = 0  # per-scenario rows of each file (the same in all: checked)
    split_tokens: Optional[int] = None  # how many the split has, where the sidecars record it

    def meta(self) -> Dict[str, Any]:
        return {
            "scored_tokens": self.scored_tokens,
            "split_tokens": self.split_tokens,
            "protocol": self.protocol,
            "split": self.split,
            "score": self.score_name,
            "scale": self.scale,
            "files": self.files,
            "no_human_filter_files": self.no_human_filter_files,
            "failed_scenarios": self.failed_scenarios,
        }


def summarize_score_csvs(
    paths: Sequence[str],
    no_human_filter_paths: Sequence[str] = (),
    scale: float = 100.0,
) -> ScoreSummary:
    """Seed statistics of the score and every sub-metric over NAVSIM score CSVs (one per seed).

    Refuses (ScoreCSVError naming the files) mixed protocols, mixed EPDMS/EPDMS*, mixed
    splits, and filter-off runs in the main group. ``no_human_filter_paths`` are runs with
    the human-penalty filter off; they must match the main group's protocol and split and
    are reported as separate columns suffixed "(filter off)".
    """
    if not paths:
        raise ScoreCSVError("no score CSVs given; expected one CSV per seed")
    main_files = [read_score_csv(p) for p in paths]
    off_files = [read_score_csv(p) for p in no_human_filter_paths]
    every_file = main_files + off_files
    _check_same_protocol(every_file)
    split = _check_same_split(every_file)
    protocol = main_files[0].protocol
    if off_files and protocol == V1_PDMS:
        raise ScoreCSVError(
            f"--no-human-filter given for NAVSIM v1 files ({off_files[0].path}); v1 PDMS has no human-penalty filter"
        )
    _check_filter_group(main_files, expected=True)
    _check_filter_group(off_files, expected=False)
    _check_distinct_seeds(main_files)
    _check_distinct_seeds(off_files)
    try:
        check_distinct_files({"main group": paths, "--no-human-filter": no_human_filter_paths})
    except ScoreRowsError as error:
        raise ScoreCSVError(str(error)) from None

    variant = next((f.epdms_variant for f in every_file if f.epdms_variant), None)
    score_name = "PDMS" if protocol == V1_PDMS else (variant or "EPDMS")

    values_by_metric: Dict[str, List[float]] = {}
    for column in metric_columns(protocol):
        values_by_metric[display_name(column, score_name)] = [scale * f.values[column] for f in main_files]
    for column in metric_columns(protocol) if off_files else []:
        name = display_name(column, score_name) + " (filter off)"
        values_by_metric[name] = [scale * f.values[column] for f in off_files]
    return ScoreSummary(
        protocol=protocol,
        split=split,
        score_name=score_name,
        files=[f.path for f in main_files],
        no_human_filter_files=[f.path for f in off_files],
        scale=scale,
        stats_by_metric={name: seed_statistics(v) for name, v in values_by_metric.items()},
        values_by_metric=values_by_metric,
        failed_scenarios={f.path: f.num_failed for f in every_file},
        scored_tokens=len(main_files[0].tokens),
        split_tokens=next((int(f.metadata["split_tokens"]) for f in every_file if f.metadata.get("split_tokens") is not None), None),
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wajepa stats",
        description="Seed statistics (mean, std, standard error, 95% t-interval, median, range) of the score "
        "and every sub-metric over NAVSIM score CSVs, one CSV per seed.",
    )
    parser.add_argument("csvs", nargs="+", metavar="CSV", help="NAVSIM score CSVs, one per seed")
    parser.add_argument("--format", choices=("md", "csv", "json"), default="md", help="output format (default md)")
    parser.add_argument(
        "--no-human-filter",
        nargs="+",
        default=[],
        metavar="CSV",
        help="CSVs of the same seeds scored with scorer.config.human_penalty_filter=false; "
        "reported as separate '(filter off)' columns (give this option after the main CSVs)",
    )
    parser.add_argument("--out", default=None, metavar="FILE", help="write the table here (default: stdout)")
    parser.add_argument(
        "--scale", type=float, default=100.0, help="multiply CSV values by this (default 100: percent, as the paper)"
    )
    parser.add_argument("--decimals", type=int, default=4, help="decimals in md/csv output (default 4)")
    parser.add_argument("--force", action="store_true",
                        help="let --out replace an existing file that is not a text or JSON table (never an input)")
    return parser


def stats_cli(argv: List[str]) -> int:
    """``wajepa stats CSV... [--format md|csv|json] [--no-human-filter CSV...] [--out FILE]``."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.decimals < 0:
        parser.error(f"--decimals must be >= 0, got {args.decimals}")
    if args.out:
        inputs = [*args.csvs, *args.no_human_filter]
        check_output_file(args.out, inputs + [sidecar_path(p) for p in inputs], kinds=("text", "JSON"), force=args.force)
    try:
        summary = summarize_score_csvs(args.csvs, args.no_human_filter, scale=args.scale)
    except ScoreCSVError as error:
        print(f"wajepa stats: error: {error}", file=sys.stderr)
        return 2
    for path, failed in summary.failed_scenarios.items():
        if failed:
            print(f"wajepa stats: warning: {path}: {failed} scenario(s) failed (valid=False)", file=sys.stderr)
    text = format_table(summary.stats_by_metric, args.format, decimals=args.decimals, meta=summary.meta())
    if args.out:
        atomic_write_text(args.out, text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(stats_cli(sys.argv[1:]))
