"""PDMS of the study's planners on the held-out logs, from NAVSIM's own metric caching and one-stage
scorer (needs the NAVSIM devkit; ``wajepa study --pdms``).

Every planner's trajectories are the ones NAVSIM's agent returns with each sampling seed (every scene of seed
k starts from the same noise): the open-loop evaluation's own at ``open_loop_noise="shared"``, the final
checkpoint sampled again at ``"per_scene"`` (``StudyRunner.agent_predictions``). Each (planner, training
seed, sampling seed) becomes a NAVSIM submission pickle that NAVSIM's ``run_pdm_score_one_stage.py``
scores through the replay agent of ``wajepa score`` (``scoring.replay.PrecomputedTrajectoryAgent``): NAVSIM does the scene selection, the PDM
simulation and the scoring; nothing here re-implements a metric. A planner's PDMS is the mean over
its sampling seeds, with the 95% t-interval over training seeds; per-situation PDMS comes from
NAVSIM's per-token rows. The sub-scores (NC, DAC, DDC, TLC, EP, TTC, LK, HC, EC: whatever columns NAVSIM's
CSV has) are read from the same rows and averaged the same way, never recomputed from trajectories, so the
table says which of NAVSIM's terms pull a planner down.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np
import pandas as pd

from ..devkit import Trajectory, TrajectorySampling
from ..eval.stats import seed_statistics
from ..scoring.navsim_runner import (
    NAVSIM_MAIN_MODULES,
    check_metric_cache_files,
    run_navsim_main,
    scoring_overrides,
)
from ..scoring.plan import find_seed_csv
from ..scoring.score_csv import SUB_METRIC_NAMES, V1_SUB_METRICS, V2_SUB_METRICS
from ..scoring.submission import build_submission, write_submission
from ..world.situations import vision_situations
from .metrics import PAPER_CLAIMS, goal_name, group_masks, intervals_separate
from .protocol import PLANNER_KEYS, planner
from .report import interval_cell
from .run import TEST_SPLIT

logger = logging.getLogger(__name__)

PDMS_PLANNERS = PLANNER_KEYS  # every planner the study ran, the ablations too (the paper's claims are in PDMS)
METRIC_CACHING_MODULE = "navsim.planning.script.run_metric_caching"


def _environment(root: Path) -> None:
    """NAVSIM's data, maps and experiment roots for the scoring processes: the study's own world, always. (A
    shell's ``OPENSCENE_DATA_ROOT`` or ``NUPLAN_MAPS_ROOT`` for real data would otherwise make NAVSIM score the
    study's submissions against other logs and maps.)"""
    for name, value in (("OPENSCENE_DATA_ROOT", root), ("NUPLAN_MAPS_ROOT", root / "maps"), ("NAVSIM_EXP_ROOT", root / "exp")):
        if os.environ.get(name) not in (None, str(value)):
            logger.info("PDMS of the study: %s=%s for NAVSIM (was %s)", name, value, os.environ[name])
        os.environ[name] = str(value)


def _common_overrides(root: Path, split_config: str, metric_cache: Path) -> List[str]:
    searchpath = f"hydra.searchpath=[pkg://navsim.planning.script.config.common,file://{root / 'navsim_config'}]"
    return [f"train_test_split={split_config}", searchpath, f"metric_cache_path={metric_cache}", "worker=sequential"]


def score_planners(runner, seeds: Sequence[int]) -> Dict[str, Any]:
    """Metric-cache the held-out split once, then score every planner of ``PDMS_PLANNERS`` that the
    study ran, for each training seed and each of ``seeds`` (sampling seeds of the stochastic ones)."""
    root, out = runner.root, runner.out / "pdms"
    if not (root / "maps").is_dir():
        raise FileNotFoundError(f"{root} has no nuPlan maps (install geopandas and pyogrio, then rerun the study)")
    _environment(root)
    split_config = f"synthetic_{TEST_SPLIT}"
    # absolute: NAVSIM's metadata CSV lists each scene's file by the path it was given, and NAVSIM opens it from
    # the working folder of the scoring run
    metric_cache = (out / "metric_cache").resolve()
    common = _common_overrides(root, split_config, metric_cache)
    if not metric_cache_complete(metric_cache):
        if metric_cache.exists():  # ours, from a caching run that was stopped: NAVSIM would score its scenes alone
            logger.warning("PDMS of the study: %s has no metadata CSV (an interrupted caching run); caching again", metric_cache)
            shutil.rmtree(metric_cache)
        run_navsim_main(METRIC_CACHING_MODULE, common, out / "metric_caching.log", echo=False)
        if not metric_cache_complete(metric_cache):
            raise RuntimeError(f"NAVSIM's metric caching wrote no {metric_cache}/metadata/*_metadata_node_*.csv; "
                               f"see {out / 'metric_caching.log'}")
    check_metric_cache_files(str(metric_cache))
    sampling = TrajectorySampling(time_horizon=4, interval_length=0.5)
    tokens = runner.data.test_tokens
    masks = group_masks(runner.data.test_tags)
    results: Dict[str, Any] = {}
    for key in (k for k in PDMS_PLANNERS if k in runner.predictions):
        runs = []
        for training_seed, preds in runner.predictions[key].items():
            chosen = [i for i, s in enumerate(runner.settings.sampling_seeds) if s in seeds] if preds.shape[0] > 1 else [0]
            per_seed, scored = [], None
            for i in chosen:
                run_dir = out / key / f"training_seed_{training_seed}" / f"sampling_seed_{i}"
                csv = find_seed_csv(run_dir)
                if csv is None:
                    if scored is None:  # the agent's own noise, sampled once per cell and only when a seed is unscored
                        scored = runner.agent_predictions(key, training_seed)
                    trajectories = {t: Trajectory(scored[i, n].astype(np.float32), sampling) for n, t in enumerate(tokens)}
                    submission = run_dir / "submission.pkl"
                    write_submission(submission, build_submission(trajectories, {}))
                    overrides = scoring_overrides(common, submission, run_dir) + [f"experiment_name=study_{key}"]
                    run_navsim_main(NAVSIM_MAIN_MODULES["one-stage"], overrides, run_dir / "navsim.log", echo=False)
                    csv = find_seed_csv(run_dir)
                per_seed.append(per_token_rows(csv))
            runs.append({"training_seed": training_seed, "groups": _group_pdms([f["score"] for f in per_seed], tokens, masks),
                         "sub_scores": sub_scores(per_seed, tokens, masks)})
        groups = runs[0]["groups"]
        summary = {g: (asdict(seed_statistics([r["groups"][g] for r in runs])) if groups[g] is not None else None)
                   for g in groups if g != "num_scored"}
        results[key] = {"runs": runs, "summary": summary, "sub_scores": sub_score_summary([r["sub_scores"] for r in runs])}
    return {"split": split_config, "sampling_seeds": list(seeds), "planners": results, "table": pdms_table(results),
            "sub_score_table": sub_score_table(results)}


# the PDMS goal's pairs (seeing, other): WA-JEPA against blind, the ego-status MLP and constant velocity (the issue's
# goal), then the regression variant against its own blind twin, as ``metrics.VISION_PAIRS``
PDMS_PAIRS = (("wajepa", "blind"), ("wajepa", "ego_mlp"), ("wajepa", "cv"), ("regression", "regression_blind"))


def pdms_goals(planners: Dict[str, Any]) -> List[Dict[str, object]]:
    """The issue's PDMS goal, one check per baseline: WA-JEPA's PDMS on all held-out scenes (the mean over
    sampling seeds, then over training seeds) above that of blind, the ego-status MLP and constant velocity, and
    the regression variant's above its blind twin's (``PDMS_PAIRS``); then the paper's directional claims
    (``PAPER_CLAIMS``) for the ablations that were scored. The verdict is the means' order, as the goal states
    it; whether the 95% intervals over training seeds are apart is reported beside it. Higher is better."""
    checks: List[Dict[str, object]] = []
    for seeing, other in PDMS_PAIRS:
        a, b = _all_scenes(planners, seeing), _all_scenes(planners, other)
        if a is None or b is None:
            continue
        checks.append({"goal": f"PDMS (NAVSIM, all held-out scenes): {goal_name(seeing)} above {other}'s",
                       "met": bool(a["mean"] > b["mean"]),
                       "numbers": {seeing: a["mean"], other: b["mean"], "intervals_apart": intervals_separate(b, a)}})
    for better, worse, claim in PAPER_CLAIMS:
        a, b = _all_scenes(planners, better), _all_scenes(planners, worse)
        if a is not None and b is not None:
            checks.append({"goal": f"paper's claim {claim} (PDMS, NAVSIM, all held-out scenes)", "met": bool(a["mean"] > b["mean"]),
                           "numbers": {better: a["mean"], worse: b["mean"], "intervals_apart": intervals_separate(b, a)}})
    return checks


def _all_scenes(planners: Dict[str, Any], key: str):
    return ((planners.get(key) or {}).get("summary") or {}).get("all")


def metric_cache_complete(path: Path) -> bool:
    """Whether NAVSIM's metric caching finished ``path``: it writes ``metadata/<name>_metadata_node_<k>.csv``
    (nuPlan's ``save_cache_metadata``) after every scene is cached, and NAVSIM's ``MetricCacheLoader`` reads the
    cache through that file. A folder without it is a caching run that was stopped part-way."""
    return any((Path(path) / "metadata").glob("*_metadata_node_*.csv"))


def per_token_rows(csv: Path) -> pd.DataFrame:
    """NAVSIM's valid per-token rows of a one-stage (or v1) CSV, indexed by token: ``score`` and every
    sub-metric column the file has, as NAVSIM wrote them. The file is first checked as ``wajepa stats``
    checks it (``read_score_csv``: a duplicated token, a summary row that contradicts its rows, a valid row
    without a score, a failed row with one, a value outside [0, 1]), so that the study never averages
    what ``wajepa stats`` would refuse."""
    from ..scoring.score_csv import read_score_csv

    read_score_csv(str(csv))
    frame = pd.read_csv(csv, dtype={"token": str})
    frame = frame[frame["valid"].astype(str).str.lower().isin(("true", "1"))]
    frame = frame[frame["token"].str.fullmatch(r"[0-9a-f]{16}")]  # per-token rows, not the summary row
    columns = [c for c in dict.fromkeys(V2_SUB_METRICS + V1_SUB_METRICS) if c in frame.columns] + ["score"]
    return frame.set_index("token")[columns].astype(float)


def sub_scores(per_seed: Sequence[pd.DataFrame], tokens: Sequence[str], masks,
               groups: Sequence[str] = ("all", "vision")) -> Dict[str, Dict[str, float]]:
    """Per group and column (PDMS and each sub-score): the mean over the group's scored tokens, then over
    the sampling seeds."""
    out: Dict[str, Dict[str, float]] = {}
    for group in groups:
        wanted = [t for t, m in zip(tokens, masks[group]) if m]
        rows = [f.reindex(wanted).dropna(how="all") for f in per_seed]
        if not all(len(r) for r in rows):
            continue
        out[group] = {c: float(np.mean([r[c].mean() for r in rows])) for c in per_seed[0].columns}
    return out


def sub_score_summary(runs: Sequence[Dict[str, Dict[str, float]]]) -> Dict[str, Dict[str, Any]]:
    """Seed statistics over training seeds of every group's PDMS and sub-scores."""
    return {group: {c: asdict(seed_statistics([r[group][c] for r in runs])) for c in runs[0][group]}
            for group in runs[0] if all(group in r for r in runs)}


def sub_score_table(results: Dict[str, Any], group: str = "all") -> str:
    """PDMS and NAVSIM's sub-scores per planner on ``group``'s scenes (the columns NAVSIM's CSVs have)."""
    columns = next((list(r["sub_scores"][group]) for r in results.values() if group in r.get("sub_scores", {})), [])
    if not columns:
        return ""
    names = ["PDMS" if c == "score" else SUB_METRIC_NAMES.get(c, c) for c in columns]
    lines = ["| planner | " + " | ".join(names) + " |", "|---" * (len(columns) + 1) + "|"]
    for key, result in results.items():
        stats = result.get("sub_scores", {}).get(group)
        if stats:
            lines.append(f"| {planner(key).label} | " + " | ".join(interval_cell(stats[c], 3) for c in columns) + " |")
    return "\n".join(lines)


def _group_pdms(per_seed: Sequence[pd.Series], tokens: Sequence[str], masks) -> Dict[str, Any]:
    """Per group: mean PDMS over the group's scored tokens, then over sampling seeds."""
    out: Dict[str, Any] = {}
    for group, mask in masks.items():
        wanted = [t for t, m in zip(tokens, mask) if m]
        values = [s.reindex(wanted).dropna() for s in per_seed]
        out[group] = float(np.mean([v.mean() for v in values])) if all(len(v) for v in values) else None
    out["num_scored"] = int(np.mean([len(s) for s in per_seed]))
    return out


def pdms_table(results: Dict[str, Any]) -> str:
    groups = ("all", "vision", "free") + vision_situations()
    lines = ["| planner | scored scenes | " + " | ".join(groups) + " |", "|---" * (len(groups) + 2) + "|"]
    for key, result in results.items():
        scored = result["runs"][0]["groups"]["num_scored"]
        lines.append(f"| {planner(key).label} | {scored} | " + " | ".join(interval_cell(result["summary"].get(g), 3) for g in groups) + " |")
    return "\n".join(lines)
