"""``wajepa demo``: the whole WA-JEPA pipeline on the embedded synthetic world, on a CPU, and the one
comparison that says whether it learns from its cameras.

1. writes a ``vision`` world (``wajepa make-world --scenarios vision``): training logs, and held-out
   logs of another world seed; in most scenes the next 4 s are set by something only the cameras show;
2. pre-trains a small Stage 1 (flow matching, hybrid masks) on the training logs, and the same Stage 1
   on constant grey images for the blind twin;
3. trains Stage 2 from each through the agent code path NAVSIM uses (builders -> default collate ->
   ``forward`` then ``compute_loss``, Lightning): WA-JEPA and WA-JEPA blind, which sees no image at
   training or test and so has only the ego status and history poses;
4. evaluates both on the held-out logs with 10 seeds, against constant velocity and NAVSIM's ego-status
   MLP (open-loop metrics, NOT PDMS), overall and on the vision scenes; and the temporal
   representation metrics of Stage 1 with flow matching vs the regression ablation;
5. writes PNG plots and a JSON of all numbers into the output folder.

It is ``wajepa study``'s protocol with one training seed and four planners; the study runs all the
ablations with three training seeds and gives intervals (``docs/study.md``). Everything is tiny on
purpose (32 x 64 inputs, a 2-block ViT): it shows the pipeline works end to end and what the cameras
are worth at this size, not the paper's numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch

from .agent.config import DEFAULT_SEEDS
from .eval.stats import SeedStats, format_table, seed_statistics
from .fileio import atomic_write_text, check_output_dir
from .model.temporal import target_referenced_pca, temporal_metrics
from .study import report as study_report
from .study.protocol import StudySettings
from .study.run import StudyRunner
from .study.stage1 import TEST_SPLIT, run_stage1, stage1_name
from .train.pretrain import Stage1Module

DEMO_PLANNERS = ("cv", "ego_mlp", "wajepa", "blind")


@dataclass
class DemoSettings:
    train_logs: int = 12
    test_logs: int = 4
    frames: int = 60
    # three Stage-1 runs (flow, blind, regression) and two Stage-2 runs, two cells at a time: < 10 min on 2 cores.
    # The study's curves were still falling at these lengths (docs/study.md), so the demo spends its 10 minutes on
    # training: Stage 1 past the 250 steps by which its held-out loss has fallen most of the way, Stage 2 twice
    # its first 600 steps
    stage1_steps: int = 250
    stage2_steps: int = 1200
    mlp_steps: int = 2000
    batch_size: int = 16

    @classmethod
    def quick(cls) -> DemoSettings:
        return cls(train_logs=4, test_logs=2, frames=40, stage1_steps=30, stage2_steps=150, mlp_steps=300)

    def study_settings(self, seed: int) -> StudySettings:
        return StudySettings(train_logs=self.train_logs, test_logs=self.test_logs, frames=self.frames, world_seed=seed,
                             training_seeds=(seed,), sampling_seeds=DEFAULT_SEEDS, batch_size=self.batch_size,
                             stage1_steps=self.stage1_steps, stage2_steps=self.stage2_steps, mlp_steps=self.mlp_steps,
                             planners=DEMO_PLANNERS)


def _held_out_clips(root: Path, image_size, max_clips: int = 16) -> torch.Tensor:
    """Up to 16 Stage-1 clips (4 history + 8 future frames) of the held-out logs."""
    from .data.clips import ClipDataset, ClipIndex

    index = ClipIndex.from_data_root(root, TEST_SPLIT, num_history_frames=4, num_future_frames=8)
    dataset = ClipDataset(index, image_size)
    picks = list(range(len(index.windows)))[::4][:max_clips]
    return torch.stack([dataset[i] for i in picks])


@torch.no_grad()
def _temporal(checkpoint: str, clips: torch.Tensor) -> Dict[str, Any]:
    """The appendix's temporal metrics of a Stage-1 model on held-out clips, and PCA maps."""
    model = Stage1Module.load_model(checkpoint)
    g = torch.Generator().manual_seed(0)
    pred, target = model.predict_future_one_step(clips[:, :, :4], clips[:, :, 4:], generator=g)
    grid = (clips.shape[0], clips.shape[1]) + tuple(model.future_grid) + (-1,)
    pred, target = pred.reshape(grid), target.reshape(grid)
    metrics = {k: float(v) for k, v in temporal_metrics(pred, target).items()}
    pca = target_referenced_pca(pred[0, 1], target[0, 1])  # one scene, front camera: [T', H', W', D]
    return {"metrics": metrics, "pca": {"target": np.asarray(pca.target_rgb), "pred": np.asarray(pca.pred_rgb)}}


def run_demo(out_dir: Path, settings: DemoSettings, seed: int = 0, progress: bool = True) -> Dict[str, Any]:
    out_dir = Path(out_dir)
    started = time.time()
    study = settings.study_settings(seed)
    # A rerun with the same settings reads the cells it already measured back; other settings are refused.
    # One torch thread per cell, as many cells at once as there are threads (the study's --jobs default).
    runner = StudyRunner(out_dir, study, progress, resume=True, jobs=torch.get_num_threads())
    results = runner.run()

    # Temporal representation metrics: the flow Stage 1 of WA-JEPA against the regression ablation.
    t = time.time()
    flow = runner.stage1[f"{stage1_name({})}/seed_{seed}"]
    regression = _regression_stage1(runner, study, seed)
    clips = _held_out_clips(runner.root, study.image_size)
    temporal = {"flow": _temporal(flow["checkpoint"], clips), "regression": _temporal(regression["checkpoint"], clips)}
    results["timings_s"]["temporal_metrics"] = round(time.time() - t, 1)

    plots = study_report.write_plots(out_dir, results, runner)
    from .eval import plots as plot_lib

    plots["pca_future_latents"] = str(plot_lib.plot_pca_maps(
        out_dir / "pca_future_latents.png", {"flow matching": temporal["flow"]["pca"], "regression": temporal["regression"]["pca"]}))
    plots["loss_curves"] = str(plot_lib.plot_loss_curves(out_dir / "loss_curves.png", {
        "Stage 1 (flow)": flow["losses"], "Stage 1 (regression)": regression["losses"],
        "Stage 2 WA-JEPA": results["stage2_losses"][f"wajepa/seed_{seed}"],
        "Stage 2 WA-JEPA blind": results["stage2_losses"][f"blind/seed_{seed}"]}))
    per_seed_ade = [_seed_value(runner, "wajepa", seed, s) for s in range(len(study.sampling_seeds))]
    results.update({
        "plots": plots,
        "temporal_metrics": {k: v["metrics"] for k, v in temporal.items()},
        "wa_jepa_ade_seed_statistics": vars(seed_statistics(per_seed_ade)),
        "wa_jepa_per_seed_ade": per_seed_ade,
    })
    results["timings_s"]["total"] = round(time.time() - started, 1)
    results["table"] = results_table(results)
    atomic_write_text(out_dir / "results.json", json.dumps(results, indent=1, default=study_report.json_default) + "\n")
    atomic_write_text(out_dir / "results.md", results["table"] + "\n")
    return results


def _regression_stage1(runner: StudyRunner, study: StudySettings, seed: int) -> Dict[str, Any]:
    """The regression ablation's Stage 1 (for the temporal metrics), as a cell of the demo's study."""
    overrides = {"future_objective": "regression"}
    name = f"stage1_{stage1_name(overrides)}/seed_{seed}"
    if not runner.store.is_done(name):
        started = time.time()
        result = run_stage1(runner.root, runner.store.start(name), study, overrides, seed)
        runner.store.finish(name, {"kind": "stage1", "seed": seed, "checkpoint": result["checkpoint"],
                                   "losses": result["losses"], "wall_s": round(time.time() - started, 1)})
    return runner.store.read(name)


def _seed_value(runner: StudyRunner, key: str, training_seed: int, sampling_index: int) -> float:
    """Held-out ADE of one sampling seed of one trained planner."""
    from .eval import openloop

    preds = runner.predictions[key][training_seed][sampling_index]
    return float(openloop.ade(preds, runner.data.ground_truth).mean())


def results_table(results: Dict[str, Any]) -> str:
    w = results["world"]
    counts = w["test_scenes_per_group"]
    lines = [
        f"Held-out logs of a `vision` world: {w['test_scenes']} scenes, {counts['vision']} of them vision scenes "
        f"(the next 4 s set by a red light, an obstacle, crossing pedestrians, a braking lead vehicle or a curve); "
        f"{w['train_scenes']} training scenes. Open-loop metrics, not PDMS; stochastic planners: mean of 10 seeds.",
        "",
        "| planner | ADE all [m] | ADE vision [m] | ADE free driving [m] | collisions all | collisions vision |",
        "|---|---|---|---|---|---|",
    ]
    for planner in results["planners"].values():
        s = planner["summary"]
        lines.append(f"| {planner['label']} | {s['all']['ade']['mean']:.3f} | {s['vision']['ade']['mean']:.3f} | "
                     f"{s['free']['ade']['mean']:.3f} | {s['all']['collision_rate']['mean']:.3f} | "
                     f"{s['vision']['collision_rate']['mean']:.3f} |")
    lines += ["", "WA-JEPA held-out ADE over its 10 sampling seeds:", "",
              format_table({"ADE [m]": SeedStats(**results["wa_jepa_ade_seed_statistics"])}, "md", decimals=4), "",
              "Temporal representation metrics (Stage 1, held-out clips):", "",
              "| future objective | Delta_dir (lower is better) | R_Delta (closer to 1 is better) |", "|---|---|---|"]
    for objective, m in results["temporal_metrics"].items():
        lines.append(f"| {objective} | {m['delta_dir']:.4f} | {m['r_delta']:.4f} |")
    return "\n".join(lines)


def demo_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="wajepa demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("wajepa_demo"), help="output folder (default ./wajepa_demo)")
    parser.add_argument("--quick", action="store_true", help="smaller world and fewer steps (under 2 minutes)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    check_output_dir(args.out)
    torch.set_num_threads(max(1, min(os.cpu_count() or 1, 4)))
    settings = DemoSettings.quick() if args.quick else DemoSettings()
    results = run_demo(args.out, settings, seed=args.seed, progress=not args.no_progress)
    print()
    print(results["table"])
    print()
    print(f"plots, results.json and results.md are in {args.out.resolve()} ({results['timings_s']['total']} s)")
    return 0
