"""NAVSIM submission pickles, in the format of NAVSIM's ``run_create_submission_pickle.py``."""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ..devkit import Trajectory
from ..fileio import SUBMISSION_CLASSES, atomic_write_bytes, load_pickle
from .errors import ScoringError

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
            # unpickling skips Trajectory.__post_init__, which checks this at construction
            num_poses = getattr(getattr(trajectory, "trajectory_sampling", None), "num_poses", None)
            if num_poses is not None and int(num_poses) != np.shape(poses)[0]:
                raise ScoringError(f"{source}: {key!r} entry {token!r} has {np.shape(poses)[0]} poses but its "
                                   f"trajectory_sampling says num_poses={num_poses}; the Trajectory contradicts itself")
    both = sorted(set(submission["first_stage_predictions"][0]) & set(submission["second_stage_predictions"][0]))
    if both:
        raise ScoringError(f"{source}: token(s) {both[:3]} are in both 'first_stage_predictions' and "
                           "'second_stage_predictions'; a scene is of one stage (the merged submission would keep one)")


def write_submission(path: Path, submission: Dict[str, Any]) -> None:
    validate_submission(submission, str(path))
    atomic_write_bytes(Path(path), pickle.dumps(submission, protocol=pickle.HIGHEST_PROTOCOL))


def read_submission(path: Path) -> Dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ScoringError(f"{path}: no such submission pickle")
    # our own file: containers, numpy and the devkit's Trajectory / TrajectorySampling, nothing else
    submission = load_pickle(path, SUBMISSION_CLASSES)
    validate_submission(submission, str(path))
    return submission


def submission_trajectories(submission: Dict[str, Any]) -> Dict[str, Trajectory]:
    """All ``{token: Trajectory}`` of a submission, stage one and stage two merged (original
    tokens are 16 hex characters, synthetic ones 17, so they never collide)."""
    merged: Dict[str, Trajectory] = dict(submission["first_stage_predictions"][0])
    merged.update(submission["second_stage_predictions"][0])
    return merged
