"""The study's outputs: ``results.json`` (every number), ``results.md`` (the tables and the goals'
verdicts) and the plots (metrics per situation and planner with 95% intervals; BEV examples of
vision scenes)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from ..fileio import atomic_write_text
from ..world.situations import situation_tags, vision_situations
from .metrics import METRIC_LABELS, group_names
from .protocol import planner as planner_spec


def interval_cell(stats: Optional[Mapping[str, Any]], decimals: int = 2) -> str:
    """``mean [low, high]`` (95% t-interval over training seeds), or the mean alone for one run."""
    if stats is None:
        return "–"
    mean = stats["mean"]
    low, high = stats.get("ci95_low"), stats.get("ci95_high")
    if low is None or not math.isfinite(low):
        return f"{mean:.{decimals}f}"
    return f"{mean:.{decimals}f} [{low:.{decimals}f}, {high:.{decimals}f}]"


def _table(results: Mapping[str, Any], groups, metric: str, decimals: int) -> List[str]:
    counts = results["world"]["test_scenes_per_group"]
    head = "| planner | " + " | ".join(f"{g} (n={counts[g]})" for g in groups) + " |"
    lines = [head, "|---" * (len(groups) + 1) + "|"]
    for planner in results["planners"].values():
        n_runs = len(planner["runs"])
        cells = [interval_cell(planner["summary"][g][metric], decimals) for g in groups]
        lines.append(f"| {planner['label']} ({n_runs} run{'s' if n_runs > 1 else ''}) | " + " | ".join(cells) + " |")
    return lines


def results_table(results: Mapping[str, Any]) -> str:
    s = results["settings"]
    w = results["world"]
    if not results["planners"]:  # a Stage-1-only run: its curves and the budget they give
        return "\n".join([*stage1_curves_table(results), "", *budget_rule_lines(results.get("budget_rule") or {})])
    lines = [
        f"Held-out logs of a `vision` world: {w['test_scenes']} scenes ({w['train_scenes']} training scenes); "
        f"open-loop metrics (not PDMS), mean over {len(s['sampling_seeds'])} sampling seeds"
        f"{' (each scene its own noise)' if s.get('open_loop_noise') == 'per_scene' else ''}, "
        f"[95% t-interval over {len(s['training_seeds'])} training seeds].",
        "",
        "ADE [m] (lower is better):",
        "",
    ]
    lines += _table(results, ("all", "vision", "free"), "ade", 2)
    lines += ["", "Collision rate (share of scenes whose predicted ego box overlaps another object's):", ""]
    lines += _table(results, ("all", "vision", "free"), "collision_rate", 3)
    lines += ["", "ADE [m] per situation:", ""]
    lines += _table(results, situation_tags(), "ade", 2)
    lines += ["", "Collision rate per situation:", ""]
    lines += _table(results, situation_tags(), "collision_rate", 3)
    lines += ["", "FDE [m] and drivable-area violations, all held-out scenes:", "",
              "| planner | FDE [m] | drivable-area violations |", "|---|---|---|"]
    for planner in results["planners"].values():
        lines.append(f"| {planner['label']} | {interval_cell(planner['summary']['all']['fde'])} | "
                     f"{interval_cell(planner['summary']['all']['drivable_area_violation_rate'], 3)} |")
    if results.get("curves"):
        lines += ["", *curves_table(results)]
    if results.get("stage1_curves"):
        lines += ["", *stage1_curves_table(results)]
    if results.get("budget_rule"):
        lines += ["", *budget_rule_lines(results["budget_rule"])]
    if results.get("probe", {}).get("sources"):
        lines += ["", *probe_table(results["probe"])]
    if results.get("pdms"):
        lines += ["", "PDMS, NAVSIM's one-stage scorer on the held-out logs (NAVSIM v2's one-stage score, its extended "
                  "PDMS: `wajepa score` labels the same column EPDMS):", "", results["pdms"]["table"]]
        if results["pdms"].get("sub_score_table"):
            lines += ["", "PDMS and NAVSIM's sub-scores, all held-out scenes (read from NAVSIM's CSV columns):", "",
                      results["pdms"]["sub_score_table"]]
    if results["goals"]:
        lines += ["", "Goals (lower ADE and collision rate, higher PDMS are better):", ""]
    for check in results["goals"]:
        verdict = "met" if check["met"] else ("not met" if check["met"] is not None else "n/a (one training seed, no interval)")
        numbers = ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in check["numbers"].items())
        lines.append(f"- {check['goal']}: **{verdict}** ({numbers})")
    return "\n".join(lines)


def curves_table(results: Mapping[str, Any], group: str = "all") -> List[str]:
    """Held-out ADE at every curve point, and whether each training seed's curve has converged."""
    from .curves import CONVERGED_CHANGE

    sampled = [key for key in results["curves"] if planner_spec(key).kind == "wajepa"]
    noise = (f"WA-JEPA's sampling seeds {results['settings']['curve_seeds']}, the other planners deterministic"
             if sampled else "deterministic planners, no sampling")
    lines = [f"Learning curves: held-out ADE [m] on {group} scenes at each curve point ({noise}); "
             f"converged: ADE changed by less than {CONVERGED_CHANGE:.0%} between the last two points.", ""]
    for key, curve in results["curves"].items():
        lines.append(_curve_line(results["planners"][key]["label"], curve, group, 2))
    return lines


def _curve_line(label: str, curve: Mapping[str, Any], group: str, decimals: int) -> str:
    """One curve of ``curve_summary``'s shape: every point with its interval, and each seed's convergence."""
    cells = [f"{step} steps ({samples} samples): {interval_cell(row, decimals)}"
             for step, samples, row in zip(curve["steps"], curve["samples"], curve["groups"][group])]
    verdicts = ", ".join({True: "yes", False: "no", None: "n/a"}[c] for c in curve["converged"])
    return f"- {label}: " + "; ".join(cells) + f". Converged (per training seed): {verdicts}"


def stage1_curves_table(results: Mapping[str, Any]) -> List[str]:
    """The held-out Stage-1 loss at every Stage-1 curve point, per Stage-1 variant."""
    from .curves import CONVERGED_CHANGE

    lines = [f"Stage-1 curves: the Stage-1 loss on {results['settings']['stage1_curve_clips']} held-out clips at most "
             f"(the same masks, flow times and noise at every point); converged: changed by less than "
             f"{CONVERGED_CHANGE:.0%} between the last two points.", ""]
    for variant, curve in results["stage1_curves"].items():
        lines.append(_curve_line(f"Stage 1 `{variant}`", curve, "held-out", 4))
    return lines


def budget_rule_lines(rule: Mapping[str, Optional[int]]) -> List[str]:
    """What docs/study.md's budget rule reads off these curves (``StudyRunner._budget_rule``)."""
    sources = {"stage1_steps": "Stage 1, from the paper recipe's held-out Stage-1 loss",
               "stage2_steps": "Stage 2, from WA-JEPA blind's held-out ADE",
               "mlp_steps": "the MLPs, from both MLPs' held-out ADE"}
    lines = ["Budget rule (docs/study.md): the smallest curve step at which every training seed has converged:", ""]
    for key, step in rule.items():
        found = f"**{step} steps**" if step is not None else "**not found** (no curve step converged for every seed)"
        lines.append(f"- {sources.get(key, key)}: {found}")
    return lines


def probe_table(probe: Mapping[str, Any]) -> List[str]:
    """The frozen-feature probe: balanced accuracy and per-tag recall of each feature source."""
    labels = {"stage1": "Stage-1 encoder (the paper's recipe)", "random_init": "random initialisation",
              "blind": "blind Stage-1 encoder (grey images)"}
    tags = [k for k in next(iter(probe["sources"].values())) if k.startswith("recall_")]
    lines = [f"Frozen-feature probe (an attentive probe on Z_ctx, trained on the training logs, scored on the held-out "
             f"logs; balanced accuracy over the situation tags, chance {probe['chance_balanced_accuracy']:.3f}):", "",
             "| features | balanced accuracy | " + " | ".join(t[len("recall_"):] for t in tags) + " |",
             "|---" * (len(tags) + 2) + "|"]
    for source, scores in probe["sources"].items():
        lines.append(f"| {labels.get(source, source)} | {interval_cell(scores['balanced_accuracy'], 3)} | "
                     + " | ".join(interval_cell(scores[t], 2) for t in tags) + " |")
    return lines


def write_outputs(out_dir: Path, results: Dict[str, Any]) -> None:
    results["table"] = results_table(results)
    atomic_write_text(out_dir / "results.json", json.dumps(results, indent=1, default=json_default) + "\n")
    atomic_write_text(out_dir / "results.md", results["table"] + "\n")


def json_default(value: Any):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def write_plots(out_dir: Path, results: Mapping[str, Any], runner) -> Dict[str, str]:
    from ..eval import plots

    keys = list(results["planners"])
    groups = [g for g in group_names() if results["world"]["test_scenes_per_group"].get(g, 0) > 0]
    paths = {}
    for metric, name in (("ade", "situation_ade.png"), ("collision_rate", "situation_collisions.png")):
        if not keys:
            break  # a Stage-1-only run
        summary = {results["planners"][k]["label"]: results["planners"][k]["summary"] for k in keys}
        paths[metric] = str(plots.plot_group_bars(out_dir / name, summary, groups, metric, METRIC_LABELS[metric]))
    if results.get("curves"):
        curves = {results["planners"][k]["label"]: c for k, c in results["curves"].items()}
        constants = {}
        if "cv" in results["planners"]:
            cv = results["planners"]["cv"]["summary"]
            constants["constant velocity"] = {g: (cv[g]["ade"] or {}).get("mean") for g in ("vision", "free")}
        paths["learning_curves"] = str(plots.plot_learning_curves(out_dir / "learning_curves.png", curves, ("vision", "free"),
                                                                  constants))
    if results.get("stage1_curves"):
        curves = {f"Stage 1 {variant}": c for variant, c in results["stage1_curves"].items()}
        paths["stage1_curves"] = str(plots.plot_learning_curves(out_dir / "stage1_curves.png", curves, ("held-out",),
                                                                ylabel="Stage-1 loss", title="{group} clips"))
    first = runner.settings.training_seeds[0]
    examples = {key: preds[first] for key, preds in runner.predictions.items() if first in preds}
    if "wajepa" in examples:
        tags = np.asarray(runner.data.test_tags)
        onset = np.nonzero(np.isin(tags, vision_situations()) & ~runner.data.test_responding)[0]
        picks: List[int] = []
        for tag in vision_situations():  # one scene per vision situation first, spread over the logs
            picks += [int(i) for i in onset if tags[i] == tag][:1]
        picks = picks[:6]
        baselines = {label: examples[key][0][picks] for key, label in (("blind", "WA-JEPA blind"), ("ego_mlp", "ego-status MLP"),
                                                                        ("cv", "constant velocity")) if key in examples}
        paths["bev"] = str(plots.plot_bev_trajectories(
            out_dir / "bev_vision_scenes.png", runner.data.ground_truth[picks], np.transpose(examples["wajepa"][:, picks], (1, 0, 2, 3)),
            baselines, polygons=[runner.data.polygons[i] for i in picks], titles=[f"{tags[i]} (held-out scene {i})" for i in picks]))
    return paths
