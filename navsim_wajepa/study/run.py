"""``wajepa study``: does WA-JEPA learn to drive from its cameras, and do the paper's claims show?

It writes a ``vision`` world (``protocol.py``), trains every planner on its training logs through the
agent code NAVSIM uses (feature and target builders, NAVSIM's default collate, ``forward`` then
``compute_loss`` in a Lightning loop of NAVSIM's shape; Stage 1 through ``wajepa pretrain``'s
entry point), samples every trained planner on the held-out logs with the sampling seeds
(``agent.sample_trajectories``, as ``wajepa score`` does), and reports open-loop metrics per
situation tag with 95% t-intervals over training seeds (``metrics.py``, ``report.py``). With the
NAVSIM devkit importable, ``--pdms`` also scores the held-out logs with NAVSIM's own metric caching
and one-stage scorer (``pdms.py``).

Outputs in ``--out``: ``world/`` (the data), ``runs/`` (checkpoints), ``results.json``,
``results.md``, ``situation_ade.png``, ``situation_collisions.png``, ``bev_vision_scenes.png``.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from ..agent.agent import WAJEPAAgent
from ..agent.config import WAJEPAAgentConfig
from ..agent.normalization import compute_action_stats
from ..devkit import SceneFilter, SensorConfig, TrajectorySampling
from ..devkit.scene_loading import OpenSceneLogs
from ..devkit.training import SceneFeatureDataset, scene_entries, train_agent
from ..eval import openloop
from ..eval.baselines import constant_velocity_trajectory, train_ego_mlp
from ..fileio import OutputPathError, atomic_write_text
from ..train.pretrain import compose_config, run_pretrain
from .metrics import goal_checks, group_masks, group_values, over_training_seeds, per_scene_metrics
from .protocol import Planner, StudySettings, planner

TRAIN_SPLIT, TEST_SPLIT = "study_train", "study_test"
SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)


# ------------------------------------------------------------------------------------ data


def write_study_world(root: Path, settings: StudySettings, progress: bool = True) -> Dict[str, Any]:
    """The two splits of the study's vision world (reused when ``root`` already holds this exact world)."""
    from ..world import write_world

    stamp = root / "study_world.json"
    wanted = {"train_logs": settings.train_logs, "test_logs": settings.test_logs, "frames": settings.frames,
              "seed": settings.world_seed, "render_size": list(settings.render_size), "scenarios": "vision"}
    if stamp.is_file() and json.loads(stamp.read_text()) == wanted:
        return wanted
    # make-world's rule: replace only what this writer wrote. The stamp, written before the first split
    # (so an interrupted write is still ours), marks the folder as the study's; without it, data found
    # there is someone else's and is refused, never deleted.
    if not stamp.is_file():
        _refuse_foreign_world(root, stamp.name)
        atomic_write_text(stamp, json.dumps({**wanted, "complete": False}, indent=1) + "\n")
    for split, logs, seed in ((TRAIN_SPLIT, settings.train_logs, settings.world_seed),
                              (TEST_SPLIT, settings.test_logs, settings.world_seed + 1)):
        write_world(root, split=split, num_logs=logs, num_frames=settings.frames, seed=seed,
                    image_size=settings.render_size, maps=None, write_lidar=False, progress=progress, scenarios="vision",
                    overwrite=True)  # ours: the stamp says the study wrote this folder
    atomic_write_text(stamp, json.dumps(wanted, indent=1) + "\n")
    return wanted


def _refuse_foreign_world(root: Path, stamp_name: str) -> None:
    """``OutputPathError`` if ``root`` (without the study's stamp) holds data that writing the study's
    splits would replace, such as the user's own maps."""
    from ..world.write import conflicting_paths

    found = sorted({rel for split in (TRAIN_SPLIT, TEST_SPLIT) for rel in conflicting_paths(root, split)})
    if found:
        raise OutputPathError(f"{root} already holds {', '.join(found)}, which this command did not write (the folder "
                              f"has no {stamp_name}); choose another --out, or move that data away")


@dataclass
class StudyData:
    """The study's scenes: the training set and the held-out set as NAVSIM-style datasets (features
    and targets from the agent's builders, computed once and kept in memory), and for the held-out
    scenes their tags, ground truth and geometry."""

    train_set: SceneFeatureDataset
    test_set: SceneFeatureDataset
    test_tokens: List[str]
    test_tags: List[str]
    test_responding: np.ndarray
    ground_truth: np.ndarray  # [N, 8, 3]
    boxes: list
    polygons: list
    train_tag_shares: Dict[str, float]

    @staticmethod
    def load(root: Path, settings: StudySettings, builder_agent: WAJEPAAgent, progress: bool = True) -> StudyData:
        scene_filter = SceneFilter(num_history_frames=4, num_future_frames=8, frame_interval=1)
        sets, tags, entries = {}, {}, {}
        for split in (TRAIN_SPLIT, TEST_SPLIT):
            logs = OpenSceneLogs.from_data_root(root, split, scene_filter=scene_filter)
            entries[split] = scene_entries(logs)
            sets[split] = SceneFeatureDataset(entries[split], builder_agent.get_feature_builders(),
                                              builder_agent.get_target_builders(), progress=progress)
            tags[split] = json.loads((root / "synthetic_world" / split / "situations.json").read_text())["scenes"]
        tokens = [token for _, token, _ in entries[TEST_SPLIT]]
        missing = [t for t in tokens if t not in tags[TEST_SPLIT]]
        if missing:
            raise ValueError(f"{len(missing)} held-out scenes have no situation tag in situations.json (first {missing[0]})")
        poses = OpenSceneLogs.from_data_root(root, TEST_SPLIT, scene_filter=scene_filter, sensor_config=SensorConfig.build_no_sensors())
        scenes = [poses.get_scene_from_token(t) for t in tokens]
        boxes, polygons = openloop.scene_geometry(scenes, root, TEST_SPLIT)
        gt = np.stack([np.asarray(s.get_future_trajectory(8).poses, dtype=np.float64) for s in scenes])
        train_tokens = [token for _, token, _ in entries[TRAIN_SPLIT]]
        shares = {tag: float(np.mean([tags[TRAIN_SPLIT][t]["tag"] == tag for t in train_tokens])) for tag in _tags()}
        return StudyData(sets[TRAIN_SPLIT], sets[TEST_SPLIT], tokens, [tags[TEST_SPLIT][t]["tag"] for t in tokens],
                         np.array([tags[TEST_SPLIT][t]["responding_now"] for t in tokens]), gt, boxes, polygons, shares)

    def stacked(self, dataset: SceneFeatureDataset, keys: Sequence[str]) -> Dict[str, torch.Tensor]:
        loader = torch.utils.data.DataLoader(dataset, batch_size=128, shuffle=False)
        parts: Dict[str, list] = {k: [] for k in keys}
        for features, targets in loader:
            for k in keys:
                parts[k].append(features[k] if k in features else targets[k])
        return {k: torch.cat(v) for k, v in parts.items()}


def _tags():
    from ..world import SITUATIONS

    return SITUATIONS


# ------------------------------------------------------------------------------------ planners


def agent_config(settings: StudySettings, p: Planner, stats: Dict[str, Any], stage1_checkpoint: Optional[str]) -> WAJEPAAgentConfig:
    return WAJEPAAgentConfig(**{**settings.agent, **p.agent, "image_size": settings.image_size,
                                "total_steps": settings.stage2_steps, "action_mean": stats["action_mean"],
                                "action_std": stats["action_std"], "stage1_checkpoint": stage1_checkpoint})


def run_stage1(root: Path, out: Path, settings: StudySettings, overrides: Dict[str, Any], seed: int) -> Dict[str, Any]:
    """Stage 1 of one variant and training seed on the training split (``wajepa pretrain``'s entry point)."""
    a = settings.agent
    cli = [f"data.root={root}", f"data.split={TRAIN_SPLIT}", f"data.image_size=[{settings.image_size[0]},{settings.image_size[1]}]",
           f"data.batch_size={settings.batch_size}", "data.val_fraction=0", f"output_dir={out}", f"seed={seed}",
           f"trainer.max_steps={settings.stage1_steps}", f"optim.total_steps={settings.stage1_steps}",
           "trainer.enable_progress_bar=false", "trainer.enable_model_summary=false", "trainer.check_val_every_n_epoch=100000",
           f"model.encoder_arch={a['encoder_arch']}", f"model.predictor_width={a['predictor_width']}",
           f"model.predictor_depth={a['predictor_depth']}", f"model.predictor_heads={a['predictor_heads']}",
           f"model.ema_momentum_start={a['ema_momentum_start']}", f"model.ema_momentum_end={a['ema_momentum_end']}"]
    cli += [f"optim.{k}={v}" for k, v in settings.stage1_optim.items()]
    cli += [f"model.{k}={json.dumps(v) if isinstance(v, bool) else v}" for k, v in overrides.items()]
    return run_pretrain(compose_config(cli, "pretrain_tiny"))


def stage1_name(overrides: Dict[str, Any]) -> str:
    """Folder name of a Stage-1 variant: ``paper`` for the recipe, else its overrides."""
    return "_".join(f"{k}-{v}" for k, v in sorted(overrides.items())) or "paper"


def sample_test(agent: WAJEPAAgent, data: StudyData, seeds: Sequence[int]) -> np.ndarray:
    """``[S, N, 8, 3]`` trajectories of every held-out scene for every sampling seed."""
    agent.eval()
    loader = torch.utils.data.DataLoader(data.test_set, batch_size=64, shuffle=False)
    out = [agent.sample_trajectories(features, list(seeds)).numpy() for features, _ in loader]
    return np.transpose(np.concatenate(out), (1, 0, 2, 3)).astype(np.float64)


class StudyRunner:
    """Trains and evaluates every planner of ``settings`` for every training seed."""

    def __init__(self, out_dir: Path, settings: StudySettings, progress: bool = True):
        self.out, self.settings, self.progress = Path(out_dir), settings, progress
        self.root = self.out / "world"
        self.timings: Dict[str, float] = {}
        self.runs: Dict[str, List[Dict[str, Any]]] = {}
        self.predictions: Dict[str, Dict[int, np.ndarray]] = {}  # planner -> training seed -> [S, N, 8, 3]
        self.stage2_losses: Dict[str, List[float]] = {}
        self.stage1: Dict[str, Dict[str, Any]] = {}  # "<name>/seed_<k>" -> run_pretrain's result (checkpoint, losses)

    def _stamp(self, name: str, since: float) -> float:
        self.timings[name] = round(self.timings.get(name, 0.0) + time.time() - since, 1)
        return time.time()

    def run(self) -> Dict[str, Any]:
        started = t = time.time()
        s = self.settings
        self.out.mkdir(parents=True, exist_ok=True)
        write_study_world(self.root, s, self.progress)
        t = self._stamp("world", t)
        base = WAJEPAAgentConfig(**{**s.agent, "image_size": s.image_size})
        self.data = StudyData.load(self.root, s, WAJEPAAgent(SAMPLING, base), self.progress)
        train = self.data.stacked(self.data.train_set, ("ego_state", "history_actions", "trajectory"))
        self.train_inputs = train
        self.stats = compute_action_stats(train["trajectory"].numpy())
        self.test_inputs = self.data.stacked(self.data.test_set, ("ego_state", "history_actions"))
        self.masks = group_masks(self.data.test_tags)
        t = self._stamp("features", t)
        planners = [planner(k) for k in s.planners]
        for seed in s.training_seeds:
            stage1: Dict[str, str] = {}
            for p in tqdm(planners, desc=f"training seed {seed}", disable=not self.progress):
                if p.kind == "constant_velocity" and seed != s.training_seeds[0]:
                    continue  # deterministic: evaluated once
                t = time.time()
                preds = self._predict(p, seed, stage1)
                t = self._stamp(f"train+sample {p.key}", t)
                scene = per_scene_metrics(preds, self.data.ground_truth, self.data.boxes, self.data.polygons)
                self.runs.setdefault(p.key, []).append({"training_seed": seed, "groups": group_values(scene, self.masks)})
                self.predictions.setdefault(p.key, {})[seed] = preds
                self._stamp(f"metrics {p.key}", t)
        summary = {key: over_training_seeds([r["groups"] for r in runs]) for key, runs in self.runs.items()}
        self.timings["total"] = round(time.time() - started, 1)
        return self._results(summary)

    def _predict(self, p: Planner, seed: int, stage1: Dict[str, str]) -> np.ndarray:
        s = self.settings
        if p.kind == "constant_velocity":
            return constant_velocity_trajectory(self.test_inputs["ego_state"]).numpy()[None].astype(np.float64)
        if p.kind == "mlp":
            def inputs(x):
                return x["ego_state"] if p.mlp_inputs == "status" else torch.cat([x["ego_state"], x["history_actions"].flatten(1)], 1)
            mlp = train_ego_mlp(inputs(self.train_inputs), self.train_inputs["trajectory"], steps=s.mlp_steps, hidden=512, seed=seed)
            with torch.no_grad():
                return mlp(inputs(self.test_inputs)).numpy()[None].astype(np.float64)
        checkpoint = None
        if p.stage1 is not None:
            key = json.dumps(p.stage1, sort_keys=True)
            if key not in stage1:
                name = stage1_name(p.stage1)
                result = run_stage1(self.root, self.out / "runs" / f"stage1_{name}" / f"seed_{seed}", s, p.stage1, seed)
                self.stage1[f"{name}/seed_{seed}"] = result
                stage1[key] = result["checkpoint"]
            checkpoint = stage1[key]
        agent = WAJEPAAgent(SAMPLING, agent_config(s, p, self.stats, checkpoint))
        losses: List[float] = []

        import pytorch_lightning as pl

        class LossRecorder(pl.Callback):
            def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
                losses.append(float(outputs["loss"]) if isinstance(outputs, dict) else float(outputs))

        train_agent(agent, self.data.train_set, max_epochs=100_000, max_steps=s.stage2_steps, batch_size=s.batch_size,
                    seed=seed, progress=False, output_dir=self.out / "runs" / p.key / f"seed_{seed}",
                    extra_callbacks=[LossRecorder()])
        self.stage2_losses[f"{p.key}/seed_{seed}"] = losses
        return sample_test(agent, self.data, s.sampling_seeds)

    def _results(self, summary: Dict[str, Any]) -> Dict[str, Any]:
        s = self.settings
        counts = {group: int(mask.sum()) for group, mask in self.masks.items()}
        onset = np.isin(self.data.test_tags, ["red_light", "obstacle", "pedestrian", "lead_vehicle", "curve"]) & ~self.data.test_responding
        return {
            "settings": s.to_dict(),
            "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                        "torch": str(torch.__version__), "python": platform.python_version()},
            "world": {"root": str(self.root), "train_scenes": len(self.data.train_set), "test_scenes": len(self.data.test_set),
                      "test_scenes_per_group": counts, "test_vision_scenes_before_the_ego_responds": int(onset.sum()),
                      "train_tag_shares": self.data.train_tag_shares},
            "planners": {key: {"label": planner(key).label, "runs": self.runs[key], "summary": summary[key]} for key in self.runs},
            "goals": goal_checks(summary),
            "timings_s": self.timings,
            "stage2_losses": self.stage2_losses,
            "stage1_losses": {name: result["losses"] for name, result in self.stage1.items()},
        }


__all__ = ["StudyRunner", "StudyData", "write_study_world", "TRAIN_SPLIT", "TEST_SPLIT"]
