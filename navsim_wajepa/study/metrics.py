"""Open-loop metrics of the study, per scene, per situation tag and over training seeds.

One evaluation of one trained planner gives per-scene values for every sampling seed: ADE and FDE
[m], and whether the ego box collides with another object's box at the same future step or leaves
the drivable area (``eval.openloop``). A planner's number for a tag is the mean over the tag's scenes,
then over the sampling seeds (the paper's protocol: each seed is a full evaluation, the score is their
mean); its interval is the 95% t-interval of that number over the training seeds.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Dict, List, Mapping, Optional, Sequence

import numpy as np

from ..eval import openloop
from ..eval.stats import seed_statistics
from ..world.situations import situation_tags, vision_situations

METRICS = ("ade", "fde", "collision_rate", "drivable_area_violation_rate")
METRIC_LABELS = {"ade": "ADE [m]", "fde": "FDE [m]", "collision_rate": "collision rate",
                 "drivable_area_violation_rate": "drivable-area violations"}


def group_names():
    """``all``, ``vision`` (scenes tagged with any vision situation) and every situation tag."""
    return ("all", "vision") + situation_tags()


def per_scene_metrics(predictions: np.ndarray, ground_truth: np.ndarray, boxes, polygons) -> Dict[str, np.ndarray]:
    """``predictions [S, N, 8, 3]`` (S sampling seeds) against ``ground_truth [N, 8, 3]``: each metric as
    ``[S, N]`` (collisions and violations as 0/1)."""
    preds = np.asarray(predictions, dtype=np.float64)
    if preds.ndim == 3:
        preds = preds[None]
    out = {"ade": openloop.ade(preds, ground_truth[None]), "fde": openloop.fde(preds, ground_truth[None])}
    out["collision_rate"] = np.stack([openloop.collision_flags(p, boxes) for p in preds]).astype(np.float64)
    out["drivable_area_violation_rate"] = np.stack(
        [openloop.drivable_area_violation_flags(p, polygons) for p in preds]).astype(np.float64)
    return out


def group_masks(tags: Sequence[str]) -> Dict[str, np.ndarray]:
    """Boolean scene masks of every group (``all``, ``vision`` and each tag)."""
    tags = np.asarray(list(tags))
    masks = {"all": np.ones(len(tags), bool), "vision": np.isin(tags, vision_situations())}
    masks.update({tag: tags == tag for tag in situation_tags()})
    return masks


def group_values(scene_metrics: Mapping[str, np.ndarray], masks: Mapping[str, np.ndarray]) -> Dict[str, Dict[str, Optional[float]]]:
    """Per group and metric: mean over the group's scenes, then over sampling seeds (None: empty group)."""
    out: Dict[str, Dict[str, Optional[float]]] = {}
    for group, mask in masks.items():
        out[group] = {m: (float(values[:, mask].mean(axis=1).mean()) if mask.any() else None)
                      for m, values in scene_metrics.items()}
    return out


def over_training_seeds(runs: Sequence[Mapping[str, Mapping[str, Optional[float]]]]) -> Dict[str, Dict[str, Optional[dict]]]:
    """``seed_statistics`` over the training seeds of each group's metric (a deterministic planner
    evaluated once gives n = 1: its mean, no interval)."""
    out: Dict[str, Dict[str, Optional[dict]]] = {}
    for group in runs[0]:
        out[group] = {}
        for metric in runs[0][group]:
            values = [run[group][metric] for run in runs]
            out[group][metric] = None if any(v is None for v in values) else asdict(seed_statistics(values))
    return out


def intervals_separate(better: Mapping[str, float], worse: Mapping[str, float]) -> bool:
    """Whether ``better``'s 95% interval lies entirely below ``worse``'s (lower is better); a planner
    without an interval (one run) counts as its mean."""
    def bounds(stats):
        low, high = stats["ci95_low"], stats["ci95_high"]
        return (stats["mean"], stats["mean"]) if low is None or not np.isfinite(low) else (low, high)

    return bounds(better)[1] < bounds(worse)[0]


# the vision goal's pairs (seeing, other): WA-JEPA against its blind twin and the ego-status MLP (the goal),
# then the regression variant against its own blind twin (do the cameras count where the future is regressed?)
VISION_PAIRS = (("wajepa", "blind"), ("wajepa", "ego_mlp"), ("regression", "regression_blind"))

def goal_name(key: str) -> str:
    """How a goal's text names planner ``key`` (WA-JEPA by its name, the others by their keys)."""
    return "WA-JEPA" if key == "wajepa" else key


# the paper's directional claims (better, worse, claim): judged in held-out ADE here, in PDMS by ``pdms.pdms_goals``
PAPER_CLAIMS = (("wajepa", "no_stage1", "Stage 1 > no Stage 1"), ("wajepa", "regression", "flow > regression"),
                ("wajepa", "cascaded", "joint > cascaded"))


def goal_checks(summary: Mapping[str, Mapping[str, Mapping[str, dict]]]) -> List[Dict[str, object]]:
    """The study's goals, each with its verdict and the numbers it rests on (``summary``: planner ->
    group -> metric -> statistics)."""
    checks: List[Dict[str, object]] = []

    def stat(planner, group, metric):
        return (summary.get(planner) or {}).get(group, {}).get(metric)

    def add(goal, ok, numbers):
        checks.append({"goal": goal, "met": bool(ok) if ok is not None else None, "numbers": numbers})

    for metric in ("ade", "collision_rate"):
        for mine, other in VISION_PAIRS:
            a, b = stat(mine, "vision", metric), stat(other, "vision", metric)
            if a is None or b is None:
                continue
            # one training seed gives no interval: the goal cannot be judged (n/a), not met by default
            verdict = None if a["n"] < 2 else a["mean"] < b["mean"] and intervals_separate(a, b)
            add(f"vision scenes: {goal_name(mine)} {metric} below {other}'s, 95% intervals apart", verdict,
                {mine: a["mean"], other: b["mean"]})
    a, b = stat("wajepa", "free", "ade"), stat("ego_mlp", "free", "ade")
    if a is not None and b is not None:
        add("free-driving scenes: WA-JEPA ADE within 10% of the ego-status MLP's", a["mean"] <= 1.10 * b["mean"],
            {"wajepa": a["mean"], "ego_mlp": b["mean"]})
    for better, worse, claim in PAPER_CLAIMS:
        a, b = stat(better, "all", "ade"), stat(worse, "all", "ade")
        if a is not None and b is not None:
            add(f"paper's claim {claim} (ADE, all held-out scenes)", a["mean"] < b["mean"],
                {better: a["mean"], worse: b["mean"], "intervals_apart": intervals_separate(a, b)})
    return checks
