"""``wajepa hugsim-stats RESULTS_DIR --scenarios DIR --missing zero|exclude``: HD-Score tables.

Inputs (HUGSIM at ead17f2):

- the scenario set, ``DIR/<dataset>/<scene>-<level>-<NN>.yaml`` (or ``DIR/scenarios/<dataset>/...``), each
  with ``scene_name`` and ``mode`` (e.g. ``easy_00``): the source of truth for which episodes exist. The
  folder names the source dataset (``kitti360``, ``nuscenes``, ``pandaset``, ``waymo``, or ``synthetic`` for
  the world's own closed loop, ``wajepa closed-loop run``); the ``mode``
  prefix names the difficulty level (``easy``, ``medium``, ``hard``, ``extreme``);
- HUGSIM's output, ``RESULTS_DIR/<prefix><agent>/<scene_name>_<mode>/eval.json`` with ``nc, dac, ttc, c,
  pdms, rc, hdscore``; the prefixes are ``nusc_``, ``kitti360_``, ``pandaset_``, ``waymo_`` (and ``synthetic_``).

An episode without ``eval.json`` (the agent crashed or sent ``None``, the client died, or no frame could be
scored) counts as 0 in every metric (``--missing zero``) or is left out (``--missing exclude``); the
choice is required and the tables say how many there were.

The three rules of the paper (App. HUGSIM, tab:hugsim-aggregation), for every metric:

- **primary**: within each difficulty level, the scenario mean inside each source dataset, then the
  uniform mean over the datasets present at that level; overall, the levels weighted by their scenario
  counts;
- **dataset-uniform**: the uniform mean of the four per-dataset scenario means;
- **scenario-uniform**: the uniform mean over all scenarios.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

METRICS = ("nc", "dac", "ttc", "c", "pdms", "rc", "hdscore")
METRIC_LABELS = {"nc": "NC", "dac": "DAC", "ttc": "TTC", "c": "COM", "pdms": "PDMS", "rc": "RC", "hdscore": "HD-Score"}
# HUGSIM's four source datasets, and ``synthetic``: the world's closed loop (``wajepa closed-loop run``)
DATASETS = ("nuscenes", "kitti360", "waymo", "pandaset", "synthetic")
OUTPUT_PREFIX = {"nuscenes": "nusc_", "kitti360": "kitti360_", "pandaset": "pandaset_", "waymo": "waymo_",
                 "synthetic": "synthetic_"}
LEVELS = ("easy", "medium", "hard", "extreme")


class HugsimStatsError(ValueError):
    """A scenario set or a results tree that cannot be aggregated as asked."""


@dataclass(frozen=True)
class Episode:
    dataset: str
    level: str
    name: str  # "<scene_name>_<mode>", HUGSIM's episode folder
    scores: Optional[Dict[str, float]]  # None: no eval.json


# ------------------------------------------------------------------------------------- the rules


def mean(values: Sequence[float]) -> float:
    if not values:
        raise HugsimStatsError("mean of no values")
    return sum(values) / len(values)


def primary(level_scores: Mapping[str, float], level_counts: Mapping[str, int]) -> float:
    """Overall HD-Score of the primary rule: per-level (dataset-balanced) scores weighted by the levels'
    scenario counts."""
    total = sum(level_counts[level] for level in level_scores)
    return sum(level_counts[level] * score for level, score in level_scores.items()) / total


def dataset_uniform(dataset_means: Mapping[str, float]) -> float:
    """The uniform mean of the per-dataset scenario means."""
    return mean(list(dataset_means.values()))


def scenario_uniform(dataset_means: Mapping[str, float], dataset_counts: Mapping[str, int]) -> float:
    """The uniform mean over all scenarios (the per-dataset means weighted by their counts)."""
    total = sum(dataset_counts[d] for d in dataset_means)
    return sum(dataset_counts[d] * value for d, value in dataset_means.items()) / total


# ------------------------------------------------------------------------------------- reading


def _scenario_label(path: Path, root: Path) -> Tuple[str, str, str]:
    import yaml

    relative = path.relative_to(root).parts
    dataset = relative[-2] if len(relative) >= 2 else None
    if dataset not in DATASETS:
        raise HugsimStatsError(f"{path}: its folder {dataset!r} is not one of the source datasets {list(DATASETS)}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise HugsimStatsError(f"{path}: not a readable scenario YAML: {error}") from None
    for key in ("scene_name", "mode"):
        if key not in data:
            raise HugsimStatsError(f"{path}: the scenario has no {key!r}")
    mode = str(data["mode"])
    match = re.match(r"(easy|medium|hard|extreme)", mode)
    if not match:
        raise HugsimStatsError(f"{path}: mode {mode!r} does not start with a difficulty level {list(LEVELS)}")
    return dataset, match.group(1), f"{data['scene_name']}_{mode}"


def _agent_folders(results: Path, dataset: str, agent: Optional[str]) -> Optional[Path]:
    prefix = OUTPUT_PREFIX[dataset]
    folders = sorted(p for p in results.iterdir() if p.is_dir() and p.name.startswith(prefix))
    if agent is not None:
        folders = [p for p in folders if p.name == prefix + agent]
    if len(folders) > 1:
        raise HugsimStatsError(f"{results} holds several {dataset} result folders {[p.name for p in folders]}: "
                               "pick one with --agent NAME")
    return folders[0] if folders else None


def _read_eval(path: Path) -> Dict[str, float]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise HugsimStatsError(f"{path}: unreadable eval.json: {error}") from None
    if not isinstance(data, dict):
        raise HugsimStatsError(f"{path}: eval.json holds a {type(data).__name__}, expected an object with {list(METRICS)}")
    missing = [m for m in METRICS if m not in data]
    if missing:
        raise HugsimStatsError(f"{path}: eval.json lacks {missing} (expected HUGSIM's {list(METRICS)})")
    scores = {m: _score(path, m, data[m]) for m in METRICS}
    _check_agreement(path, scores, data.get("details"))
    return scores


AGREEMENT_TOLERANCE = 1e-6  # HUGSIM writes each of these from the same floats: any real disagreement is an edit


def _check_agreement(path: Path, scores: Mapping[str, float], details: object) -> None:
    """The redundant fields of an eval.json must agree (HUGSIM's ``score_calculator.calculate``):
    ``hdscore`` is ``pdms * rc``, and each of ``nc, dac, ttc, c, pdms`` is the mean over the
    per-frame scores of ``details`` (``{timestamp: {nc, dac, ttc, c, pdms}}``, when present and not
    empty). A file whose fields disagree (edited, merged, or written by another scorer) is named with
    both fields and values, never averaged in by one of them."""
    product = scores["pdms"] * scores["rc"]
    if abs(scores["hdscore"] - product) > AGREEMENT_TOLERANCE:
        raise HugsimStatsError(f"{path}: 'hdscore' is {scores['hdscore']!r} but 'pdms' * 'rc' is {scores['pdms']!r} * "
                               f"{scores['rc']!r} = {product!r}; HUGSIM writes hdscore = pdms * rc, so the file "
                               "contradicts itself")
    if details is None or details == {}:
        return
    if not isinstance(details, dict) or not all(isinstance(v, dict) for v in details.values()):
        raise HugsimStatsError(f"{path}: 'details' is not HUGSIM's {{timestamp: {{nc, dac, ttc, c, pdms}}}} "
                               f"(got a {type(details).__name__})")
    for metric in ("nc", "dac", "ttc", "c", "pdms"):
        frames = [frame[metric] for frame in details.values() if metric in frame]
        if not frames:
            continue
        if len(frames) != len(details) or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                  for v in frames):
            raise HugsimStatsError(f"{path}: 'details' has {len(frames)} numeric {metric!r} values for its "
                                   f"{len(details)} frames; expected one number per frame")
        mean_ = sum(float(v) for v in frames) / len(frames)
        if not abs(mean_ - scores[metric]) <= AGREEMENT_TOLERANCE:
            raise HugsimStatsError(f"{path}: {metric!r} is {scores[metric]!r} but the mean of 'details' over its "
                                   f"{len(frames)} frames is {mean_!r}; HUGSIM writes that mean, so the file "
                                   "contradicts itself")


def _score(path: Path, metric: str, raw: object) -> float:
    """One metric of an eval.json: a finite number in [0, 1] (every HUGSIM metric is a rate or a score
    in [0, 1]); anything else is named, never averaged in."""
    if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        raise HugsimStatsError(f"{path}: {metric!r} is {raw!r}; expected a number in [0, 1]")
    value = float(raw)
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise HugsimStatsError(f"{path}: {metric!r} is {raw!r}; expected a finite number in [0, 1]")
    return value


def read_episodes(results: Path, scenarios: Path, agent: Optional[str] = None) -> List[Episode]:
    """One ``Episode`` per scenario YAML, with its scores where HUGSIM wrote an ``eval.json``."""
    results, scenarios = Path(results), Path(scenarios)
    if not results.is_dir():
        raise HugsimStatsError(f"no results folder {results}")
    files = sorted(scenarios.rglob("*.yaml"))
    if not files:
        raise HugsimStatsError(f"no scenario YAMLs under {scenarios}")
    episodes, seen = [], set()
    folders = {d: _agent_folders(results, d, agent) for d in DATASETS}
    if agent is not None and not any(folders.values()):
        raise HugsimStatsError(f"--agent {agent}: no folder {', '.join(p + agent for p in OUTPUT_PREFIX.values())} "
                               f"in {results} (found {sorted(p.name for p in results.iterdir() if p.is_dir())})")
    for path in files:
        dataset, level, name = _scenario_label(path, scenarios)
        if (dataset, name) in seen:
            raise HugsimStatsError(f"{path}: episode {dataset}/{name} is listed twice")
        seen.add((dataset, name))
        folder = folders[dataset]
        if folder is None:  # every episode would count as 0 (or vanish) without a word
            raise HugsimStatsError(
                f"{path}: no results folder {OUTPUT_PREFIX[dataset]}<agent>/ for dataset {dataset} in {results} (found "
                f"{sorted(p.name for p in results.iterdir() if p.is_dir())}); HUGSIM names it {OUTPUT_PREFIX[dataset]}"
                "<agent>: check the prefix, or leave this dataset's YAMLs out of --scenarios")
        eval_json = folder / name / "eval.json" if folder is not None else None
        scores = _read_eval(eval_json) if eval_json is not None and eval_json.is_file() else None
        episodes.append(Episode(dataset, level, name, scores))
    listed = {e.dataset for e in episodes}
    for dataset, folder in folders.items():
        if folder is not None and dataset not in listed and any(folder.glob("*/eval.json")):
            raise HugsimStatsError(f"{folder} holds {dataset} results but {scenarios} has no {dataset} scenario YAML: "
                                   "its episodes would be dropped; add the YAMLs, or move that folder away")
    return episodes


# ------------------------------------------------------------------------------------- aggregation


def aggregate(episodes: Sequence[Episode], missing: str) -> Dict[str, object]:
    """Every table: per dataset, per level (primary), per (dataset, level) cell, and overall under the
    three rules, each with its scenario counts."""
    if missing not in ("zero", "exclude"):
        raise HugsimStatsError(f"missing must be 'zero' or 'exclude', got {missing!r}")
    absent = [e for e in episodes if e.scores is None]
    scored = [e for e in episodes if e.scores is not None or missing == "zero"]
    if not scored:
        raise HugsimStatsError("no episode has an eval.json")

    def value(e: Episode, metric: str) -> float:
        return e.scores[metric] if e.scores is not None else 0.0

    cells: Dict[Tuple[str, str], List[Episode]] = {}
    for e in scored:
        cells.setdefault((e.dataset, e.level), []).append(e)
    datasets = [d for d in DATASETS if any(e.dataset == d for e in scored)]
    levels = [lv for lv in LEVELS if any(e.level == lv for e in scored)]
    warnings = [f"level {lv}: no scenario of {d}" for lv in levels for d in datasets if (d, lv) not in cells]
    by_dataset = {d: {m: mean([value(e, m) for e in scored if e.dataset == d]) for m in METRICS} for d in datasets}
    by_level = {lv: {m: mean([mean([value(e, m) for e in cells[(d, lv)]]) for d in datasets if (d, lv) in cells])
                     for m in METRICS} for lv in levels}
    dataset_counts = {d: sum(e.dataset == d for e in scored) for d in datasets}
    level_counts = {lv: sum(e.level == lv for e in scored) for lv in levels}
    overall = {
        "primary": {m: primary({lv: by_level[lv][m] for lv in levels}, level_counts) for m in METRICS},
        "dataset_uniform": {m: dataset_uniform({d: by_dataset[d][m] for d in datasets}) for m in METRICS},
        "scenario_uniform": {m: mean([value(e, m) for e in scored]) for m in METRICS},
    }
    return {
        "episodes": len(episodes), "scored": len(scored), "missing": len(absent), "missing_rule": missing,
        "missing_episodes": [f"{e.dataset}/{e.name}" for e in absent],
        "dataset_counts": dataset_counts, "level_counts": level_counts,
        "cell_counts": {f"{d}/{lv}": len(v) for (d, lv), v in sorted(cells.items())},
        "by_dataset": by_dataset, "by_level": by_level, "overall": overall, "warnings": warnings,
    }


# ------------------------------------------------------------------------------------- output


def format_tables(result: Mapping[str, object], fmt: str = "md") -> str:
    rows: List[Tuple[str, str, Mapping[str, float]]] = []
    for rule in ("primary", "dataset_uniform", "scenario_uniform"):
        rows.append(("overall", rule.replace("_", "-"), result["overall"][rule]))  # type: ignore[index]
    for d, scores in result["by_dataset"].items():  # type: ignore[union-attr]
        rows.append(("dataset", f"{d} (n={result['dataset_counts'][d]})", scores))  # type: ignore[index]
    for lv, scores in result["by_level"].items():  # type: ignore[union-attr]
        rows.append(("level", f"{lv} (n={result['level_counts'][lv]})", scores))  # type: ignore[index]
    if fmt == "json":
        return json.dumps(result, indent=1) + "\n"
    if fmt == "csv":
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(["group", "name", *METRICS])
        for group, name, scores in rows:
            writer.writerow([group, name, *(f"{scores[m]:.4f}" for m in METRICS)])
        return buffer.getvalue()
    if fmt != "md":
        raise HugsimStatsError(f"format must be md, csv or json, got {fmt!r}")
    lines = ["| group | name | " + " | ".join(METRIC_LABELS[m] for m in METRICS) + " |", "|---|---|" + "---|" * len(METRICS)]
    for group, name, scores in rows:
        lines.append(f"| {group} | {name} | " + " | ".join(f"{scores[m]:.4f}" for m in METRICS) + " |")
    lines += ["", f"{result['episodes']} episodes, {result['scored']} aggregated; {result['missing']} without eval.json "
                  f"({'counted as 0' if result['missing_rule'] == 'zero' else 'left out'})."]
    lines += [f"warning: {w}" for w in result["warnings"]]  # type: ignore[union-attr]
    return "\n".join(lines) + "\n"


def hugsim_stats_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="wajepa hugsim-stats", description=__doc__.split("\n\n")[0])
    parser.add_argument("results", type=Path, help="HUGSIM's output folder (holding nusc_<agent>/, waymo_<agent>/, ...)")
    parser.add_argument("--scenarios", type=Path, required=True, help="the scenario YAMLs (<dataset>/<file>.yaml)")
    parser.add_argument("--missing", choices=("zero", "exclude"), required=True,
                        help="episodes without eval.json count as 0 (zero) or are left out (exclude)")
    parser.add_argument("--agent", default=None, help="the <agent> of <prefix><agent>/ when several agents' results are there")
    parser.add_argument("--format", choices=("md", "csv", "json"), default="md")
    args = parser.parse_args(argv)
    try:
        result = aggregate(read_episodes(args.results, args.scenarios, args.agent), args.missing)
    except HugsimStatsError as error:
        print(f"wajepa hugsim-stats: error: {error}", file=sys.stderr)
        return 2
    sys.stdout.write(format_tables(result, args.format))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(hugsim_stats_cli())
