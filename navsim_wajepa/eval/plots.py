"""PNG plots of the demo: BEV trajectories, the target-referenced PCA of future latents (as
in the paper's flow-vs-regression figure), and loss curves. Files are written atomically."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np

from ..fileio import atomic_path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    finally:
        _pyplot().close(fig)
    return Path(path)


def plot_bev_trajectories(path: Path, ground_truth: np.ndarray, predictions: np.ndarray,
                          baselines: Optional[Dict[str, np.ndarray]] = None, polygons: Optional[Sequence] = None,
                          titles: Optional[Sequence[str]] = None, max_scenes: int = 6) -> Path:
    """Bird's-eye view of several scenes: ground truth ``[N, T, 3]``, WA-JEPA seeds
    ``[N, S, T, 3]``, baselines ``{name: [N, T, 3]}``, and optionally each scene's drivable
    area (a shapely polygon in the current ego frame). x forward is drawn up, y left to the left."""
    plt = _pyplot()
    n = min(max_scenes, ground_truth.shape[0])
    cols = min(3, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4.4 * rows), squeeze=False)
    for i in range(rows * cols):
        ax = axes[i // cols][i % cols]
        if i >= n:
            ax.axis("off")
            continue
        if polygons is not None and polygons[i] is not None:
            geoms = getattr(polygons[i], "geoms", [polygons[i]])
            for g in geoms:
                x, y = g.exterior.xy
                ax.fill(-np.asarray(y), np.asarray(x), color="0.9", zorder=0)
        for s in range(predictions.shape[1]):
            ax.plot(-predictions[i, s, :, 1], predictions[i, s, :, 0], color="tab:blue", alpha=0.35, lw=1,
                    label="WA-JEPA seeds" if s == 0 else None)
        for (name, traj), color in zip((baselines or {}).items(), ("tab:orange", "tab:green", "tab:purple")):
            ax.plot(-traj[i, :, 1], traj[i, :, 0], "--", color=color, lw=1.5, label=name)
        ax.plot(-ground_truth[i, :, 1], ground_truth[i, :, 0], "k.-", lw=2, label="ground truth")
        ax.plot([0], [0], "r^", ms=8)
        # Frame the trajectories, not the (much larger) drivable area around them.
        pts = [ground_truth[i, :, :2], predictions[i, :, :, :2].reshape(-1, 2), np.zeros((1, 2))]
        pts += [traj[i, :, :2] for traj in (baselines or {}).values()]
        xy = np.concatenate(pts)
        centre = (xy.max(0) + xy.min(0)) / 2
        half = max(float((xy.max(0) - xy.min(0)).max()) / 2 + 5.0, 10.0)
        ax.set_xlim(-centre[1] - half, -centre[1] + half)
        ax.set_ylim(centre[0] - half, centre[0] + half)
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(titles[i] if titles else f"scene {i}", fontsize=9)
        ax.set_xlabel("-y [m] (left is left)")
        ax.set_ylabel("x [m] (forward)")
        if i == 0:
            ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Held-out synthetic scenes: predicted vs ground-truth trajectories (4 s)")
    return _save(fig, path)


def plot_pca_maps(path: Path, panels: Dict[str, Dict[str, np.ndarray]]) -> Path:
    """Target-referenced PCA maps: ``panels[method] = {"target": [T', H', W', 3], "pred": ...}``
    in [0, 1] RGB (one camera, one scene); each column is one future tubelet (two frames)."""
    plt = _pyplot()
    methods = list(panels)
    steps = next(iter(panels.values()))["target"].shape[0]
    fig, axes = plt.subplots(2 * len(methods), steps, figsize=(2.6 * steps, 1.6 * 2 * len(methods)), squeeze=False)
    for m, method in enumerate(methods):
        for r, kind in enumerate(("target", "pred")):
            row = 2 * m + r
            for t in range(steps):
                ax = axes[row][t]
                ax.imshow(np.clip(panels[method][kind][t], 0, 1), interpolation="nearest")
                ax.set_xticks([])
                ax.set_yticks([])
                if t == 0:
                    ax.set_ylabel(f"{method}\n{'EMA target' if kind == 'target' else 'prediction'}", fontsize=8)
                if row == 0:
                    ax.set_title(f"future frames {2 * t + 1}-{2 * t + 2}", fontsize=8)
    fig.suptitle("Target-referenced PCA of future latents (a PCA basis fitted per method on its targets)")
    return _save(fig, path)


def plot_loss_curves(path: Path, curves: Dict[str, Sequence[float]]) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, values in curves.items():
        values = np.asarray(values, dtype=np.float64)
        if values.size == 0:
            continue
        ax.plot(np.arange(1, values.size + 1), values, alpha=0.3)
        window = max(1, values.size // 20)
        smooth = np.convolve(values, np.ones(window) / window, mode="valid")
        ax.plot(np.arange(window, values.size + 1), smooth, label=name)
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_group_bars(path: Path, summary: Dict[str, Dict[str, Dict[str, Optional[dict]]]], groups: Sequence[str],
                    metric: str, ylabel: str) -> Path:
    """Grouped bars: one group per scene set (``groups``), one bar per planner (``summary[planner][group]
    [metric]`` = seed statistics), with the 95% t-interval over training seeds as error bars."""
    plt = _pyplot()
    planners = list(summary)
    width = 0.8 / max(len(planners), 1)
    fig, ax = plt.subplots(figsize=(max(8.0, 1.3 * len(groups) * max(1, len(planners)) * 0.35), 4.5))
    x = np.arange(len(groups))
    for i, name in enumerate(planners):
        means, lows, highs = [], [], []
        for group in groups:
            stats = summary[name].get(group, {}).get(metric)
            mean = np.nan if stats is None else stats["mean"]
            low = stats.get("ci95_low") if stats else None
            high = stats.get("ci95_high") if stats else None
            ok = low is not None and np.isfinite(low)
            means.append(mean)
            lows.append(mean - low if ok else 0.0)
            highs.append(high - mean if ok else 0.0)
        ax.bar(x + (i - (len(planners) - 1) / 2) * width, means, width, yerr=[lows, highs], capsize=2, label=name)
    ax.set_xticks(x)
    ax.set_xticklabels(groups, rotation=20)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(f"{ylabel} per situation (held-out logs; bars: 95% t-interval over training seeds)")
    return _save(fig, path)


def plot_learning_curves(path: Path, curves: Dict[str, Dict], panels: Sequence[str],
                         constants: Optional[Dict[str, Dict[str, float]]] = None, ylabel: str = "ADE [m]",
                         title: str = "{group} scenes (held-out logs)") -> Path:
    """Held-out metric against training samples, one panel per scene group: per planner the mean over
    training seeds with its 95% t-interval as a band (``curves[label] = {"samples": [...], "groups":
    {group: [seed statistics or None per point]}}``); ``constants[label][group]``: a horizontal line
    (an untrained planner such as constant velocity)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4.2), squeeze=False)
    for ax, group in zip(axes[0], panels):
        for label, curve in curves.items():
            rows = curve["groups"].get(group) or []
            points = [(x, r) for x, r in zip(curve["samples"], rows) if r is not None]
            if not points:
                continue
            x = np.array([p[0] for p in points], dtype=np.float64)
            mean = np.array([p[1]["mean"] for p in points])
            line, = ax.plot(x, mean, marker="o", markersize=3, label=label)
            low = np.array([p[1]["ci95_low"] for p in points], dtype=np.float64)
            high = np.array([p[1]["ci95_high"] for p in points], dtype=np.float64)
            if np.all(np.isfinite(low)):
                ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2)
        for label, values in (constants or {}).items():
            if values.get(group) is not None:
                ax.axhline(values[group], color="grey", linestyle="--", linewidth=1, label=label)
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(plt.NullFormatter())  # label the decades only
        ax.set_xlabel("training samples")
        ax.set_ylabel(ylabel)
        ax.set_title(title.format(group=group))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Learning curves: held-out metric against training samples (bands: 95% t-interval over training seeds)")
    return _save(fig, path)
