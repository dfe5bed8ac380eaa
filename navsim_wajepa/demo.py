"""``wajepa demo``: the whole WA-JEPA pipeline on the embedded synthetic world, on a CPU.

1. writes a synthetic OpenScene-format world (training logs and held-out logs);
2. pre-trains a small Stage 1 twice (flow matching, and the regression ablation) on the
   training logs;
3. trains Stage 2 from the flow Stage-1 checkpoint through the agent code path NAVSIM uses
   (builders -> default collate -> ``forward`` then ``compute_loss``, Lightning);
4. evaluates on held-out scenes with 10 seeds against constant velocity and an ego-status
   MLP (open-loop metrics, NOT PDMS), with the 10-seed statistics and the temporal
   representation metrics of flow vs regression;
5. writes PNG plots (BEV trajectories, target-referenced PCA, loss curves) and a JSON of all
   numbers into the output folder.

Everything is tiny on purpose (64x128 images, a 2-block ViT): the demo shows the pipeline
works end to end and that learning happens, not the paper's numbers.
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
from tqdm.auto import tqdm

from .agent.agent import WAJEPAAgent
from .agent.config import DEFAULT_SEEDS, WAJEPAAgentConfig
from .agent.normalization import compute_action_stats
from .data.openscene import OpenSceneLogs
from .devkit import SceneFilter, SensorConfig, TrajectorySampling
from .eval import openloop
from .eval.baselines import constant_velocity_trajectory, train_ego_mlp
from .eval.stats import format_table, seed_statistics
from .eval.temporal import target_referenced_pca, temporal_metrics
from .fileio import atomic_write_text
from .train.navsim_loop import SceneFeatureDataset, scene_entries, train_agent
from .train.pretrain import Stage1Module, compose_config, run_pretrain


@dataclass
class DemoSettings:
    train_logs: int = 3
    test_logs: int = 1
    frames: int = 40
    render_size: tuple = (256, 144)  # (W, H) of the rendered 16:9 camera images
    # (H, W) the model sees. 32x64 (2x4 tokens per camera and tubelet) keeps a CPU step near
    # 50 ms; at 64x128 the tiny model needs ~4x the time for the same held-out ADE.
    image_size: tuple = (32, 64)
    stage1_steps: int = 200
    stage2_steps: int = 1200
    batch_size: int = 8
    mlp_steps: int = 600

    @classmethod
    def quick(cls) -> DemoSettings:
        return cls(train_logs=3, test_logs=1, frames=40, stage1_steps=60, stage2_steps=600, mlp_steps=300)


def _tiny_agent_config(settings: DemoSettings, stats: Dict[str, Any], stage1_checkpoint: Optional[str]) -> WAJEPAAgentConfig:
    return WAJEPAAgentConfig(
        encoder_arch="vit_tiny", activation_checkpointing=False, image_size=settings.image_size,
        predictor_width=64, predictor_depth=2, predictor_heads=4, lr_encoder=1e-3, lr_scene_projector=3e-3,
        lr_predictor=3e-3, warmup_steps=20, total_steps=settings.stage2_steps, ema_momentum=0.99,
        autocast_dtype=None, stage1_checkpoint=stage1_checkpoint,
        action_mean=stats["action_mean"], action_std=stats["action_std"],
    )


def _stage1(world: Path, split: str, out: Path, settings: DemoSettings, objective: str) -> Dict[str, Any]:
    overrides = [
        f"data.root={world}", f"data.split={split}", f"data.image_size=[{settings.image_size[0]},{settings.image_size[1]}]",
        f"data.batch_size={settings.batch_size}", f"data.val_fraction={settings.test_logs / (settings.train_logs + settings.test_logs)}",
        f"output_dir={out}", f"trainer.max_steps={settings.stage1_steps}", f"optim.total_steps={settings.stage1_steps}",
        f"model.future_objective={objective}", "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false",
        "trainer.check_val_every_n_epoch=100000", "optim.lr_encoder=1e-3", "optim.lr_predictor=3e-3",
        "optim.lr_scene_projector=3e-3", "model.predictor_width=64",
    ]
    return run_pretrain(compose_config(overrides, "pretrain_tiny"))


def _held_out_clips(world: Path, split: str, settings: DemoSettings, held_out: List[str]) -> torch.Tensor:
    """Up to 16 Stage-1 clips (4 history + 8 future frames) of the held-out logs, loaded once."""
    from .data.openscene import ClipDataset, ClipIndex

    index = ClipIndex.from_data_root(world, split, num_history_frames=4, num_future_frames=8, log_names=held_out)
    dataset = ClipDataset(index, settings.image_size)
    picks = list(range(len(index.windows)))[::4][:16]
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
    from .world import write_world

    started = time.time()
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    split = "demo"
    world = out_dir / "world"
    timings: Dict[str, float] = {}

    def stamp(name: str, since: float) -> float:
        timings[name] = round(time.time() - since, 1)
        return time.time()

    t = time.time()
    num_logs = settings.train_logs + settings.test_logs
    write_world(world, split=split, num_logs=num_logs, num_frames=settings.frames, seed=seed,
                image_size=settings.render_size, maps=False, write_lidar=False, progress=progress)
    t = stamp("world", t)
    scene_filter = SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1)
    logs_reader = OpenSceneLogs.from_data_root(world, split, scene_filter=scene_filter)
    # Same windows without the camera decode, for what only needs poses and boxes (action
    # statistics, held-out geometry); SceneFeatureDataset builds the sensor scenes itself.
    poses_reader = OpenSceneLogs.from_data_root(world, split, scene_filter=scene_filter,
                                                sensor_config=SensorConfig.build_no_sensors())
    log_names = sorted(logs_reader.get_tokens_list_per_log())
    train_names, held_out = log_names[:settings.train_logs], log_names[settings.train_logs:]
    entries = scene_entries(logs_reader)
    train_entries = [e for e in entries if e[0] in train_names]
    test_entries = [e for e in entries if e[0] in held_out]

    # Stage 1 (flow, and the regression ablation), on the training logs; the held-out logs are
    # Stage 1's validation split (ClipDataModule holds out the last logs by name).
    stage1 = {}
    for objective in ("flow", "regression"):
        stage1[objective] = _stage1(world, split, out_dir / f"stage1_{objective}", settings, objective)
    t = stamp("stage1", t)

    # Stage 2 through NAVSIM's loop shape.
    stats = compute_action_stats([np.asarray(poses_reader.get_scene_from_token(token).get_future_trajectory(8).poses)
                                  for _, token, _ in train_entries])
    cfg = _tiny_agent_config(settings, stats, stage1["flow"]["checkpoint"])
    sampling = TrajectorySampling(time_horizon=4, interval_length=0.5)
    agent = WAJEPAAgent(sampling, cfg)
    train_set = SceneFeatureDataset(train_entries, agent.get_feature_builders(), agent.get_target_builders(),
                                    progress=progress)
    test_set = SceneFeatureDataset(test_entries, agent.get_feature_builders(), agent.get_target_builders(),
                                   progress=progress)
    stage2_losses: List[float] = []

    import pytorch_lightning as pl

    class LossRecorder(pl.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            stage2_losses.append(float(outputs["loss"]) if isinstance(outputs, dict) else float(outputs))

    train_agent(agent, train_set, max_epochs=10_000, max_steps=settings.stage2_steps, batch_size=settings.batch_size,
                seed=seed, progress=progress, extra_callbacks=[LossRecorder()])
    t = stamp("stage2", t)

    # Held-out evaluation: 10 seeds as a batch axis, baselines, open-loop metrics.
    agent.eval()
    loader = torch.utils.data.DataLoader(test_set, batch_size=16, shuffle=False)
    preds, gts, egos, hist = [], [], [], []
    for features, targets in tqdm(loader, desc="10-seed evaluation", disable=not progress):
        preds.append(agent.sample_trajectories(features, DEFAULT_SEEDS))
        gts.append(targets["trajectory"])
        egos.append(features["ego_state"])
        hist.append(features["history_actions"])
    pred = torch.cat(preds).numpy()  # [N, S, 8, 3]
    gt = torch.cat(gts).numpy()
    ego = torch.cat(egos)
    cv = constant_velocity_trajectory(ego).numpy()
    train_loader = torch.utils.data.DataLoader(train_set, batch_size=64, shuffle=False)
    train_ego = torch.cat([f["ego_state"] for f, _ in train_loader])
    train_traj = torch.cat([tg["trajectory"] for _, tg in train_loader])
    mlp = train_ego_mlp(train_ego, train_traj, steps=settings.mlp_steps, seed=seed)
    mlp_pred = mlp(ego).detach().numpy()

    boxes, polygons = _scene_geometry(test_entries, poses_reader, world, split)
    wajepa = openloop.evaluate_open_loop(np.transpose(pred, (1, 0, 2, 3)), gt, boxes=boxes, polygons=polygons)
    baseline_cv = openloop.evaluate_open_loop(cv, gt, boxes=boxes, polygons=polygons)
    baseline_mlp = openloop.evaluate_open_loop(mlp_pred, gt, boxes=boxes, polygons=polygons)
    per_seed_ade = wajepa["per_seed"]["ade"]
    ade_stats = seed_statistics(per_seed_ade)
    t = stamp("evaluation", t)

    clips = _held_out_clips(world, split, settings, held_out)
    temporal = {obj: _temporal(stage1[obj]["checkpoint"], clips) for obj in stage1}
    t = stamp("temporal_metrics", t)

    plots = _plots(out_dir, gt, pred, cv, mlp_pred, polygons, stage1, stage2_losses, temporal)
    timings["total"] = round(time.time() - started, 1)
    results = {
        "settings": {k: list(v) if isinstance(v, tuple) else v for k, v in vars(settings).items()},
        "world": {"train_logs": train_names, "held_out_logs": held_out, "num_train_scenes": len(train_entries),
                  "num_test_scenes": len(test_entries)},
        "open_loop": {"wa_jepa_mean_over_seeds": _scalars(wajepa), "constant_velocity": _scalars(baseline_cv),
                      "ego_status_mlp": _scalars(baseline_mlp)},
        "wa_jepa_ade_seed_statistics": vars(ade_stats),
        "wa_jepa_per_seed": wajepa["per_seed"],
        "temporal_metrics": {obj: temporal[obj]["metrics"] for obj in temporal},
        "losses": {"stage1_flow": stage1["flow"]["losses"], "stage1_regression": stage1["regression"]["losses"],
                   "stage2": stage2_losses},
        "timings_s": timings, "plots": plots,
    }
    atomic_write_text(out_dir / "results.json", json.dumps(results, indent=2, default=float))
    results["table"] = results_table(results)
    atomic_write_text(out_dir / "results.md", results["table"] + "\n")
    return results


def _scalars(metrics: Dict[str, Any]) -> Dict[str, float]:
    return {k: float(v) for k, v in metrics.items() if k in ("ade", "fde", "collision_rate", "drivable_area_violation_rate")}


def _scene_geometry(entries, logs: OpenSceneLogs, world: Path, split: str):
    """Other vehicles' boxes at each future step in the current ego frame, and the drivable
    area in the current ego frame, per held-out scene (scenes read from ``logs``; a reader
    without sensors is enough)."""
    from .world import load_world_geometry

    drivable: Dict[str, Any] = {}
    boxes, polygons = [], []
    for log_name, token, _ in entries:
        scene = logs.get_scene_from_token(token)
        nh = scene.scene_metadata.num_history_frames
        current = scene.frames[nh - 1].ego_status.ego_pose
        future = np.asarray(scene.get_future_trajectory(8).poses)  # frames nh .. nh+7 in the current frame
        boxes.append([openloop.boxes_to_current_frame(np.asarray(frame.annotations.boxes), pose_in_current)
                      for frame, pose_in_current in zip(scene.frames[nh:nh + 8], future)])
        if log_name not in drivable:
            drivable[log_name] = load_world_geometry(world, split, log_name)["drivable_area"]
        polygons.append(openloop.world_to_ego_polygon(drivable[log_name], current))
    return boxes, polygons


def _plots(out_dir: Path, gt, pred, cv, mlp_pred, polygons, stage1, stage2_losses, temporal) -> Dict[str, str]:
    from .eval import plots

    pick = np.unique(np.linspace(0, len(gt) - 1, min(6, len(gt))).round().astype(int))  # spread over the logs
    paths = {
        "bev_trajectories": plots.plot_bev_trajectories(
            out_dir / "bev_trajectories.png", gt[pick], pred[pick],
            {"constant velocity": cv[pick], "ego-status MLP": mlp_pred[pick]},
            polygons=[polygons[i] for i in pick], titles=[f"held-out scene {i}" for i in pick]),
        "pca_future_latents": plots.plot_pca_maps(out_dir / "pca_future_latents.png",
                                                  {"flow matching": temporal["flow"]["pca"],
                                                   "regression": temporal["regression"]["pca"]}),
        "loss_curves": plots.plot_loss_curves(out_dir / "loss_curves.png",
                                              {"Stage 1 (flow)": stage1["flow"]["losses"],
                                               "Stage 1 (regression)": stage1["regression"]["losses"],
                                               "Stage 2 (flow, joint)": stage2_losses}),
    }
    return {k: str(v) for k, v in paths.items()}


def results_table(results: Dict[str, Any]) -> str:
    ol = results["open_loop"]
    ade = results["wa_jepa_ade_seed_statistics"]
    lines = [
        f"Held-out synthetic scenes: {results['world']['num_test_scenes']} (open-loop metrics, not PDMS)",
        "",
        "| planner | ADE [m] | FDE [m] | collision rate | drivable-area violations |",
        "|---|---|---|---|---|",
    ]
    for name, key in (("WA-JEPA (mean of 10 seeds)", "wa_jepa_mean_over_seeds"), ("constant velocity", "constant_velocity"),
                      ("ego-status MLP", "ego_status_mlp")):
        m = ol[key]
        lines.append(f"| {name} | {m['ade']:.3f} | {m['fde']:.3f} | {m['collision_rate']:.3f} | "
                     f"{m['drivable_area_violation_rate']:.3f} |")
    lines += ["", "WA-JEPA ADE over 10 seeds:", "",
              format_table({"ADE [m]": _stats_obj(ade)}, "md", decimals=4), "",
              "Temporal representation metrics (Stage 1, held-out clips):", "",
              "| future objective | Delta_dir (lower is better) | R_Delta (closer to 1 is better) |", "|---|---|---|"]
    for obj, m in results["temporal_metrics"].items():
        lines.append(f"| {obj} | {m['delta_dir']:.4f} | {m['r_delta']:.4f} |")
    return "\n".join(lines)


def _stats_obj(d: Dict[str, Any]):
    from .eval.stats import SeedStats

    return SeedStats(**d)


def demo_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="wajepa demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("wajepa_demo"), help="output folder (default ./wajepa_demo)")
    parser.add_argument("--quick", action="store_true", help="smaller world and fewer steps (under 2 minutes)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, min(os.cpu_count() or 1, 4)))
    settings = DemoSettings.quick() if args.quick else DemoSettings()
    results = run_demo(args.out, settings, seed=args.seed, progress=not args.no_progress)
    print()
    print(results["table"])
    print()
    print(f"plots, results.json and results.md are in {args.out.resolve()} ({results['timings_s']['total']} s)")
    return 0
