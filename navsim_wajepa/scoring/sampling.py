"""All seeds of the flow sampler in batched passes over a split's scenes, into one NAVSIM
submission per seed (``agent.sample_trajectories(features, seeds) -> [B, S, num_poses, 3]``: seed
k gives the same trajectory alone or in a batch)."""

from __future__ import annotations

import json
import logging
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..devkit import Trajectory
from ..fileio import DATA_CLASSES, atomic_write_bytes, atomic_write_text, load_pickle
from .errors import ScoringError
from .navsim_runner import resolved_config_value, scene_loader_class, split_name
from .plan import FAILURES_FILE, PARTIAL_FILE, SPLIT_TOKENS_FILE, SUBMISSION_FILE, seed_dir
from .submission import TeamInfo, build_submission, write_submission

logger = logging.getLogger(__name__)


@dataclass
class SamplingOptions:
    """How the trajectory pass runs (``wajepa score``'s options of the same names)."""

    device: str = "auto"  # auto | cpu | cuda | cuda:1 ...
    batch_size: int = 16  # scenes per batched sampling pass
    loader_workers: int = 4  # DataLoader workers reading scenes
    save_every: int = 25  # checkpoint the sampled trajectories every N batches (0: never)
    progress: bool = True
    fail_fast: bool = False  # stop at the first token whose input fails to load
    team: TeamInfo = field(default_factory=TeamInfo)


class SplitFeatureDataset(torch.utils.data.Dataset):
    """``(token, features, error)`` per token: the agent's feature builders applied to
    ``input_loader.get_agent_input_from_token(token)`` (NAVSIM's ``SceneLoader`` in practice).

    A token whose input cannot be built yields ``features=None`` and the error text; like NAVSIM's
    submission script, such a token is logged and left out of the submission."""

    def __init__(self, tokens: Sequence[str], input_loader: Any, feature_builders: Sequence[Any]):
        self.tokens = list(tokens)
        self.input_loader = input_loader
        self.feature_builders = list(feature_builders)

    def __len__(self) -> int:
        return len(self.tokens)

    def __getitem__(self, index: int) -> Tuple[str, Optional[Dict[str, torch.Tensor]], Optional[str]]:
        token = self.tokens[index]
        try:
            agent_input = self.input_loader.get_agent_input_from_token(token)
            features: Dict[str, torch.Tensor] = {}
            for builder in self.feature_builders:
                features.update(builder.compute_features(agent_input))
            return token, features, None
        except Exception as error:  # noqa: BLE001  (NAVSIM's submission script also skips failing tokens)
            return token, None, f"{type(error).__name__}: {error}"


def collate_scene_features(
    items: Sequence[Tuple[str, Optional[Dict[str, torch.Tensor]], Optional[str]]],
) -> Tuple[List[str], Optional[Dict[str, torch.Tensor]], Dict[str, str]]:
    """Stack the features of the tokens that built; return (tokens, batch or None, failures)."""
    ok = [(token, features) for token, features, _ in items if features is not None]
    failures = {token: error for token, features, error in items if features is None}
    if not ok:
        return [], None, failures
    keys = list(ok[0][1])
    batch: Dict[str, torch.Tensor] = {}
    for key in keys:
        try:
            batch[key] = torch.stack([features[key] for _, features in ok])
        except (KeyError, RuntimeError) as error:
            raise ScoringError(f"feature {key!r} cannot be batched across tokens {[t for t, _ in ok]}: {error}") from None
    return [token for token, _ in ok], batch, failures


def _check_sampled(poses: torch.Tensor, num_tokens: int, seeds: Sequence[int], num_poses: int) -> np.ndarray:
    expected = (num_tokens, len(seeds), num_poses, 3)
    if tuple(poses.shape) != expected:
        raise ScoringError(
            f"agent.sample_trajectories returned shape {tuple(poses.shape)}; expected [B, S, num_poses, 3] = {expected}"
        )
    array = poses.detach().float().cpu().numpy().astype(np.float32)
    if not np.isfinite(array).all():
        raise ScoringError("agent.sample_trajectories returned non-finite poses")
    return array


def distinct_seeds(seeds: Sequence[int]) -> bool:
    """True when ``seeds`` is non-empty and lists no seed twice."""
    return bool(seeds) and len(set(seeds)) == len(seeds)


def sample_seed_trajectories(
    agent: Any,
    dataset: SplitFeatureDataset,
    seeds: Sequence[int],
    batch_size: int = 16,
    num_workers: int = 0,
    progress: bool = True,
    done: Optional[Dict[str, np.ndarray]] = None,
    on_batch: Optional[Callable[[Dict[str, np.ndarray], Dict[str, str]], None]] = None,
    fail_fast: bool = False,
) -> Tuple[Dict[str, np.ndarray], Dict[str, str]]:
    """Poses ``{token: float32 [S, num_poses, 3]}`` (seed order as ``seeds``) for every token of
    ``dataset``, all seeds sampled together per batch of scenes; and ``{token: error}`` for the
    tokens whose input failed. Tokens already in ``done`` are not recomputed. ``on_batch`` is
    called after every batch with the results so far (for checkpointing)."""
    from tqdm import tqdm

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    seeds = [int(s) for s in seeds]
    if not distinct_seeds(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct integers, got {seeds}")
    num_poses = int(agent.trajectory_sampling.num_poses)
    results: Dict[str, np.ndarray] = dict(done or {})
    failures: Dict[str, str] = {}
    todo = [i for i, token in enumerate(dataset.tokens) if token not in results]
    subset = torch.utils.data.Subset(dataset, todo)
    loader = torch.utils.data.DataLoader(
        subset, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate_scene_features
    )
    bar = tqdm(total=len(dataset), initial=len(dataset) - len(todo), unit="scene",
               desc=f"sampling {len(seeds)} seed(s)", disable=not progress)
    for tokens, batch, batch_failures in loader:
        for token, error in batch_failures.items():
            if fail_fast:
                raise ScoringError(f"token {token}: cannot build the agent input / features: {error}")
            logger.warning("token %s: cannot build the agent input / features, left out: %s", token, error)
        failures.update(batch_failures)
        if batch is not None:
            poses = _check_sampled(agent.sample_trajectories(batch, seeds), len(tokens), seeds, num_poses)
            results.update({token: poses[i] for i, token in enumerate(tokens)})
        bar.update(len(tokens) + len(batch_failures))
        if on_batch is not None:
            on_batch(results, failures)
    bar.close()
    return results, failures


def seed_submissions(
    poses_by_token: Dict[str, np.ndarray],
    seeds: Sequence[int],
    first_stage_tokens: Sequence[str],
    second_stage_tokens: Sequence[str],
    trajectory_sampling: Any,
    team: Optional[TeamInfo] = None,
) -> Dict[int, Dict[str, Any]]:
    """One NAVSIM submission dict per seed from the batched poses (``[S, num_poses, 3]`` per token)."""
    def stage(tokens: Sequence[str], index: int) -> Dict[str, Trajectory]:
        return {
            token: Trajectory(np.ascontiguousarray(poses_by_token[token][index], dtype=np.float32), trajectory_sampling)
            for token in tokens
            if token in poses_by_token
        }

    return {
        int(seed): build_submission(stage(first_stage_tokens, index), stage(second_stage_tokens, index), team)
        for index, seed in enumerate(seeds)
    }


def load_partial(path: Path, seeds: Sequence[int], tokens: Iterable[str]) -> Dict[str, np.ndarray]:
    """The poses of an interrupted sampling pass, if it was for exactly these seeds."""
    if not path.is_file():
        return {}
    partial = load_pickle(path, DATA_CLASSES)  # {"seeds": [...], "poses": {token: array}}
    if not isinstance(partial, dict) or not isinstance(partial.get("poses"), dict):
        raise ScoringError(f"{path}: not a partial sampling file (a dict with 'seeds' and 'poses'), "
                           f"got {type(partial).__name__}; remove it to sample from the start")
    if list(partial.get("seeds", [])) != [int(s) for s in seeds]:
        logger.warning("%s was written for seeds %s, not %s: ignored", path, partial.get("seeds"), list(seeds))
        return {}
    _check_partial_shapes(path, list(partial["seeds"]), partial["poses"])
    wanted = set(tokens)
    return {token: poses for token, poses in partial["poses"].items() if token in wanted}


def _check_partial_shapes(path: Path, seeds: List[int], poses_by_token: Dict[str, Any]) -> None:
    """Each token's poses are ``[S, num_poses, 3]`` with S = ``len(seeds)`` (seed i at index i), one
    shape for all tokens: a file whose 'poses' disagree with its 'seeds' would hand one seed's
    trajectory to another, or fail deep in the submission writer; it is named instead."""
    shapes = {}
    for token, poses in poses_by_token.items():
        shape = tuple(getattr(poses, "shape", ()))
        if len(shape) != 3 or shape[0] != len(seeds) or shape[2] != 3:
            raise ScoringError(f"{path}: 'poses' of token {token!r} has shape {shape}, but 'seeds' lists {len(seeds)} "
                               f"seed(s) {seeds}: expected [{len(seeds)}, num_poses, 3]; remove it to sample from the start")
        shapes.setdefault(shape, token)
    if len(shapes) > 1:
        (a, ta), (b, tb) = list(shapes.items())[:2]
        raise ScoringError(f"{path}: 'poses' of token {ta!r} has shape {a} but of token {tb!r} {b}: one agent samples "
                           "one shape; remove it to sample from the start")


def save_partial(path: Path, seeds: Sequence[int], poses_by_token: Dict[str, np.ndarray]) -> None:
    payload = {"seeds": [int(s) for s in seeds], "poses": dict(poses_by_token)}
    atomic_write_bytes(path, pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL))



def _pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def compute_trajectories_with_devkit(
    cfg: Any, protocol: str, out_dir: Path, seeds: List[int], options: Optional[SamplingOptions] = None
) -> None:
    """Sample all ``seeds`` for every scene of the split of NAVSIM config ``cfg`` (composed by
    ``navsim_runner.compose_navsim_config``) and write each seed's submission.pkl."""
    options = options or SamplingOptions()
    from hydra.utils import instantiate

    agent = instantiate(cfg.agent)
    if not hasattr(agent, "sample_trajectories"):
        raise ScoringError(f"agent {type(agent).__name__} has no sample_trajectories(features, seeds); use agent=wa_jepa_agent")
    agent.initialize()
    agent.to(_pick_device(options.device))
    agent.eval()
    scene_filter = instantiate(cfg.train_test_split.scene_filter)
    synthetic = bool(getattr(scene_filter, "include_synthetic_scenes", False))
    split = split_name(cfg)
    synthetic_scenes_path = resolved_config_value(cfg, "synthetic_scenes_path") if synthetic else None
    if synthetic and split != "navhard_two_stage" and "navhard_two_stage" in str(synthetic_scenes_path):
        logger.warning("split %s with the default navhard_two_stage synthetic paths; pass synthetic_sensor_path= and "
                       "synthetic_scenes_path= for this split (as NAVSIM's scripts do)", split)
    if protocol == "v1":  # NAVSIM v1.1's SceneLoader(data_path, sensor_blobs_path, scene_filter, sensor_config)
        loader = scene_loader_class()(
            data_path=Path(resolved_config_value(cfg, "navsim_log_path")), sensor_blobs_path=Path(resolved_config_value(cfg, "sensor_blobs_path")),
            scene_filter=scene_filter, sensor_config=agent.get_sensor_config(),
        )
    else:
        loader = scene_loader_class()(
            data_path=Path(resolved_config_value(cfg, "navsim_log_path")),
            original_sensor_path=Path(resolved_config_value(cfg, "original_sensor_path")),
            scene_filter=scene_filter,
            synthetic_sensor_path=Path(resolved_config_value(cfg, "synthetic_sensor_path")) if synthetic else None,
            synthetic_scenes_path=Path(synthetic_scenes_path) if synthetic else None,
            sensor_config=agent.get_sensor_config(),
        )
    first_stage = list(getattr(loader, "tokens_stage_one", None) or loader.tokens)  # v1.1 has .tokens only
    second_stage = list(loader.reactive_tokens_stage_two or []) if protocol == "two-stage" else []
    tokens = first_stage + second_stage
    if not tokens:
        raise ScoringError(f"the scene loader of split {split} found no scenes under {resolved_config_value(cfg, 'navsim_log_path')}")
    logger.info("split %s: %d stage-one and %d stage-two scenes, seeds %s", split, len(first_stage), len(second_stage), seeds)

    partial_path = out_dir / PARTIAL_FILE
    done = load_partial(partial_path, seeds, tokens)
    batches_since_save = [0]

    def checkpoint(results: Dict[str, np.ndarray], failures: Dict[str, str]) -> None:
        batches_since_save[0] += 1
        if options.save_every > 0 and batches_since_save[0] >= options.save_every:
            save_partial(partial_path, seeds, results)
            batches_since_save[0] = 0

    dataset = SplitFeatureDataset(tokens, loader, agent.get_feature_builders())
    poses, failures = sample_seed_trajectories(
        agent, dataset, seeds, batch_size=options.batch_size, num_workers=options.loader_workers,
        progress=options.progress, done=done, on_batch=checkpoint, fail_fast=options.fail_fast,
    )
    atomic_write_text(out_dir / SPLIT_TOKENS_FILE, json.dumps({"split": split, "stage_one": first_stage, "stage_two": second_stage}) + "\n")
    submissions = seed_submissions(poses, seeds, first_stage, second_stage, agent.trajectory_sampling, options.team)
    for seed, submission in submissions.items():
        write_submission(seed_dir(out_dir, seed) / SUBMISSION_FILE, submission)
    if failures:
        atomic_write_text(out_dir / FAILURES_FILE, json.dumps(failures, indent=2, sort_keys=True) + "\n")
        logger.warning("%d token(s) failed and are left out of the submissions: %s", len(failures), out_dir / FAILURES_FILE)
    if partial_path.is_file():
        partial_path.unlink()
