"""``wajepa study``: does WA-JEPA learn to drive from its cameras, and do the paper's claims show?

It writes a ``vision`` world (``protocol.py``), trains every planner on its training logs through the
agent code NAVSIM uses (feature and target builders, NAVSIM's default collate, ``forward`` then
``compute_loss`` in a Lightning loop of NAVSIM's shape; Stage 1 through ``wajepa pretrain``'s
entry point), samples every trained planner on the held-out logs with the sampling seeds
(``agent.sample_trajectories``, as ``wajepa score`` does), and reports open-loop metrics per
situation tag with 95% t-intervals over training seeds (``metrics.py``, ``report.py``). With the
NAVSIM devkit importable, ``--pdms`` also scores the held-out logs with NAVSIM's own metric caching
and one-stage scorer (``pdms.py``).

The study is a list of cells (``schedule.py``; ``cells.py`` stores them): a Stage-1 run, or one planner at one
training seed. Each cell is computed once, recorded atomically under ``runs/<cell>/``, and read back;
``--resume`` continues a stopped study and redoes at most the cells that were running; ``--jobs N``
runs N cells at a time in worker processes. ``--curve`` adds learning-curve points (``curves.py``).

Outputs in ``--out``: ``world/`` (the data), ``runs/`` (the cells: checkpoints, records, predictions),
``results.json``, ``results.md``, ``situation_ade.png``, ``situation_collisions.png``,
``bev_vision_scenes.png`` and, with curves, ``learning_curves.png``.
"""

from __future__ import annotations

import json
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import pytorch_lightning as pl
import torch
from tqdm.auto import tqdm

from ..agent.agent import WAJEPAAgent
from ..agent.config import WAJEPAAgentConfig
from ..agent.normalization import compute_action_stats
from ..devkit import SensorConfig, TrajectorySampling
from ..devkit.scene_loading import OpenSceneLogs
from ..devkit.training import SceneFeatureDataset, scene_entries, train_agent
from ..eval import openloop
from ..eval.baselines import constant_velocity_trajectory, train_ego_mlp
from ..fileio import OutputPathError, atomic_write_text
from ..train.pretrain import Stage1Module
from ..world.situations import read_situations, situation_tags, vision_situations
from ..world.splits import split_digest
from .cells import RESUME, CellStore, StudyStateError, settings_fingerprint
from .curves import CurveRecorder, LossRecorder, budget_step, curve_summary, stage1_curve_summary
from .metrics import goal_checks, group_masks, group_values, over_training_seeds, per_scene_metrics
from .probe import probe_features, probe_goal, probe_summary
from .protocol import Planner, StudySettings, planner
from .resume import ResumePoint
from .schedule import Cell, exit_when_orphaned, report_failure, schedule_cells, settings_not_read, study_cells
from .stage1 import TEST_SPLIT, TRAIN_SPLIT, run_stage1, study_scene_filter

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
    train_tags: List[str]
    test_tokens: List[str]
    test_tags: List[str]
    test_responding: np.ndarray
    ground_truth: np.ndarray  # [N, 8, 3]
    boxes: list
    polygons: list
    train_tag_shares: Dict[str, float]

    @staticmethod
    def load(root: Path, settings: StudySettings, builder_agent: WAJEPAAgent, progress: bool = True) -> StudyData:
        scene_filter = study_scene_filter()
        sets, tags, entries = {}, {}, {}
        for split in (TRAIN_SPLIT, TEST_SPLIT):
            logs = OpenSceneLogs.from_data_root(root, split, scene_filter=scene_filter)
            entries[split] = scene_entries(logs)
            sets[split] = SceneFeatureDataset(entries[split], builder_agent.get_feature_builders(),
                                              builder_agent.get_target_builders(), progress=progress)
            tags[split] = read_situations(root / "synthetic_world" / split / "situations.json",
                                          [(log, token) for log, token, _ in entries[split]])
        tokens = [token for _, token, _ in entries[TEST_SPLIT]]
        poses = OpenSceneLogs.from_data_root(root, TEST_SPLIT, scene_filter=scene_filter, sensor_config=SensorConfig.build_no_sensors())
        scenes = [poses.get_scene_from_token(t) for t in tokens]
        boxes, polygons = openloop.scene_geometry(scenes, root, TEST_SPLIT)
        gt = np.stack([np.asarray(s.get_future_trajectory(8).poses, dtype=np.float64) for s in scenes])
        train_tokens = [token for _, token, _ in entries[TRAIN_SPLIT]]
        shares = {tag: float(np.mean([tags[TRAIN_SPLIT][t]["tag"] == tag for t in train_tokens])) for tag in situation_tags()}
        return StudyData(sets[TRAIN_SPLIT], sets[TEST_SPLIT], [tags[TRAIN_SPLIT][t]["tag"] for t in train_tokens], tokens, [tags[TEST_SPLIT][t]["tag"] for t in tokens],
                         np.array([tags[TEST_SPLIT][t]["responding_now"] for t in tokens]), gt, boxes, polygons, shares)

    def stacked(self, dataset: SceneFeatureDataset, keys: Sequence[str]) -> Dict[str, torch.Tensor]:
        loader = torch.utils.data.DataLoader(dataset, batch_size=128, shuffle=False)
        parts: Dict[str, list] = {k: [] for k in keys}
        for features, targets in loader:
            for k in keys:
                parts[k].append(features[k] if k in features else targets[k])
        return {k: torch.cat(v) for k, v in parts.items()}


# ------------------------------------------------------------------------------------ planners


def agent_config(settings: StudySettings, p: Planner, stats: Dict[str, Any], stage1_checkpoint: Optional[str]) -> WAJEPAAgentConfig:
    return WAJEPAAgentConfig(**{**settings.agent, **p.agent, "image_size": settings.image_size,
                                "total_steps": settings.stage2_steps, "action_mean": stats["action_mean"],
                                "action_std": stats["action_std"], "stage1_checkpoint": stage1_checkpoint})


MLP_WEIGHTS = "mlp.pt"


def save_mlp(mlp, inputs: str, path: Path) -> None:
    """An MLP cell's weights (``torch.load(..., weights_only=True)`` reads them): the state dict, its inputs
    (``status`` or ``status+history``) and its shape."""
    from ..fileio import atomic_path

    first = mlp.net[0]
    payload = {"state_dict": mlp.state_dict(), "inputs": inputs, "hidden": int(first.out_features),
               "state_dim": int(first.in_features), "num_poses": int(mlp.num_poses)}
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def sample_test(agent: WAJEPAAgent, data: StudyData, seeds: Sequence[int], noise: str = "shared") -> np.ndarray:
    """``[S, N, 8, 3]`` trajectories of every held-out scene for every sampling seed; ``noise`` is
    ``StudySettings.open_loop_noise`` (``per_scene``: held-out scene i draws its own noise per seed)."""
    agent.eval()
    # 16 scenes x 10 seeds at a time: the same trajectories as any other batching (seeds are per scene), in
    # activations that stay in a CPU's caches
    loader = torch.utils.data.DataLoader(data.test_set, batch_size=16, shuffle=False)
    out, first = [], 0
    for features, _ in loader:
        size = len(features["ego_state"])
        scenes = list(range(first, first + size)) if noise == "per_scene" else None  # held-out scene indices
        out.append(agent.sample_trajectories(features, list(seeds), scene_seeds=scenes).numpy())
        first += size
    return np.transpose(np.concatenate(out), (1, 0, 2, 3)).astype(np.float64)


def final_checkpoint(cell: Path, stage2_steps: int) -> Path:
    """A WA-JEPA cell's checkpoint as its training ended: ``<cell>/checkpoints/epoch=E-step=<stage2_steps>.ckpt``,
    the only one of that step (a cell of another budget, or none, is refused, naming what was found)."""
    folder = Path(cell) / "checkpoints"
    found = sorted(folder.glob(f"epoch=*-step={stage2_steps}.ckpt"))
    if len(found) != 1:
        raise StudyStateError(f"{folder}: expected one checkpoint of the last Stage-2 step {stage2_steps} "
                              f"(epoch=E-step={stage2_steps}.ckpt), found {[f.name for f in sorted(folder.glob('*.ckpt'))]}")
    return found[0]


class StudyRunner:
    """Trains and evaluates every planner of ``settings`` for every training seed, one cell at a time
    (``cells.py``): a done cell is read back, never recomputed, and ``resume`` continues a stopped study."""

    def __init__(self, out_dir: Path, settings: StudySettings, progress: bool = True, resume: bool = False,
                 jobs: int = 1, keep_curve_checkpoints: bool = False):
        self.out, self.settings, self.progress = Path(out_dir), settings, progress
        self.resume, self.jobs, self.keep_curve_checkpoints = resume, max(1, int(jobs)), keep_curve_checkpoints
        self.root = self.out / "world"
        self.store = CellStore(self.out / "runs", settings_fingerprint(settings.to_dict()), settings_not_read)
        self.timings: Dict[str, float] = {}
        self.runs: Dict[str, List[Dict[str, Any]]] = {}
        self.predictions: Dict[str, Dict[int, np.ndarray]] = {}  # planner -> training seed -> [S, N, 8, 3]
        self.stage2_losses: Dict[str, List[float]] = {}
        self.stage1: Dict[str, Dict[str, Any]] = {}  # "<name>/seed_<k>" -> checkpoint and losses of that Stage 1
        self.curves: Dict[str, List[List[Dict[str, Any]]]] = {}  # planner -> per training seed: curve points
        self.probes: Dict[str, List[Dict[str, Optional[float]]]] = {}  # feature source -> per training seed: scores
        self._probe_cameras: Optional[tuple] = None  # (train, held-out) camera clips of the probe

    def _stamp(self, name: str, since: float) -> float:
        self.timings[name] = round(self.timings.get(name, 0.0) + time.time() - since, 1)
        return time.time()

    def check_state(self) -> List[str]:
        """The done cells of ``out``; an error when there are some and this is not a resume, or when they
        were computed with other settings."""
        done = self.store.done_names()
        if done and not self.resume:
            raise StudyStateError(f"{self.out} already holds {len(done)} done cells of a study ({done[0]}, ...): pass "
                                  "--resume to continue it (done cells are kept), or choose another --out")
        self.store.check_compatible()
        return done

    def prepare(self) -> None:
        """The world, the scenes' features (kept in memory) and the action statistics."""
        t = time.time()
        s = self.settings
        self.out.mkdir(parents=True, exist_ok=True)
        write_study_world(self.root, s, self.progress)
        t = self._stamp("world", t)
        base = WAJEPAAgentConfig(**{**s.agent, "image_size": s.image_size})
        self.data = StudyData.load(self.root, s, WAJEPAAgent(SAMPLING, base), self.progress)
        self.train_inputs = self.data.stacked(self.data.train_set, ("ego_state", "history_actions", "trajectory"))
        self.stats = compute_action_stats(self.train_inputs["trajectory"].numpy())
        self.test_inputs = self.data.stacked(self.data.test_set, ("ego_state", "history_actions"))
        self.masks = group_masks(self.data.test_tags)
        self._stamp("features", t)

    def run(self, kinds: Optional[Sequence[str]] = None) -> Dict[str, Any]:
        """Every cell of the study (``kinds``: only the cells of those kinds, e.g. ``("stage1",)`` for the
        Stage-1 curve that sets the Stage-1 budget before any Stage-2 cell runs)."""
        started = time.time()
        done = set(self.check_state())
        self.prepare()
        cells = [c for c in study_cells(self.settings) if kinds is None or c.kind in kinds]
        todo = [c for c in cells if c.name not in done]
        interrupted = [c.name for c in todo if self.store.was_started(c.name)]
        going_on = [name for name in interrupted if self._resume_point(name) is not None]
        redone = [name for name in interrupted if name not in going_on]
        if done:
            print(f"resuming: {len(cells) - len(todo)} of {len(cells)} cells done", flush=True)
        if going_on:
            print(f"going on with {len(going_on)} interrupted cell(s) from their last resume point: {', '.join(going_on)}",
                  flush=True)
        if redone:
            print(f"redoing {len(redone)} interrupted cell(s): {', '.join(redone)}", flush=True)
        t = time.time()
        if self.jobs > 1 and len(todo) > 1:
            run_cells_in_workers(self, todo)
        else:
            for cell in tqdm(todo, desc="study cells", disable=not self.progress):
                self.run_cell(cell)
        self._stamp("cells", t)
        for cell in cells:
            self._collect(cell)
        summary = {key: over_training_seeds([r["groups"] for r in runs]) for key, runs in self.runs.items()}
        self.timings["total"] = round(time.time() - started, 1)
        return self._results(summary, cells)

    # ------------------------------------------------------------------ one cell
    def _resume_point(self, name: str) -> Optional[Path]:
        """The resume point an interrupted attempt at cell ``name`` left (``resume.py``), used when resuming."""
        return self.store.resume_point(name) if self.resume else None

    def run_cell(self, cell: Cell) -> None:
        """Compute ``cell`` and record it (its Stage-1 cell must be done): from scratch, or, when resuming a
        WA-JEPA or Stage-1 cell that an interrupted attempt left a resume point of, from that point on (MLP
        and probe cells write none)."""
        started = time.time()
        resume_from = self._resume_point(cell.name)
        folder = self.store.start(cell.name, resume=resume_from is not None)
        arrays = None
        trained: Dict[str, Any] = {}
        if cell.kind == "probe":
            record = {"kind": "probe", "source": cell.planner, "seed": cell.seed, "scores": self._probe(cell)}
        elif cell.kind == "stage1":
            result = run_stage1(self.root, folder, self.settings, planner(cell.planner).stage1 or {}, cell.seed,
                                resume_from)
            record = {"kind": "stage1", "seed": cell.seed, "checkpoint": result["checkpoint"], "losses": result["losses"],
                      "curve": result["curve"]}
            trained.update(result["resumed"])
        else:
            checkpoint = self._stage1_checkpoint(cell.stage1) if cell.stage1 else None
            preds, curve, losses = self._train_and_predict(planner(cell.planner), cell.seed, checkpoint, folder,
                                                           resume_from, trained)
            record = {"kind": "planner", "planner": cell.planner, "training_seed": cell.seed,
                      "groups": self._groups_of(preds), "curve": curve, "losses": losses}
            arrays = {"predictions": preds}
        # wall_s: this attempt's, plus the training time that earlier attempts left in the resume point
        wall = time.time() - started + trained.get("wall_before_s", 0.0)
        if trained.get("resumed_from_step"):
            record["resumed_from_step"] = trained["resumed_from_step"]
        self.store.finish(cell.name, {**record, "wall_s": round(wall, 1)}, arrays)

    def _probe(self, cell: Cell) -> Dict[str, Optional[float]]:
        """The frozen-feature probe of one encoder (``probe.py``): a Stage-1 checkpoint, or random weights."""
        pl.seed_everything(cell.seed, workers=True)
        if cell.stage1 is not None:
            model = Stage1Module.load_model(self._stage1_checkpoint(cell.stage1))
        else:
            model = WAJEPAAgent(SAMPLING, agent_config(self.settings, planner("no_stage1"), self.stats, None)).model
        if self._probe_cameras is None:  # read once, for the first probe cell of this process
            self._probe_cameras = (self.data.stacked(self.data.train_set, ("cameras",))["cameras"],
                                   self.data.stacked(self.data.test_set, ("cameras",))["cameras"])
        train_cameras, test_cameras = self._probe_cameras
        return probe_features(model, train_cameras, self.data.train_tags, test_cameras, self.data.test_tags,
                              steps=self.settings.probe_steps, seed=cell.seed)

    def agent_predictions(self, key: str, seed: int) -> np.ndarray:
        """``[S, N, 8, 3]``: what NAVSIM's agent returns on every held-out scene with each sampling seed, where
        every scene of seed k starts from the same noise. These are what NAVSIM's PDMS scores. At
        ``open_loop_noise="shared"`` they are the cell's own predictions; at ``"per_scene"`` the open-loop
        measure drew each scene's own noise, so the cell's final checkpoint is sampled again with the agent's.
        (EC compares consecutive scenes' plans, and independent noise per scene would lower it.)"""
        if planner(key).kind != "wajepa" or self.settings.open_loop_noise == "shared":
            return self.predictions[key][seed]
        return sample_test(self.final_agent(key, seed), self.data, self.settings.sampling_seeds, "shared")

    def final_agent(self, key: str, seed: int) -> WAJEPAAgent:
        """A WA-JEPA cell's agent as its training ended: the Lightning checkpoint of its last Stage-2 step
        (``epoch=E-step=S.ckpt``), loaded."""
        checkpoint = final_checkpoint(self.store.folder(f"{key}/seed_{seed}"), self.settings.stage2_steps)
        agent = WAJEPAAgent(SAMPLING, agent_config(self.settings, planner(key), self.stats, None),
                            checkpoint_path=str(checkpoint))
        agent.initialize()
        return agent

    def _stage1_checkpoint(self, name: str) -> str:
        return str(self.store.resolve(name, self.store.read(name)["checkpoint"]))

    def _groups_of(self, preds: np.ndarray) -> Dict[str, Dict[str, Optional[float]]]:
        scene = per_scene_metrics(preds, self.data.ground_truth, self.data.boxes, self.data.polygons)
        return group_values(scene, self.masks)

    def _train_and_predict(self, p: Planner, seed: int, stage1_checkpoint: Optional[str], folder: Path,
                           resume_from: Optional[Path] = None, trained: Optional[Dict[str, Any]] = None):
        """(predictions [S, N, 8, 3], curve points, training losses) of one planner at one training seed; a
        WA-JEPA cell writes a resume point each epoch and goes on from ``resume_from`` when given (then
        ``trained`` gets the step it went on from and the training time before it)."""
        s = self.settings
        if p.kind == "constant_velocity":
            return constant_velocity_trajectory(self.test_inputs["ego_state"]).numpy()[None].astype(np.float64), [], []
        if p.kind == "mlp":
            def inputs(x):
                return x["ego_state"] if p.mlp_inputs == "status" else torch.cat([x["ego_state"], x["history_actions"].flatten(1)], 1)

            def predict(mlp) -> np.ndarray:
                with torch.no_grad():
                    return mlp(inputs(self.test_inputs)).numpy()[None].astype(np.float64)

            curve: List[Dict[str, Any]] = []
            mlp = train_ego_mlp(inputs(self.train_inputs), self.train_inputs["trajectory"], steps=s.mlp_steps, hidden=512,
                                seed=seed, batch_size=s.mlp_batch_size, at_steps=s.mlp_curve,
                                on_step=lambda step, m: curve.append({"step": step, "groups": self._groups_of(predict(m))}))
            save_mlp(mlp, p.mlp_inputs, folder / MLP_WEIGHTS)  # for the closed loop (``wajepa closed-loop run``)
            return predict(mlp), curve, []
        pl.seed_everything(seed, workers=True)  # the agent's initial weights depend on this cell's seed alone
        agent = WAJEPAAgent(SAMPLING, agent_config(s, p, self.stats, stage1_checkpoint))
        recorder = LossRecorder()
        curve_cb = CurveRecorder(s.curve, lambda a: self._groups_of(sample_test(a, self.data, s.curve_seeds, s.open_loop_noise)),
                                 checkpoint_dir=folder / "curve_checkpoints" if self.keep_curve_checkpoints else None)
        point = ResumePoint(folder / RESUME)
        train_agent(agent, self.data.train_set, max_epochs=100_000, max_steps=s.stage2_steps, batch_size=s.batch_size,
                    seed=seed, progress=False, output_dir=folder, extra_callbacks=[recorder, curve_cb, point],
                    resume_from=resume_from)
        if trained is not None and resume_from is not None:
            trained.update(resumed_from_step=point.resumed_from_step, wall_before_s=point.wall_before_s)
        return sample_test(agent, self.data, s.sampling_seeds, s.open_loop_noise), curve_cb.points, recorder.losses

    def _collect(self, cell: Cell) -> None:
        record = self.store.read(cell.name)
        if cell.kind == "probe":
            self.probes.setdefault(cell.planner, []).append(record["scores"])
            return
        if cell.kind == "stage1":
            self.stage1[cell.name[len("stage1_"):]] = {"checkpoint": str(self.store.resolve(cell.name, record["checkpoint"])),
                                                       "losses": record["losses"],
                                                       "curve": record.get("curve") or []}
            return
        self.runs.setdefault(cell.planner, []).append({"training_seed": cell.seed, "groups": record["groups"]})
        self.predictions.setdefault(cell.planner, {})[cell.seed] = self.store.arrays(cell.name)["predictions"]
        if planner(cell.planner).kind == "wajepa":
            self.stage2_losses[cell.name] = record["losses"]
        if record["curve"]:
            self.curves.setdefault(cell.planner, []).append(record["curve"])
        self.timings[f"cell {cell.name}"] = record["wall_s"]

    def _results(self, summary: Dict[str, Any], cells: Sequence[Cell]) -> Dict[str, Any]:
        s = self.settings
        counts = {group: int(mask.sum()) for group, mask in self.masks.items()}
        onset = np.isin(self.data.test_tags, vision_situations()) & ~self.data.test_responding
        stage1_curves = self._stage1_curves()
        curves = {key: curve_summary(runs, s.mlp_batch_size if planner(key).kind == "mlp" else s.batch_size)
                  for key, runs in self.curves.items()}
        return {
            "settings": s.to_dict(),
            "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                        "torch": str(torch.__version__), "python": platform.python_version(), "jobs": self.jobs},
            "world": {"root": str(self.root), "train_scenes": len(self.data.train_set), "test_scenes": len(self.data.test_set),
                      "test_scenes_per_group": counts, "test_vision_scenes_before_the_ego_responds": int(onset.sum()),
                      "train_tag_shares": self.data.train_tag_shares,
                      "digests": {split: split_digest(self.root, split) for split in (TRAIN_SPLIT, TEST_SPLIT)}},
            "planners": {key: {"label": planner(key).label, "runs": self.runs[key], "summary": summary[key]} for key in self.runs},
            "curves": curves,
            "probe": probe_summary(self.probes, self.data.test_tags),
            "goals": goal_checks(summary) + probe_goal(self.probes),
            "cells": [c.name for c in cells],
            "timings_s": self.timings,
            "stage2_losses": self.stage2_losses,
            "stage1_losses": {name: result["losses"] for name, result in self.stage1.items()},
            "stage1_curves": stage1_curves,
            "budget_rule": self._budget_rule(curves, stage1_curves),
        }


    def _budget_rule(self, curves: Dict[str, Any], stage1_curves: Dict[str, Any]) -> Dict[str, Optional[int]]:
        """docs/study.md's budget rule applied to this study's curves (``curves.budget_step``): the Stage-1
        budget from the paper recipe's held-out Stage-1 loss, the Stage-2 budget from WA-JEPA blind's
        held-out ADE (both read off their summaries), the MLP budget from both MLPs' held-out ADE together;
        a key is absent without its curves."""
        rule: Dict[str, Optional[int]] = {}
        if "paper" in stage1_curves:
            rule["stage1_steps"] = stage1_curves["paper"]["budget_step"]
        if "blind" in curves:
            rule["stage2_steps"] = curves["blind"]["budget_step"]
        mlps = [points for k in ("ego_mlp", "ego_history_mlp") for points in self.curves.get(k, [])]
        if mlps:
            rule["mlp_steps"] = budget_step(mlps, lambda p: (p["groups"].get("all") or {}).get("ade"))
        return rule

    def _stage1_curves(self) -> Dict[str, Any]:
        """Per Stage-1 variant (``paper``, ``blind-True``, ...): its held-out loss curve over the training seeds."""
        runs: Dict[str, List[List[Dict[str, Any]]]] = {}
        for name, result in self.stage1.items():  # "<variant>/seed_<k>"
            if result["curve"]:
                runs.setdefault(name.split("/")[0], []).append(result["curve"])
        return {variant: stage1_curve_summary(points, self.settings.batch_size) for variant, points in runs.items()}


# ------------------------------------------------------------------------------------ parallel cells


_WORKER: Dict[str, StudyRunner] = {}


def _worker_init(out_dir: str, settings: StudySettings, threads: int, keep_curve_checkpoints: bool) -> None:
    exit_when_orphaned()
    torch.set_num_threads(threads)
    runner = StudyRunner(Path(out_dir), settings, progress=False, resume=True, keep_curve_checkpoints=keep_curve_checkpoints)
    runner.prepare()  # the world exists: this reads the scenes' features once per worker
    _WORKER["runner"] = runner


def _worker_run(cell: Cell) -> str:
    _WORKER["runner"].run_cell(cell)
    return cell.name


def run_cells_in_workers(runner: StudyRunner, todo: Sequence[Cell]) -> None:
    """Run ``todo`` in ``runner.jobs`` worker processes with ``threads // jobs`` torch threads each, in the order of
    ``schedule_cells``. Small models use one core far better than two threads of one process, so on a CPU this is
    the study's fastest way through its cells; each worker reads the world's features once."""
    import multiprocessing

    threads = max(1, torch.get_num_threads() // runner.jobs)
    context = multiprocessing.get_context("spawn")
    bar = tqdm(total=len(todo), desc=f"study cells ({runner.jobs} workers)", disable=not runner.progress)
    with ProcessPoolExecutor(runner.jobs, mp_context=context, initializer=_worker_init,
                             initargs=(str(runner.out), runner.settings, threads, runner.keep_curve_checkpoints)) as pool:
        schedule_cells(todo, runner.jobs, lambda cell: pool.submit(_worker_run, cell), lambda cell: bar.update(1),
                       report_failure)
    bar.close()


__all__ = ["StudyRunner", "final_checkpoint", "StudyData", "write_study_world", "TRAIN_SPLIT", "TEST_SPLIT",
           "StudyStateError"]
