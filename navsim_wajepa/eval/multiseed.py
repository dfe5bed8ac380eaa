"""``wajepa score``: 10-seed NAVSIM scoring through NAVSIM's own evaluator.

The paper scores its stochastic flow sampler with a fixed set of seeds, each seed a full and
independent NAVSIM evaluation. This module does that in three steps, never re-implementing
PDMS / EPDMS:

1. **Trajectories.** NAVSIM's ``SceneLoader`` gives the split's tokens (``tokens_stage_one``; for
   two-stage splits also ``reactive_tokens_stage_two`` from the synthetic scenes). Every scene is
   encoded once and all seeds are sampled in one batched pass
   (``agent.sample_trajectories(features, seeds) -> [B, S, 8, 3]``: seed k gives the
   same trajectory alone or in a batch). Each seed's trajectories are stored as a NAVSIM
   submission pickle ``<out>/seed_<k>/submission.pkl`` with exactly the structure of
   ``run_create_submission_pickle.py``.
2. **Scoring.** For each seed, NAVSIM's own scoring main runs in a subprocess
   (``run_pdm_score_one_stage.py`` for one-stage splits such as navtest, ``run_pdm_score.py`` for
   navhard_two_stage / warmup_two_stage), with the user's NAVSIM overrides and
   ``agent=`` replaced by :class:`PrecomputedTrajectoryAgent`, which serves the seed's stored
   trajectory for ``scene.scene_metadata.initial_token`` (``requires_scene=True`` is what makes
   NAVSIM hand it the scene). NAVSIM therefore does everything else: token selection (scene tokens
   intersected with the metric cache), traffic policies, PDM simulation and scoring, the human
   penalty filter, the extended-comfort aggregation and the two-stage weighting, and it writes its
   CSV to ``<out>/seed_<k>/<timestamp>.csv`` (hydra files under ``seed_<k>/code/hydra``).
   ``run_pdm_score_from_submission.py`` is not used: at 359c7f7 it only implements the two-stage
   aggregation (it reads ``train_test_split.reactive_all_mapping``, which one-stage splits lack) and
   it scores stage one with reactive traffic, unlike ``run_pdm_score_one_stage.py``.
3. **Aggregate.** A sidecar ``<csv>.meta.json`` (split, human_penalty_filter, epdms_variant, seed,
   navsim_commit, ...) is written next to each CSV and ``eval.stats.summarize_score_csvs`` writes
   ``<out>/summary.md`` and ``<out>/summary.json``.

Resumable: a seed whose CSV exists is not scored again; a seed whose ``submission.pkl`` exists is
not sampled again; an interrupted sampling pass resumes from ``<out>/trajectories.partial.pkl``.

NAVSIM types come only through ``navsim_wajepa.devkit``; NAVSIM's scripts are run as
subprocesses (``python -m <module>``) and its hydra configs are composed by name, so nothing here
imports ``navsim`` itself.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import pickle
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
import torch

from .. import devkit
from ..devkit import AbstractAgent, SensorConfig, Trajectory
from ..fileio import atomic_write_bytes, atomic_write_text
from .stats import (
    ALL_SUMMARY_TOKENS,
    ScoreCSVError,
    format_table,
    read_score_csv,
    sidecar_path,
    summarize_score_csvs,
)

logger = logging.getLogger(__name__)

# NAVSIM @ 359c7f7: the scoring config both scoring mains use, and the mains themselves.
NAVSIM_SCORING_CONFIG_MODULE = "navsim.planning.script.config.pdm_scoring"
NAVSIM_SCORING_CONFIG_NAME = "default_run_pdm_score"
NAVSIM_MAIN_MODULES: Dict[str, str] = {
    "one-stage": "navsim.planning.script.run_pdm_score_one_stage",
    "two-stage": "navsim.planning.script.run_pdm_score",
    # NAVSIM v1.1 (another environment): the same file name computes v1 PDMS with the same config name
    "v1": "navsim.planning.script.run_pdm_score",
}
PROTOCOLS = tuple(NAVSIM_MAIN_MODULES)
EPDMS_FIX_COMMIT = "359c7f7"  # "Fix human filter bug (Issue #151)": EPDMS from here on, EPDMS* before

# The dict NAVSIM's run_create_submission_pickle.py pickles, in its key order.
SUBMISSION_KEYS: Tuple[str, ...] = (
    "team_name",
    "authors",
    "email",
    "institution",
    "country / region",
    "first_stage_predictions",
    "second_stage_predictions",
)
SUBMISSION_FILE = "submission.pkl"
PARTIAL_FILE = "trajectories.partial.pkl"
FAILURES_FILE = "trajectory_failures.json"
IDENTITY_FILE = "run_identity.json"  # what determines this folder's results (checkpoint, config, split, cache, devkit)
SPLIT_TOKENS_FILE = "split_tokens.json"  # the split's stage-one / stage-two tokens, written with the trajectories
FILTER_OFF_DIR = "filter_off"
SUMMARY_STEM = "summary"
REPLAY_AGENT_TARGET = "navsim_wajepa.eval.multiseed.PrecomputedTrajectoryAgent"

INSTALL_HINT = (
    "wajepa score needs the real NAVSIM devkit (github.com/autonomousvision/navsim, commit 359c7f7 or later) "
    "and nuplan-devkit (tag nuplan-devkit-v1.2), both installed from source with `pip install -e`; neither is "
    "on PyPI, and the PyPI package named 'navsim' is an unrelated project. See the README section "
    "'Install' and docs/scoring.md. (If they are installed, check that "
    "NAVSIM_WAJEPA_FORCE_STANDINS is not set and that `python -c \"import navsim.agents.abstract_agent\"` works.)"
)


class DevkitMissingError(RuntimeError):
    """The NAVSIM / nuPlan devkits are not importable; the message says how to install them."""


class ScoringError(RuntimeError):
    """A multi-seed scoring step failed; the message names the seed, file or setting."""


def require_devkit() -> None:
    if not devkit.HAVE_NAVSIM:
        raise DevkitMissingError(INSTALL_HINT)


# ---------------------------------------------------------------------------------------------
# Submission pickles (the format of NAVSIM's run_create_submission_pickle.py)
# ---------------------------------------------------------------------------------------------


@dataclass
class TeamInfo:
    """The submission's identity fields (NAVSIM's config keys team_name, authors, email,
    institution, country; the pickle stores the last one as "country / region")."""

    team_name: str = "navsim-wajepa"
    authors: str = "navsim-wajepa"
    email: str = ""
    institution: str = ""
    country: str = ""


def build_submission(
    first_stage: Dict[str, Trajectory],
    second_stage: Dict[str, Trajectory],
    team: Optional[TeamInfo] = None,
) -> Dict[str, Any]:
    """The submission dict of NAVSIM's ``run_create_submission_pickle.py``: identity fields plus
    ``first_stage_predictions`` / ``second_stage_predictions``, each a one-element list holding
    ``{token: Trajectory}``."""
    team = team or TeamInfo()
    return {
        "team_name": team.team_name,
        "authors": team.authors,
        "email": team.email,
        "institution": team.institution,
        "country / region": team.country,
        "first_stage_predictions": [dict(first_stage)],
        "second_stage_predictions": [dict(second_stage)],
    }


def validate_submission(submission: Any, source: str) -> None:
    """Check NAVSIM's submission structure; errors name ``source`` and the offending key/token."""
    if not isinstance(submission, dict):
        raise ScoringError(f"{source}: expected a submission dict, got {type(submission).__name__}")
    missing = [k for k in SUBMISSION_KEYS if k not in submission]
    if missing:
        raise ScoringError(f"{source}: submission lacks key(s) {missing}; expected {list(SUBMISSION_KEYS)}")
    for key in ("first_stage_predictions", "second_stage_predictions"):
        value = submission[key]
        if not isinstance(value, list) or len(value) != 1 or not isinstance(value[0], dict):
            raise ScoringError(f"{source}: {key!r} must be a one-element list holding a dict token -> Trajectory")
        for token, trajectory in value[0].items():
            poses = getattr(trajectory, "poses", None)
            if not isinstance(token, str) or poses is None or np.ndim(poses) != 2 or np.shape(poses)[1] != 3:
                raise ScoringError(
                    f"{source}: {key!r} entry {token!r} is not a Trajectory with (num_poses, 3) poses"
                )


def write_submission(path: Path, submission: Dict[str, Any]) -> None:
    validate_submission(submission, str(path))
    atomic_write_bytes(Path(path), pickle.dumps(submission, protocol=pickle.HIGHEST_PROTOCOL))


def read_submission(path: Path) -> Dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ScoringError(f"{path}: no such submission pickle")
    with open(path, "rb") as stream:
        submission = pickle.load(stream)  # our own file; unpickling needs the devkit's Trajectory class
    validate_submission(submission, str(path))
    return submission


def submission_trajectories(submission: Dict[str, Any]) -> Dict[str, Trajectory]:
    """All ``{token: Trajectory}`` of a submission, stage one and stage two merged (original
    tokens are 16 hex characters, synthetic ones 17, so they never collide)."""
    merged: Dict[str, Trajectory] = dict(submission["first_stage_predictions"][0])
    merged.update(submission["second_stage_predictions"][0])
    return merged


# ---------------------------------------------------------------------------------------------
# The NAVSIM-facing agent that serves precomputed trajectories
# ---------------------------------------------------------------------------------------------


class PrecomputedTrajectoryAgent(AbstractAgent):
    """Serves one seed's stored trajectories to NAVSIM's scoring mains.

    ``requires_scene=True`` makes NAVSIM call ``compute_trajectory(agent_input, scene)``; the
    trajectory is looked up by ``scene.scene_metadata.initial_token`` (NAVSIM's token of the
    scene: the current frame of an original scene, the initial token of a synthetic one). A token
    without a stored trajectory raises, which NAVSIM records as a failed (``valid=False``) row,
    as it does for an agent that fails. No sensors are loaded.
    """

    def __init__(self, trajectory_sampling: Any = None, submission_path: Optional[str] = None):
        if not submission_path:
            raise ValueError("PrecomputedTrajectoryAgent needs submission_path (a seed's submission.pkl)")
        if trajectory_sampling is None:  # NAVSIM v1.1's constant_velocity_agent yaml has none
            from ..devkit import TrajectorySampling

            trajectory_sampling = TrajectorySampling(time_horizon=4, interval_length=0.5)
        if devkit.agent_init_takes_trajectory_sampling():
            super().__init__(trajectory_sampling=trajectory_sampling, requires_scene=True)
        else:  # NAVSIM v1.1
            super().__init__(requires_scene=True)
            self._trajectory_sampling = trajectory_sampling
        self._submission_path = str(submission_path)
        self._trajectories: Optional[Dict[str, Trajectory]] = None

    def name(self) -> str:
        return "wajepa_precomputed_trajectories"

    def get_sensor_config(self) -> SensorConfig:
        return SensorConfig.build_no_sensors()

    def initialize(self) -> None:
        self._trajectories = submission_trajectories(read_submission(Path(self._submission_path)))

    def compute_trajectory(self, agent_input: Any, scene: Any = None) -> Trajectory:
        if self._trajectories is None:
            self.initialize()
        if scene is None:
            raise ValueError("PrecomputedTrajectoryAgent needs the scene (requires_scene=True) to find its token")
        token = scene.scene_metadata.initial_token
        trajectory = self._trajectories.get(token)
        if trajectory is None:
            raise KeyError(f"token {token!r} has no precomputed trajectory in {self._submission_path}")
        return trajectory


# ---------------------------------------------------------------------------------------------
# Sampling all seeds in batched passes
# ---------------------------------------------------------------------------------------------


class SceneFeatureDataset(torch.utils.data.Dataset):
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


def _distinct_seeds(seeds: Sequence[int]) -> bool:
    """True when ``seeds`` is non-empty and lists no seed twice."""
    return bool(seeds) and len(set(seeds)) == len(seeds)


def sample_seed_trajectories(
    agent: Any,
    dataset: SceneFeatureDataset,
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
    if not _distinct_seeds(seeds):
        raise ValueError(f"seeds must be a non-empty list of distinct integers, got {seeds}")
    num_poses = int(agent._trajectory_sampling.num_poses)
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
    with open(path, "rb") as stream:
        partial = pickle.load(stream)
    if list(partial.get("seeds", [])) != [int(s) for s in seeds]:
        logger.warning("%s was written for seeds %s, not %s: ignored", path, partial.get("seeds"), list(seeds))
        return {}
    wanted = set(tokens)
    return {token: poses for token, poses in partial["poses"].items() if token in wanted}


def save_partial(path: Path, seeds: Sequence[int], poses_by_token: Dict[str, np.ndarray]) -> None:
    payload = {"seeds": [int(s) for s in seeds], "poses": dict(poses_by_token)}
    atomic_write_bytes(path, pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL))


# ---------------------------------------------------------------------------------------------
# Output layout and resumability
# ---------------------------------------------------------------------------------------------


def seed_dir(out_dir: Path, seed: int) -> Path:
    return Path(out_dir) / f"seed_{int(seed)}"


def find_seed_csv(directory: Path) -> Optional[Path]:
    """The NAVSIM score CSV of a seed folder (``<timestamp>.csv`` directly inside it), newest
    first if a seed was scored more than once; None if there is none."""
    directory = Path(directory)
    if not directory.is_dir():
        return None
    csvs = sorted((p for p in directory.glob("*.csv") if p.is_file()), key=lambda p: (p.stat().st_mtime, p.name))
    if len(csvs) > 1:
        logger.warning("%s holds %d score CSVs; using the newest, %s", directory, len(csvs), csvs[-1].name)
    return csvs[-1] if csvs else None


@dataclass
class SeedPlan:
    """What is left to do per seed: ``need_trajectories`` (no submission.pkl yet) and
    ``need_scoring`` (no CSV yet, for the main run or for the filter-off run)."""

    seeds: List[int]
    with_filter_off: bool = False
    need_trajectories: List[int] = field(default_factory=list)
    need_scoring: List[int] = field(default_factory=list)
    need_scoring_filter_off: List[int] = field(default_factory=list)
    # the CSVs found while planning, {seed: path}, so that execute_plan does not look again
    csvs: Dict[int, Path] = field(default_factory=dict)
    csvs_filter_off: Dict[int, Path] = field(default_factory=dict)


def complete_seed_csv(directory: Path) -> Optional[Path]:
    """``find_seed_csv``, counting only a CSV that parses as a complete NAVSIM score file (header,
    per-scenario rows, summary row). A CSV cut short (NAVSIM killed while writing it) is renamed to
    ``<name>.incomplete`` so that the seed is scored again."""
    csv = find_seed_csv(directory)
    if csv is None:
        return None
    try:
        read_score_csv(str(csv))
    except ScoreCSVError as error:
        aside = csv.with_name(csv.name + ".incomplete")
        csv.rename(aside)
        logger.warning("%s is not a complete score CSV (%s); moved to %s, the seed is scored again", csv, error, aside.name)
        return complete_seed_csv(directory)
    return csv


def plan_seeds(out_dir: Path, seeds: Sequence[int], with_filter_off: bool = False) -> SeedPlan:
    plan = SeedPlan(seeds=[int(s) for s in seeds], with_filter_off=with_filter_off)
    for seed in plan.seeds:
        directory = seed_dir(out_dir, seed)
        csv = complete_seed_csv(directory)
        off_csv = complete_seed_csv(directory / FILTER_OFF_DIR) if with_filter_off else None
        has_csv, has_off_csv = csv is not None, off_csv is not None
        if has_csv:
            plan.csvs[seed] = csv
        if has_off_csv:
            plan.csvs_filter_off[seed] = off_csv
        needs_scoring = not has_csv or (with_filter_off and not has_off_csv)
        if needs_scoring and not (directory / SUBMISSION_FILE).is_file():
            plan.need_trajectories.append(seed)
        if not has_csv:
            plan.need_scoring.append(seed)
        if with_filter_off and not has_off_csv:
            plan.need_scoring_filter_off.append(seed)
    return plan


def execute_plan(
    out_dir: Path,
    plan: SeedPlan,
    compute_trajectories: Callable[[List[int]], None],
    score_seed: Callable[[int, Path, bool], Path],
) -> Tuple[List[Path], List[Path]]:
    """Run what ``plan`` says is missing and return (main CSVs, filter-off CSVs) of all seeds.

    ``compute_trajectories(seeds)`` must write ``seed_<k>/submission.pkl`` for those seeds (one
    batched pass for all of them); ``score_seed(seed, output_dir, filter_off)`` runs NAVSIM on the
    seed's pickle and returns the CSV it wrote."""
    if plan.need_trajectories:
        compute_trajectories(list(plan.need_trajectories))
        missing = [s for s in plan.need_trajectories if not (seed_dir(out_dir, s) / SUBMISSION_FILE).is_file()]
        if missing:
            raise ScoringError(f"trajectory pass finished without writing submission.pkl for seed(s) {missing}")

    def scored(seed: int, output_dir: Path, filter_off: bool) -> Optional[Path]:
        csv = score_seed(seed, output_dir, filter_off)
        return Path(csv) if csv is not None else find_seed_csv(output_dir)

    found, found_off = dict(plan.csvs), dict(plan.csvs_filter_off)
    for seed in plan.need_scoring:
        found[seed] = scored(seed, seed_dir(out_dir, seed), False)
    for seed in plan.need_scoring_filter_off:
        found_off[seed] = scored(seed, seed_dir(out_dir, seed) / FILTER_OFF_DIR, True)
    main_csvs: List[Path] = []
    off_csvs: List[Path] = []
    for seed in plan.seeds:
        csv = found.get(seed)
        if csv is None:
            raise ScoringError(f"seed {seed}: no score CSV in {seed_dir(out_dir, seed)} after scoring")
        main_csvs.append(csv)
        if plan.with_filter_off:
            off = found_off.get(seed)
            if off is None:
                raise ScoringError(f"seed {seed}: no filter-off score CSV in {seed_dir(out_dir, seed) / FILTER_OFF_DIR}")
            off_csvs.append(off)
    return main_csvs, off_csvs


def write_seed_metadata(csv_path: Path, metadata: Dict[str, Any]) -> Path:
    """The ``<csv>.meta.json`` sidecar that ``eval.stats`` reads."""
    target = Path(sidecar_path(str(csv_path)))
    atomic_write_text(target, json.dumps(metadata, indent=2, sort_keys=True) + "\n")
    return target


def write_summary(out_dir: Path, main_csvs: Sequence[Path], off_csvs: Sequence[Path] = ()) -> str:
    """Seed statistics over the per-seed CSVs: ``<out>/summary.md`` and ``summary.json``; returns the md."""
    summary = summarize_score_csvs([str(p) for p in main_csvs], [str(p) for p in off_csvs])
    markdown = format_table(summary.stats_by_metric, "md", meta=summary.meta())
    atomic_write_text(Path(out_dir) / f"{SUMMARY_STEM}.md", markdown)
    atomic_write_text(
        str(Path(out_dir) / f"{SUMMARY_STEM}.json"), format_table(summary.stats_by_metric, "json", meta=summary.meta())
    )
    return markdown


# ---------------------------------------------------------------------------------------------
# Hydra overrides and NAVSIM subprocesses
# ---------------------------------------------------------------------------------------------

_OVERRIDE_KEY = re.compile(r"^[~+]{0,2}([A-Za-z_][\w./@-]*)")


def override_key(override: str) -> str:
    """The config key of a hydra override (``+agent.x=1`` -> ``agent.x``; ``~agent`` -> ``agent``)."""
    match = _OVERRIDE_KEY.match(override)
    if not match:
        raise ValueError(f"not a hydra override: {override!r} (expected key=value)")
    return match.group(1)


def _is_agent_override(override: str) -> bool:
    key = override_key(override)
    return key == "agent" or key.startswith("agent.") or key.startswith("agent@")


def _quoted(value: str) -> str:
    if "'" in value or "\\" in value:
        raise ScoringError(f"path {value!r} contains a quote or backslash, which hydra overrides cannot carry")
    return f"'{value}'"


def scoring_overrides(
    user_overrides: Sequence[str],
    submission_path: Path,
    output_dir: Path,
    filter_off: bool = False,
) -> List[str]:
    """The overrides of one NAVSIM scoring run: the user's NAVSIM overrides (split, metric
    cache, worker, traffic agents, scorer, paths, ...) without the ``agent`` ones, then the
    precomputed-trajectory agent (on top of NAVSIM's own ``constant_velocity_agent`` entry, whose
    ``trajectory_sampling`` it keeps) and the seed's output folder."""
    replaced = {"output_dir"} | ({"scorer.config.human_penalty_filter"} if filter_off else set())
    kept = [o for o in user_overrides if not _is_agent_override(o) and override_key(o) not in replaced]
    keys = {override_key(o) for o in kept}
    extra = [
        "agent=constant_velocity_agent",
        f"agent._target_={REPLAY_AGENT_TARGET}",
        f"+agent.submission_path={_quoted(str(Path(submission_path).resolve()))}",
        f"output_dir={_quoted(str(Path(output_dir).resolve()))}",
    ]
    if "experiment_name" not in keys:
        extra.append("experiment_name=wajepa_multiseed")
    if filter_off:
        extra.append("scorer.config.human_penalty_filter=false")
    return kept + extra


SCORED_SPLIT_PREFIX = "wajepa_scored_"


def without_failed_tokens_overrides(cfg: Any, user_overrides: Sequence[str], out_dir: Path,
                                    failed: Iterable[str]) -> List[str]:
    """Overrides that make NAVSIM score the split without the tokens whose inputs failed to load.

    NAVSIM's one-stage main (359c7f7) cannot record a failing token: the NaN row it makes breaks its
    final ``np.stack`` of the weighted metrics and the whole run dies. So the failed tokens are left
    out of NAVSIM's run (a copy of the split's config with an explicit token list, written to
    ``out_dir/navsim_config``) and added back as ``valid=False`` rows by ``append_failed_rows``."""
    from omegaconf import OmegaConf

    split_cfg = OmegaConf.to_container(cfg.train_test_split, resolve=True)
    record = json.loads((Path(out_dir) / SPLIT_TOKENS_FILE).read_text())
    failed = set(failed)
    split_cfg["scene_filter"]["tokens"] = [t for t in record["stage_one"] if t not in failed]
    name = SCORED_SPLIT_PREFIX + re.sub(r"[^\w-]", "_", str(record["split"]))
    config_root = Path(out_dir) / "navsim_config"
    atomic_write_text(config_root / "train_test_split" / f"{name}.yaml", OmegaConf.to_yaml(OmegaConf.create(split_cfg)))
    kept, searchpath = [], []
    for override in user_overrides:
        key = override_key(override)
        if key == "hydra.searchpath":
            searchpath = [p.strip() for p in override.split("=", 1)[1].strip().strip("[]").split(",") if p.strip()]
        elif key != "train_test_split":
            kept.append(override)
    searchpath = searchpath or ["pkg://navsim.planning.script.config.common"]
    return kept + [f"hydra.searchpath=[{','.join(searchpath + [f'file://{config_root.resolve()}'])}]",
                   f"train_test_split={name}"]


def append_failed_rows(csv_path: Path, failed: Sequence[str]) -> int:
    """Add a ``valid=False`` row (metrics empty) for each failed token that NAVSIM's CSV lacks,
    before its summary row, and mark the summary row invalid, as NAVSIM does for a failing agent.
    Written atomically; returns how many rows were added."""
    import pandas as pd

    frame = pd.read_csv(csv_path, dtype={"token": str}, index_col=0)
    missing = [t for t in failed if t not in set(frame["token"])]
    if not missing:
        return 0
    is_summary = frame["token"].isin(ALL_SUMMARY_TOKENS)
    rows = pd.DataFrame({"token": missing, "valid": False})
    combined = pd.concat([frame[~is_summary], rows, frame[is_summary].assign(valid=False)], ignore_index=True)
    atomic_write_text(csv_path, combined.to_csv())
    return len(missing)


def _die_with_parent() -> None:
    """In the child, before exec: on Linux, ask the kernel to send SIGTERM when the parent dies, so
    that a kill -9 of ``wajepa score`` does not leave NAVSIM running on its own (elsewhere a no-op)."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)


def run_navsim_main(module: str, overrides: Sequence[str], log_path: Path, echo: bool = True) -> None:
    """``python -m <module> <overrides>`` in this interpreter; output to ``log_path`` (and stdout)."""
    command = [sys.executable, "-m", module, *overrides]
    log_path.parent.mkdir(parents=True, exist_ok=True)
    logger.info("running %s", " ".join(shlex.quote(c) for c in command))
    tail: List[str] = []
    with open(log_path, "w") as log:
        log.write("$ " + " ".join(shlex.quote(c) for c in command) + "\n")
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                   preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        assert process.stdout is not None
        try:
            for line in process.stdout:
                log.write(line)
                tail = (tail + [line])[-40:]
                if echo:
                    sys.stdout.write(line)
            code = process.wait()
        except BaseException:  # Ctrl-C or an error here: NAVSIM goes with us
            process.terminate()
            process.wait(timeout=30)
            raise
    if code != 0:
        raise ScoringError(
            f"NAVSIM's {module} exited with status {code}; full log: {log_path}\n--- last lines ---\n" + "".join(tail)
        )


def navsim_source_root() -> Optional[Path]:
    """The folder of the installed NAVSIM checkout (the parent of the ``navsim`` package), found
    without importing it."""
    import importlib.util

    spec = importlib.util.find_spec("navsim")
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0]).parent


def navsim_commit(root: Optional[Path]) -> Optional[str]:
    if root is None:
        return None
    try:
        result = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    except OSError:
        return None
    if result.returncode != 0:
        return None
    return result.stdout.strip() or None


def detect_epdms_variant(root: Optional[Path]) -> Optional[str]:
    """"EPDMS" if the installed evaluator has the human-filter fix of 359c7f7, "EPDMS*" if not,
    None if unknown. Git ancestry when the devkit is a git checkout; otherwise the fix's mark in
    ``navsim/evaluate/pdm_score.py`` (the fix added the ``WeightedMetricIndex`` import used to
    recompute the weighted metrics after the filter)."""
    if root is None:
        return None
    try:
        result = subprocess.run(
            ["git", "-C", str(root), "merge-base", "--is-ancestor", EPDMS_FIX_COMMIT, "HEAD"],
            capture_output=True, text=True,
        )
        if result.returncode in (0, 1):
            return "EPDMS" if result.returncode == 0 else "EPDMS*"
    except OSError:
        pass
    source = root / "navsim" / "evaluate" / "pdm_score.py"
    if source.is_file():
        return "EPDMS" if "WeightedMetricIndex" in source.read_text() else "EPDMS*"
    return None


# ---------------------------------------------------------------------------------------------
# NAVSIM configuration (composed in-process with NAVSIM's own hydra configs)
# ---------------------------------------------------------------------------------------------


def compose_navsim_config(overrides: Sequence[str]) -> Any:
    """NAVSIM's ``default_run_pdm_score`` config with the user's overrides (the config both
    scoring mains use; the ``hydra_plugins`` search-path plugin makes ``agent=wa_jepa_agent``
    resolvable)."""
    from hydra import compose, initialize_config_module

    with initialize_config_module(config_module=NAVSIM_SCORING_CONFIG_MODULE, version_base=None):
        return compose(config_name=NAVSIM_SCORING_CONFIG_NAME, overrides=list(overrides), return_hydra_config=True)


def split_name(cfg: Any) -> str:
    from omegaconf import OmegaConf

    return str(OmegaConf.select(cfg, "hydra.runtime.choices.train_test_split", default="unknown"))


def detect_protocol(cfg: Any) -> str:
    """v1 (PDMS) under NAVSIM v1.x; otherwise two-stage when the split has stage-two reactive synthetic
    scenes (navhard_two_stage, warmup_two_stage, private_test_hard_two_stage), else one-stage (navtest, ...)."""
    from omegaconf import OmegaConf

    if str(devkit.NAVSIM_VERSION or "").startswith("1"):
        return "v1"
    reactive = OmegaConf.select(cfg, "train_test_split.scene_filter.reactive_synthetic_initial_tokens", default=None)
    return "two-stage" if reactive is not None else "one-stage"


def _resolved(cfg: Any, key: str) -> str:
    from omegaconf import OmegaConf
    from omegaconf.errors import InterpolationResolutionError

    try:
        value = OmegaConf.select(cfg, key, throw_on_missing=True)
    except InterpolationResolutionError as error:
        raise ScoringError(
            f"NAVSIM config {key!r} cannot be resolved ({error}); set OPENSCENE_DATA_ROOT / NUPLAN_MAPS_ROOT / "
            f"NAVSIM_EXP_ROOT or pass {key}=..."
        ) from None
    if value is None:
        raise ScoringError(f"NAVSIM config {key!r} is not set; pass {key}=...")
    return str(value)


def _scene_loader_class() -> Any:
    """NAVSIM's ``SceneLoader``, re-exported by ``navsim_wajepa.devkit``."""
    loader = getattr(devkit, "SceneLoader", None)
    if loader is None:
        raise ScoringError(
            "navsim_wajepa.devkit does not re-export NAVSIM's SceneLoader (navsim.common.dataloader.SceneLoader), "
            "which wajepa score needs to list and load the split's scenes"
        )
    return loader


def metric_cache_tokens(path: str) -> set:
    """The tokens of a NAVSIM metric cache, from its ``metadata/*.csv`` listing (one file path per
    entry, ``.../<log>/<scenario type>/<token>/metric_cache.pkl``)."""
    tokens = set()
    for listing in sorted((Path(path) / "metadata").glob("*.csv")):
        for line in listing.read_text().splitlines():
            parts = Path(line.strip().strip('"')).parts
            if len(parts) >= 2 and parts[-1].endswith(".pkl"):
                tokens.add(parts[-2])
    return tokens


def _check_metric_cache(path: str, split: Optional[str] = None, split_tokens: Optional[Sequence[str]] = None) -> None:
    metadata = Path(path) / "metadata"
    if not metadata.is_dir() or not any(metadata.glob("*.csv")):
        raise ScoringError(
            f"no NAVSIM metric cache at {path} (expected {metadata}/*.csv). Build it first with "
            "`python $NAVSIM_DEVKIT_ROOT/navsim/planning/script/run_metric_caching.py train_test_split=<split> "
            f"metric_cache_path={path}` (same split as scoring)"
        )
    if split_tokens:
        cached = metric_cache_tokens(path)
        if cached and not cached & set(split_tokens):
            raise ScoringError(
                f"the metric cache at {path} holds {len(cached)} tokens, none of them among split {split}'s "
                f"{len(split_tokens)}: it was built for another split. Rebuild it with run_metric_caching.py "
                f"train_test_split={split} metric_cache_path=<a new folder>")


def _file_identity(path: Optional[str]) -> Optional[Dict[str, Any]]:
    """Path, size, mtime and a SHA-256 of the first and last MiB: a changed checkpoint is noticed
    without reading gigabytes."""
    if not path:
        return None
    file = Path(path).expanduser()
    if not file.is_file():
        return {"path": str(path), "exists": False}
    stat = file.stat()
    digest = hashlib.sha256()
    with open(file, "rb") as handle:
        digest.update(handle.read(1 << 20))
        if stat.st_size > 2 << 20:
            handle.seek(-(1 << 20), 2)
            digest.update(handle.read())
    return {"path": str(file.resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns,
            "sha256_head_tail": digest.hexdigest()}


def _metric_cache_identity(path: str) -> Dict[str, Any]:
    """The metric cache's path and its metadata listing (NAVSIM's ``metadata/*.csv`` name every entry)."""
    metadata = Path(path) / "metadata"
    files = sorted(metadata.glob("*.csv")) if metadata.is_dir() else []
    digest = hashlib.sha256()
    for file in files:
        digest.update(file.name.encode())
        digest.update(file.read_bytes())
    return {"path": str(Path(path).resolve()), "metadata_files": len(files), "metadata_sha256": digest.hexdigest()}


def run_identity(cfg: Any, overrides: Sequence[str], split: str, protocol: str, metric_cache_path: Optional[str],
                 navsim_commit_id: Optional[str]) -> Dict[str, Any]:
    """What determines a ``wajepa score`` folder's trajectories and scores."""
    from omegaconf import OmegaConf

    agent = OmegaConf.to_container(cfg.agent, resolve=True) if "agent" in cfg else None
    return {
        "checkpoint": _file_identity(OmegaConf.select(cfg, "agent.checkpoint_path", default=None)),
        "agent": agent,
        "split": split,
        "protocol": protocol,
        "metric_cache": _metric_cache_identity(metric_cache_path) if metric_cache_path else None,
        "navsim_commit": navsim_commit_id,
        "scorer_overrides": sorted(o for o in overrides if not _is_agent_override(o)),
    }


def identity_changes(old: Dict[str, Any], new: Dict[str, Any]) -> List[str]:
    """One line per top-level field that differs (the checkpoint's content, the agent config, ...)."""
    def short(value: Any) -> str:
        text = json.dumps(value, sort_keys=True, default=str)
        return text if len(text) <= 160 else text[:157] + "..."

    return [f"{key}: {short(old.get(key))} -> {short(new.get(key))}" for key in sorted(set(old) | set(new))
            if old.get(key) != new.get(key)]


def _has_results(out_dir: Path) -> bool:
    return any(out_dir.glob("seed_*/*.csv")) or any(out_dir.glob(f"seed_*/{SUBMISSION_FILE}")) or (out_dir / PARTIAL_FILE).is_file()


def check_identity(out_dir: Path, identity: Dict[str, Any], overwrite: bool, resume: bool) -> List[str]:
    """Compare ``out_dir``'s recorded identity with this run's; returns the changes it accepted.
    Without a record or with a differing one, earlier results are an error unless ``overwrite``
    (they are deleted and redone) or ``resume`` (they are kept, and the changes are recorded)."""
    path = out_dir / IDENTITY_FILE
    recorded = json.loads(path.read_text()) if path.is_file() else None
    changes = identity_changes(recorded, identity) if recorded is not None else ["no run_identity.json (an older run)"]
    if _has_results(out_dir) and (recorded is None or changes):
        if overwrite:
            for seed_folder in out_dir.glob("seed_*"):
                shutil.rmtree(seed_folder)
            for name in (PARTIAL_FILE, FAILURES_FILE, SPLIT_TOKENS_FILE):
                (out_dir / name).unlink(missing_ok=True)
            logger.warning("--overwrite: deleted the earlier results in %s (%s)", out_dir, "; ".join(changes))
            changes = []
        elif resume:
            logger.warning("--resume: keeping earlier results in %s although %s", out_dir, "; ".join(changes))
        else:
            raise ScoringError(
                f"{out_dir} holds results of another run; what changed: " + "; ".join(changes)
                + ". Pass --overwrite to delete them and score again, or --resume to keep them anyway")
    else:
        changes = []
    atomic_write_text(path, json.dumps(identity, indent=2, sort_keys=True, default=str) + "\n")
    return changes


def split_token_count(out_dir: Path) -> Optional[int]:
    record = Path(out_dir) / SPLIT_TOKENS_FILE
    return len(json.loads(record.read_text())["stage_one"]) if record.is_file() else None


def check_scored_tokens(out_dir: Path, csvs: Sequence[Path], allow_missing: bool) -> Optional[int]:
    """Every stage-one token of the split must have a row in every seed's CSV: NAVSIM's one-stage
    script silently scores only the tokens its metric cache holds. Returns the split's token count."""
    record = out_dir / SPLIT_TOKENS_FILE
    if not record.is_file():
        logger.warning("%s is missing (trajectories from an older run): the scored tokens are not checked", record)
        return None
    failures = json.loads((out_dir / FAILURES_FILE).read_text()) if (out_dir / FAILURES_FILE).is_file() else {}
    expected = set(json.loads(record.read_text())["stage_one"])
    for csv in csvs:
        scored = read_score_csv(str(csv)).tokens
        missing = sorted(expected - scored)
        if not missing:
            continue
        message = (f"{csv} scored {len(expected) - len(missing)} of the split's {len(expected)} tokens; missing, e.g. "
                   f"{missing[:3]}" + (f" ({sum(t in failures for t in missing)} of them failed to load)" if failures else "")
                   + ". Is the metric cache complete for this split? (rebuild it with run_metric_caching.py)")
        if not allow_missing:
            raise ScoringError(message + " Pass --allow-missing-tokens to summarise the subset anyway")
        logger.warning("SUBSET SCORED: %s", message)
    return len(expected)


def _pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def compute_trajectories_with_devkit(
    cfg: Any, protocol: str, out_dir: Path, seeds: List[int], args: argparse.Namespace
) -> None:
    """Sample all ``seeds`` for every scene of the split and write each seed's submission.pkl."""
    from hydra.utils import instantiate

    agent = instantiate(cfg.agent)
    if not hasattr(agent, "sample_trajectories"):
        raise ScoringError(f"agent {type(agent).__name__} has no sample_trajectories(features, seeds); use agent=wa_jepa_agent")
    agent.initialize()
    agent.to(_pick_device(args.device))
    agent.eval()
    scene_filter = instantiate(cfg.train_test_split.scene_filter)
    synthetic = bool(getattr(scene_filter, "include_synthetic_scenes", False))
    split = split_name(cfg)
    synthetic_scenes_path = _resolved(cfg, "synthetic_scenes_path") if synthetic else None
    if synthetic and split != "navhard_two_stage" and "navhard_two_stage" in str(synthetic_scenes_path):
        logger.warning("split %s with the default navhard_two_stage synthetic paths; pass synthetic_sensor_path= and "
                       "synthetic_scenes_path= for this split (as NAVSIM's scripts do)", split)
    if protocol == "v1":  # NAVSIM v1.1's SceneLoader(data_path, sensor_blobs_path, scene_filter, sensor_config)
        loader = _scene_loader_class()(
            data_path=Path(_resolved(cfg, "navsim_log_path")), sensor_blobs_path=Path(_resolved(cfg, "sensor_blobs_path")),
            scene_filter=scene_filter, sensor_config=agent.get_sensor_config(),
        )
    else:
        loader = _scene_loader_class()(
            data_path=Path(_resolved(cfg, "navsim_log_path")),
            original_sensor_path=Path(_resolved(cfg, "original_sensor_path")),
            scene_filter=scene_filter,
            synthetic_sensor_path=Path(_resolved(cfg, "synthetic_sensor_path")) if synthetic else None,
            synthetic_scenes_path=Path(synthetic_scenes_path) if synthetic else None,
            sensor_config=agent.get_sensor_config(),
        )
    first_stage = list(getattr(loader, "tokens_stage_one", None) or loader.tokens)  # v1.1 has .tokens only
    second_stage = list(loader.reactive_tokens_stage_two or []) if protocol == "two-stage" else []
    tokens = first_stage + second_stage
    if not tokens:
        raise ScoringError(f"the scene loader of split {split} found no scenes under {_resolved(cfg, 'navsim_log_path')}")
    logger.info("split %s: %d stage-one and %d stage-two scenes, seeds %s", split, len(first_stage), len(second_stage), seeds)

    partial_path = out_dir / PARTIAL_FILE
    done = load_partial(partial_path, seeds, tokens)
    batches_since_save = [0]

    def checkpoint(results: Dict[str, np.ndarray], failures: Dict[str, str]) -> None:
        batches_since_save[0] += 1
        if args.save_every > 0 and batches_since_save[0] >= args.save_every:
            save_partial(partial_path, seeds, results)
            batches_since_save[0] = 0

    dataset = SceneFeatureDataset(tokens, loader, agent.get_feature_builders())
    poses, failures = sample_seed_trajectories(
        agent, dataset, seeds, batch_size=args.batch_size, num_workers=args.loader_workers,
        progress=not args.no_progress, done=done, on_batch=checkpoint, fail_fast=args.fail_fast,
    )
    atomic_write_text(out_dir / SPLIT_TOKENS_FILE, json.dumps({"split": split, "stage_one": first_stage, "stage_two": second_stage}) + "\n")
    team = TeamInfo(args.team_name, args.authors, args.email, args.institution, args.country)
    submissions = seed_submissions(poses, seeds, first_stage, second_stage, agent._trajectory_sampling, team)
    for seed, submission in submissions.items():
        write_submission(seed_dir(out_dir, seed) / SUBMISSION_FILE, submission)
    if failures:
        atomic_write_text(out_dir / FAILURES_FILE, json.dumps(failures, indent=2, sort_keys=True) + "\n")
        logger.warning("%d token(s) failed and are left out of the submissions: %s", len(failures), out_dir / FAILURES_FILE)
    if partial_path.is_file():
        partial_path.unlink()


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def parse_seeds(text: str) -> List[int]:
    """``"0-4,7"`` -> ``[0, 1, 2, 3, 4, 7]`` (non-negative seeds)."""
    seeds: List[int] = []
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not match:
            raise argparse.ArgumentTypeError(f"--seeds: {part!r} is not a non-negative integer or a range a-b")
        low = int(match.group(1))
        high = int(match.group(2)) if match.group(2) is not None else low
        if high < low:
            raise argparse.ArgumentTypeError(f"--seeds: the range {part.strip()!r} is empty (write it low-high, e.g. {high}-{low})")
        seeds.extend(range(low, high + 1))
    if not _distinct_seeds(seeds):
        raise argparse.ArgumentTypeError(f"--seeds must list distinct seeds, got {text!r}")
    return seeds


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wajepa score",
        description="Multi-seed NAVSIM scoring of a WA-JEPA checkpoint through NAVSIM's own evaluator. "
        "Options below; every other argument is a NAVSIM hydra override, as for run_pdm_score*.py, e.g. "
        "train_test_split=navtest metric_cache_path=... agent=wa_jepa_agent agent.checkpoint_path=... "
        "experiment_name=... worker=single_machine_thread_pool synthetic_sensor_path=... synthetic_scenes_path=...",
    )
    parser.add_argument("--out", required=True, help="output folder: seed_<k>/{submission.pkl, <timestamp>.csv}, summary.md")
    parser.add_argument("--seeds", type=parse_seeds, default=None,
                        help="comma-separated seeds or ranges, e.g. 0,1,2 or 0-9 (default: the agent config's "
                        "eval_seeds, 0..9)")
    parser.add_argument("--batch-size", type=int, default=16, help="scenes per batched sampling pass (default 16)")
    parser.add_argument("--device", default="auto", help="device of the agent: auto | cpu | cuda | cuda:1 ... (default auto)")
    parser.add_argument("--loader-workers", type=int, default=4, help="DataLoader workers reading scenes (default 4)")
    parser.add_argument("--save-every", type=int, default=25,
                        help="checkpoint sampled trajectories every N batches for resuming (0: never; default 25)")
    parser.add_argument("--protocol", choices=("auto", *PROTOCOLS), default="auto",
                        help="NAVSIM scoring main: one-stage (run_pdm_score_one_stage.py) or two-stage "
                        "(run_pdm_score.py); auto picks from the split (default)")
    parser.add_argument("--with-filter-off", action="store_true",
                        help="also score every seed with scorer.config.human_penalty_filter=false (seed_<k>/filter_off/)")
    parser.add_argument("--epdms-variant", choices=("auto", "EPDMS", "EPDMS*"), default="auto",
                        help="label of the evaluator: EPDMS (>= 359c7f7) or EPDMS* (before the human-filter fix); "
                        "auto detects it from the installed devkit")
    parser.add_argument("--trajectories-only", action="store_true", help="write the per-seed submission pickles, do not score")
    parser.add_argument("--overwrite", action="store_true",
                        help="the folder holds results of another checkpoint, config, split, metric cache or devkit: "
                        "delete them and score again")
    parser.add_argument("--resume", action="store_true",
                        help="keep the folder's earlier results even though what determines them changed (recorded)")
    parser.add_argument("--allow-missing-tokens", action="store_true",
                        help="summarise even if a CSV lacks some of the split's tokens (a loud warning instead of an error)")
    parser.add_argument("--fail-fast", action="store_true", help="stop at the first token whose input fails to load")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--quiet-navsim", action="store_true", help="do not echo NAVSIM's output (it is always in the log)")
    for name, default in (("team-name", "navsim-wajepa"), ("authors", "navsim-wajepa"), ("email", ""),
                          ("institution", ""), ("country", "")):
        parser.add_argument(f"--{name}", default=default, help=f"submission field (default {default!r})")
    return parser


def parse_score_args(argv: Sequence[str]) -> Tuple[argparse.Namespace, List[str]]:
    parser = _parser()
    args, rest = parser.parse_known_args(list(argv))
    not_overrides = [a for a in rest if "=" not in a and not a.startswith("~")]
    if not_overrides:
        parser.error(f"unrecognized arguments {not_overrides}: options start with --, NAVSIM overrides are key=value")
    return args, rest


def score_cli(argv: Sequence[str]) -> int:
    """``wajepa score --out DIR [options] <NAVSIM overrides>``; see docs/scoring.md."""
    args, overrides = parse_score_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        require_devkit()
        return _score(args, overrides)
    except DevkitMissingError as error:
        print(f"wajepa score: error: {error}", file=sys.stderr)
        return 2
    except ScoringError as error:
        print(f"wajepa score: error: {error}", file=sys.stderr)
        return 1


def _score(args: argparse.Namespace, overrides: List[str]) -> int:
    from omegaconf import OmegaConf

    cfg = compose_navsim_config(overrides)
    protocol = detect_protocol(cfg) if args.protocol == "auto" else args.protocol
    split = split_name(cfg)
    if (protocol == "two-stage" and not args.trajectories_only
            and OmegaConf.select(cfg, "train_test_split.reactive_all_mapping", default=None) is None):
        raise ScoringError(f"split {split} has no reactive_all_mapping, which NAVSIM's two-stage scoring needs "
                           "(a split without local ground truth?); submit it with NAVSIM's "
                           "run_create_submission_pickle*.py instead (docs/scoring.md)")
    out_dir = Path(args.out).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    seeds = args.seeds
    if seeds is None:
        from ..agent.config import DEFAULT_SEEDS

        seeds = list(OmegaConf.select(cfg, "agent.config.eval_seeds", default=None) or DEFAULT_SEEDS)
    seeds = [int(s) for s in seeds]
    if not _distinct_seeds(seeds):
        raise ScoringError(f"--seeds has duplicates: {seeds}")
    if protocol == "v1" and args.with_filter_off:
        raise ScoringError("--with-filter-off: NAVSIM v1 PDMS has no human-penalty filter")
    if args.overwrite and args.resume:
        raise ScoringError("--overwrite and --resume exclude each other")
    metric_cache_path = _resolved(cfg, "metric_cache_path")
    root = navsim_source_root()
    commit = navsim_commit(root)
    identity = run_identity(cfg, overrides, split, protocol, None if args.trajectories_only else metric_cache_path, commit)
    accepted_changes = check_identity(out_dir, identity, args.overwrite, args.resume)
    plan = plan_seeds(out_dir, seeds, with_filter_off=args.with_filter_off)
    print(f"wajepa score: split {split} ({protocol}), seeds {seeds}; to sample: {plan.need_trajectories}, "
          f"to score: {plan.need_scoring}" + (f", filter-off: {plan.need_scoring_filter_off}" if args.with_filter_off else ""))

    if args.trajectories_only:
        if plan.need_trajectories:
            compute_trajectories_with_devkit(cfg, protocol, out_dir, plan.need_trajectories, args)
        print(f"wajepa score: submission pickles in {out_dir}/seed_<k>/{SUBMISSION_FILE}")
        return 0

    needs_scoring = bool(plan.need_scoring or plan.need_scoring_filter_off)

    def check_cache() -> None:
        """The cache exists, and holds the split's tokens once the trajectory pass has listed them."""
        if needs_scoring:
            record = out_dir / SPLIT_TOKENS_FILE
            _check_metric_cache(metric_cache_path, split, json.loads(record.read_text())["stage_one"] if record.is_file() else None)

    check_cache()  # before any sampling: a missing cache fails fast
    variant = detect_epdms_variant(root) if args.epdms_variant == "auto" else args.epdms_variant
    if protocol == "v1":
        variant = None  # v1 PDMS has neither EPDMS variant nor a human-penalty filter
    human_filter = bool(OmegaConf.select(cfg, "scorer.config.human_penalty_filter", default=None))
    module = NAVSIM_MAIN_MODULES[protocol]

    def seed_metadata(seed: int, filter_off: bool) -> Dict[str, Any]:
        """The sidecar of one seed's CSV (filter-off runs score with human_penalty_filter=false)."""
        return {
            "split": split,
            "epdms_variant": variant,
            "seed": seed,
            "navsim_commit": commit,
            "protocol": protocol,
            "navsim_main": module,
            "metric_cache_path": metric_cache_path,
            "submission": str(seed_dir(out_dir, seed) / SUBMISSION_FILE),
            "human_penalty_filter": None if protocol == "v1" else (False if filter_off else human_filter),
            "checkpoint": identity["checkpoint"],
            "split_tokens": split_token_count(out_dir),
            "accepted_changes": accepted_changes,
        }

    def score_seed(seed: int, output_dir: Path, filter_off: bool) -> Path:
        submission = seed_dir(out_dir, seed) / SUBMISSION_FILE
        failures_file = out_dir / FAILURES_FILE
        failed = sorted(json.loads(failures_file.read_text())) if failures_file.is_file() else []
        navsim_overrides = list(overrides)
        if failed:
            if protocol == "two-stage":
                raise ScoringError(f"{len(failed)} token(s) failed to load ({failures_file}); NAVSIM's two-stage scorer "
                                   "cannot score a split with missing stage-one tokens: repair the inputs or drop the "
                                   "tokens from the split, then delete the seed folders and rerun")
            navsim_overrides = without_failed_tokens_overrides(cfg, overrides, out_dir, failed)
        run_navsim_main(module, scoring_overrides(navsim_overrides, submission, output_dir, filter_off),
                        output_dir / "navsim_score.log", echo=not args.quiet_navsim)
        csv = find_seed_csv(output_dir)
        if csv is None:
            raise ScoringError(f"seed {seed}: NAVSIM finished but wrote no CSV in {output_dir}")
        if failed:
            added = append_failed_rows(csv, failed)
            logger.warning("seed %d: %d token(s) that failed to load are recorded as valid=False in %s", seed, added, csv)
        write_seed_metadata(csv, seed_metadata(seed, filter_off))
        return csv

    def compute_trajectories(todo: List[int]) -> None:
        compute_trajectories_with_devkit(cfg, protocol, out_dir, todo, args)
        check_cache()  # the split's tokens are listed now: a cache of another split is named before NAVSIM runs

    main_csvs, off_csvs = execute_plan(out_dir, plan, compute_trajectories, score_seed)
    check_scored_tokens(out_dir, list(main_csvs) + list(off_csvs), args.allow_missing_tokens)
    # A run interrupted between NAVSIM's CSV and our sidecar leaves a CSV without metadata.
    for filter_off, csvs in ((False, main_csvs), (True, off_csvs)):
        for seed, csv in zip(plan.seeds, csvs):
            if not Path(sidecar_path(str(csv))).is_file():
                write_seed_metadata(csv, seed_metadata(seed, filter_off))
    markdown = write_summary(out_dir, main_csvs, off_csvs)
    print(markdown)
    print(f"wajepa score: per-seed CSVs in {out_dir}/seed_<k>/, summary in {out_dir}/{SUMMARY_STEM}.md and .json")
    return 0
