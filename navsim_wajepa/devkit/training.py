"""A training loop of exactly NAVSIM's shape, for environments without the devkit (tests, the
demo) and for readers who want to see what NAVSIM does with an agent.

It mirrors ``navsim/planning/training/agent_lightning_module.py`` and ``dataset.py`` at
``359c7f7``: batches are ``(features, targets)`` dict pairs stacked by the default collate,
``forward(features)`` then ``compute_loss(features, targets, predictions)``, the optimiser
and callbacks come from the agent, and the cache is one gzip pickle per builder at
``<cache>/<log>/<token>/<builder unique name>.gz`` (``compresslevel=1``). With the devkit
installed, train through NAVSIM's own ``run_training.py`` instead (README).
"""

from __future__ import annotations

import functools
import gzip
import pickle
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import pytorch_lightning as pl
import torch
from torch import Tensor
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from ..fileio import FEATURE_CACHE_CLASSES, CameraImageError, UnsafePickleError, atomic_path, load_pickle

FeatureTarget = Tuple[Dict[str, Tensor], Dict[str, Tensor]]


class AgentLightningModule(pl.LightningModule):
    """Same behaviour as NAVSIM's: the agent is ``self.agent`` (checkpoint keys ``agent.*``)."""

    def __init__(self, agent):
        super().__init__()
        self.agent = agent

    def _step(self, batch: FeatureTarget, prefix: str) -> Tensor:
        features, targets = batch
        prediction = self.agent.forward(features)
        loss = self.agent.compute_loss(features, targets, prediction)
        self.log(f"{prefix}/loss", loss, on_step=True, on_epoch=True, prog_bar=True, sync_dist=True)
        return loss

    def training_step(self, batch: FeatureTarget, batch_idx: int) -> Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: FeatureTarget, batch_idx: int) -> Tensor:
        return self._step(batch, "val")

    def configure_optimizers(self):
        return self.agent.get_optimizers()


def dump_feature_target_to_pickle(path: Path, data: Dict[str, Tensor]) -> None:
    """NAVSIM's cache file format (gzip pickle, compresslevel 1), written atomically."""
    with atomic_path(path) as tmp, gzip.open(tmp, "wb", compresslevel=1) as f:
        pickle.dump(data, f)


def load_feature_target_from_pickle(path: Path) -> Dict[str, Tensor]:
    """One cache file (NAVSIM's format), read with the restricted unpickler: dicts of torch tensors
    only (their storages loaded ``weights_only``); anything else is refused naming the file."""
    try:
        with gzip.open(path, "rb") as f:
            data = load_pickle(f, FEATURE_CACHE_CLASSES, source=str(path))
    except UnsafePickleError:
        raise
    except Exception as exc:
        raise ValueError(f"corrupt cache file {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"corrupt cache file {path}: expected a dict of tensors, got {type(data).__name__}")
    return data


def scene_entries(logs) -> List[Tuple[str, str, Callable]]:
    """``(log_name, token, get_scene)`` for every scene of an ``OpenSceneLogs`` reader."""
    entries = []
    for log_name, tokens in logs.get_tokens_list_per_log().items():
        for token in tokens:
            entries.append((log_name, token, functools.partial(logs.get_scene_from_token, token)))
    return entries


class SceneFeatureDataset(Dataset):
    """NAVSIM's ``Dataset``: features from ``scene.get_agent_input()`` and targets from the
    scene, optionally cached as NAVSIM does (all tokens computed once, in the constructor).

    ``scenes`` is a sequence of ``(log_name, token, get_scene)`` where ``get_scene()`` builds
    the ``Scene``; our OpenScene reader provides them without maps.
    """

    def __init__(self, scenes: Sequence, feature_builders: List, target_builders: List,
                 cache_path: Optional[Path] = None, force_cache_computation: bool = False, progress: bool = True):
        self._scenes = list(scenes)
        self._feature_builders = feature_builders
        self._target_builders = target_builders
        self._cache_path = Path(cache_path) if cache_path is not None else None
        self._memory: Dict[int, FeatureTarget] = {}
        if self._cache_path is not None:
            todo = [i for i in range(len(self._scenes)) if force_cache_computation or not self._is_cached(i)]
            for i in tqdm(todo, desc="caching features/targets", disable=not progress or not todo):
                self._cache(i)

    def __len__(self) -> int:
        return len(self._scenes)

    def _token_dir(self, i: int) -> Path:
        log_name, token, _ = self._scenes[i]
        return self._cache_path / log_name / token

    def _is_cached(self, i: int) -> bool:
        d = self._token_dir(i)
        return all((d / f"{b.get_unique_name()}.gz").exists() for b in self._feature_builders + self._target_builders)

    def _compute(self, i: int) -> Tuple[Dict[str, Dict[str, Tensor]], Dict[str, Dict[str, Tensor]]]:
        log_name, token, load_scene = self._scenes[i]
        try:
            scene = load_scene()
            agent_input = scene.get_agent_input()
            feats = {b.get_unique_name(): b.compute_features(agent_input) for b in self._feature_builders}
            targs = {b.get_unique_name(): b.compute_targets(scene) for b in self._target_builders}
        except FileNotFoundError:
            raise
        except OSError as error:  # e.g. PIL's "image file is truncated", which names no file
            raise CameraImageError(f"token {token} of log {log_name}: unreadable sensor data: {error}") from error
        return feats, targs

    def _cache(self, i: int) -> None:
        feats, targs = self._compute(i)
        d = self._token_dir(i)
        for name, data in {**feats, **targs}.items():
            dump_feature_target_to_pickle(d / f"{name}.gz", data)

    def __getitem__(self, i: int) -> FeatureTarget:
        if self._cache_path is not None:
            d = self._token_dir(i)
            features: Dict[str, Tensor] = {}
            targets: Dict[str, Tensor] = {}
            for b in self._feature_builders:
                features.update(load_feature_target_from_pickle(d / f"{b.get_unique_name()}.gz"))
            for b in self._target_builders:
                targets.update(load_feature_target_from_pickle(d / f"{b.get_unique_name()}.gz"))
            return features, targets
        if i not in self._memory:
            feats, targs = self._compute(i)
            features = {k: v for part in feats.values() for k, v in part.items()}
            targets = {k: v for part in targs.values() for k, v in part.items()}
            self._memory[i] = (features, targets)
        return self._memory[i]


def train_agent(agent, train_set: Dataset, val_set: Optional[Dataset] = None, max_epochs: int = 1,
                max_steps: int = -1, batch_size: int = 4, output_dir: Optional[Path] = None, seed: int = 0,
                progress: bool = True, extra_callbacks: Sequence[pl.Callback] = (),
                resume_from: Optional[Path] = None) -> Tuple[AgentLightningModule, pl.Trainer]:
    """``run_training.py``'s main on the CPU: seed, wrap, DataLoader, Trainer(callbacks from the agent), fit;
    with ``resume_from``, the fit goes on from that Lightning checkpoint (``Trainer.fit(ckpt_path=...)``).
    One difference from NAVSIM's loader: the last partial batch of an epoch is dropped, so that every optimiser
    step sees ``batch_size`` scenes and a budget in steps is one in samples (NAVSIM's keeps it: with 5029 scenes
    in batches of 16, one step of 5 scenes per epoch)."""
    pl.seed_everything(seed, workers=True)
    module = AgentLightningModule(agent)
    loader = torch.utils.data.DataLoader(train_set, batch_size=batch_size, shuffle=True, num_workers=0, drop_last=True)
    val_loader = None
    if val_set is not None and len(val_set) > 0:
        val_loader = torch.utils.data.DataLoader(val_set, batch_size=batch_size, shuffle=False, num_workers=0)
    trainer = pl.Trainer(
        max_epochs=max_epochs, max_steps=max_steps, accelerator="cpu", devices=1, precision="32-true",
        logger=False, enable_checkpointing=output_dir is not None, default_root_dir=str(output_dir or "."),
        callbacks=list(agent.get_training_callbacks()) + list(extra_callbacks), enable_progress_bar=progress,
        num_sanity_val_steps=0, log_every_n_steps=1, enable_model_summary=False,
    )
    trainer.fit(module, loader, val_loader, ckpt_path=None if resume_from is None else str(resume_from))
    return module, trainer
