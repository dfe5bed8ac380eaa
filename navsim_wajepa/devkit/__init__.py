"""The one boundary to the NAVSIM and nuPlan devkits.

This package's ``__init__`` is the only module that imports ``navsim`` or ``nuplan`` (a test
scans the package to keep it so). When both devkits import, the real classes are re-exported from
their module paths at NAVSIM commit 359c7f7 (v2) or branch ``v1.1`` / nuplan-devkit v1.2:

- ``navsim.agents.abstract_agent``: ``AbstractAgent``
- ``navsim.planning.training.abstract_feature_target_builder``: ``AbstractFeatureBuilder``,
  ``AbstractTargetBuilder``
- ``navsim.common.dataclasses``: ``AgentInput``, ``EgoStatus``, ``Camera``, ``Cameras``, ``Lidar``,
  ``Annotations``, ``Frame``, ``Scene``, ``SceneMetadata``, ``SceneFilter``, ``SensorConfig``,
  ``Trajectory``, ``NAVSIM_INTERVAL_LENGTH``
- ``nuplan.planning.simulation.trajectory.trajectory_sampling``: ``TrajectorySampling``

Otherwise the same names come from ``devkit.standins`` (imported only then). ``HAVE_NAVSIM``
says which set is in use and ``NAVSIM_VERSION`` which devkit ("1.1.0", "2.x", or None for the
stand-ins). Setting ``NAVSIM_WAJEPA_FORCE_STANDINS=1`` selects the stand-ins even where the
devkit is installed (used to test the agent both ways in one environment). ``DEVKIT_STATUS`` says
in one line which set was chosen and why (NAVSIM's version and path, or the reason for the
stand-ins, with the ``ImportError`` of a half-installed devkit); it is logged at import (a warning
for a half-installed devkit) and printed by ``wajepa --version`` and ``wajepa doctor``.

Beside them live our equivalents of the two NAVSIM pieces the package needs without the devkit:
``devkit.scene_loading`` (reading OpenScene logs into scenes, as NAVSIM's ``SceneLoader``) and
``devkit.training`` (NAVSIM's Lightning module, feature cache and ``run_training`` loop). Both use
whichever classes this module exports.
"""

from __future__ import annotations

import importlib.util
import logging
import os
from pathlib import Path
from typing import Any, Dict, List, Optional

from .constants import CAMERA_FIELD_NAMES, MODEL_CAMERA_ORDER

__all__ = [
    "HAVE_NAVSIM",
    "DEVKIT_STATUS",
    "DEVKIT_HALF_INSTALLED",
    "KNOWN_FIXES",
    "known_fix",
    "package_path",
    "navsim_agent_config_dir",
    "NAVSIM_VERSION",
    "agent_init_takes_trajectory_sampling",
    "NAVSIM_INTERVAL_LENGTH",
    "AbstractAgent",
    "AbstractFeatureBuilder",
    "AbstractTargetBuilder",
    "AgentInput",
    "EgoStatus",
    "Camera",
    "Cameras",
    "Lidar",
    "Annotations",
    "Frame",
    "Scene",
    "SceneMetadata",
    "SceneFilter",
    "SensorConfig",
    "Trajectory",
    "TrajectorySampling",
    "CAMERA_FIELD_NAMES",
    "MODEL_CAMERA_ORDER",
    "scene_from_scene_dict_list",
    "SceneLoader",
]

_FORCE_STANDINS = os.environ.get("NAVSIM_WAJEPA_FORCE_STANDINS", "0").lower() in ("1", "true", "yes")

logger = logging.getLogger(__name__)

HAVE_NAVSIM = False
_IMPORT_ERROR: Optional[ImportError] = None
if not _FORCE_STANDINS:
    try:
        from navsim.agents.abstract_agent import AbstractAgent
        from navsim.common.dataclasses import (
            NAVSIM_INTERVAL_LENGTH,
            AgentInput,
            Annotations,
            Camera,
            Cameras,
            EgoStatus,
            Frame,
            Lidar,
            Scene,
            SceneFilter,
            SceneMetadata,
            SensorConfig,
            Trajectory,
        )
        from navsim.planning.training.abstract_feature_target_builder import (
            AbstractFeatureBuilder,
            AbstractTargetBuilder,
        )
        from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

        HAVE_NAVSIM = True
    except ImportError as error:
        # Neither devkit is on PyPI (and PyPI's unrelated "navsim" package fails these imports).
        HAVE_NAVSIM = False
        _IMPORT_ERROR = error

if not HAVE_NAVSIM:
    from .standins import (  # noqa: F811
        NAVSIM_INTERVAL_LENGTH,
        AbstractAgent,
        AbstractFeatureBuilder,
        AbstractTargetBuilder,
        AgentInput,
        Annotations,
        Camera,
        Cameras,
        EgoStatus,
        Frame,
        Lidar,
        Scene,
        SceneFilter,
        SceneMetadata,
        SensorConfig,
        Trajectory,
        TrajectorySampling,
    )


def _navsim_version() -> Optional[str]:
    """The installed NAVSIM devkit's version ("1.1.0" for v1.1, "2.x" for v2), None with the stand-ins."""
    if not HAVE_NAVSIM:
        return None
    try:
        from importlib.metadata import version

        return version("navsim")
    except Exception:  # a source checkout on PYTHONPATH without metadata: tell v1 from v2 by its API
        return "2" if agent_init_takes_trajectory_sampling() else "1.1"


def agent_init_takes_trajectory_sampling() -> bool:
    """NAVSIM v2's ``AbstractAgent.__init__(trajectory_sampling, requires_scene)``; v1.1's takes only
    ``requires_scene`` (the agent then keeps ``_trajectory_sampling`` itself)."""
    import inspect

    return "trajectory_sampling" in inspect.signature(AbstractAgent.__init__).parameters


NAVSIM_VERSION: Optional[str] = _navsim_version()


def package_path(name: str) -> Optional[str]:
    """Where ``name`` would be imported from (None when it is not installed); imports nothing."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None:
        return None
    locations = list(spec.submodule_search_locations or [])
    return locations[0] if locations else spec.origin


def navsim_agent_config_dir() -> Optional[Path]:
    """NAVSIM's own hydra configs with its ``agent/`` group (``navsim/planning/script/config/common``) when the
    devkit is installed; None otherwise."""
    if not HAVE_NAVSIM:
        return None
    root = package_path("navsim")
    folder = None if root is None else Path(root) / "planning" / "script" / "config" / "common"
    return folder if folder is not None and (folder / "agent").is_dir() else None


# Import errors of a NAVSIM environment on a newer Python than NAVSIM's pins (3.9), each with its fix: a fragment of
# the error's text, and what to do. ``_devkit_status`` and ``wajepa doctor`` add the fix to the error they print.
KNOWN_FIXES = (
    ("No module named 'pkg_resources'",
     "setuptools 81 and newer have no pkg_resources, which NAVSIM's pytorch-lightning 2.2 imports: "
     "pip install 'setuptools<81' (or a newer pytorch-lightning)"),
    ("mutable default <class 'hydra.conf.",
     "hydra-core 1.2 (NAVSIM's pin) does not import on Python 3.11 and newer: pip install 'hydra-core>=1.3'"),
)


def known_fix(error: object) -> Optional[str]:
    """The fix (``KNOWN_FIXES``) for an import error whose text is ``str(error)``; None for any other error."""
    text = str(error)
    return next((fix for fragment, fix in KNOWN_FIXES if fragment in text), None)


def _devkit_status() -> str:
    """One line: which devkit classes are in use, and why."""
    if HAVE_NAVSIM:
        return f"NAVSIM found: version {NAVSIM_VERSION} at {package_path('navsim')} (nuplan at {package_path('nuplan')})"
    if _FORCE_STANDINS:
        return "stand-ins: NAVSIM_WAJEPA_FORCE_STANDINS is set (the devkit, if installed, is not imported)"
    if package_path("navsim") is None:
        return f"stand-ins: the NAVSIM devkit is not installed ({_IMPORT_ERROR})"
    fix = known_fix(_IMPORT_ERROR)
    return (f"stand-ins: the navsim package at {package_path('navsim')} failed to import "
            f"({type(_IMPORT_ERROR).__name__}: {_IMPORT_ERROR}): "
            + (fix if fix else "a half-installed devkit (install nuplan-devkit and NAVSIM's requirements), "
                               "or PyPI's unrelated 'navsim'"))


DEVKIT_STATUS: str = _devkit_status()
DEVKIT_HALF_INSTALLED: bool = not HAVE_NAVSIM and not _FORCE_STANDINS and package_path("navsim") is not None
logger.log(logging.WARNING if DEVKIT_HALF_INSTALLED else logging.INFO, "navsim_wajepa.devkit: %s", DEVKIT_STATUS)

# NAVSIM's split loader, for scoring only; it has no stand-in (reading real splits needs NAVSIM's
# metric-cache and map modules, which its import pulls in).
SceneLoader: Any = None
if HAVE_NAVSIM:
    try:
        from navsim.common.dataloader import SceneLoader  # noqa: F811
    except ImportError:
        SceneLoader = None


def scene_from_scene_dict_list(
    scene_dict_list: List[Dict],
    sensor_blobs_path: Path,
    num_history_frames: int,
    num_future_frames: int,
    sensor_config: SensorConfig,
    build_map_api: bool = True,
) -> Scene:
    """``Scene.from_scene_dict_list``, optionally without building the nuPlan map.

    With the real devkit and ``build_map_api=False``, the real classmethod runs through a private
    subclass whose ``_build_map_api`` returns None; NAVSIM's method constructs ``Scene(...)`` by name,
    so the result is a real ``Scene`` with ``map_api=None`` and no global state is patched. Target
    builders that read ``scene.map_api`` then cannot be used. With the stand-ins the map is always None.
    """
    if not build_map_api and HAVE_NAVSIM:
        return _SceneWithoutMap.from_scene_dict_list(
            scene_dict_list, sensor_blobs_path, num_history_frames, num_future_frames, sensor_config
        )
    return Scene.from_scene_dict_list(
        scene_dict_list, sensor_blobs_path, num_history_frames, num_future_frames, sensor_config
    )


class _SceneWithoutMap(Scene):
    """Used only as the ``cls`` of ``Scene.from_scene_dict_list``; never instantiated."""

    @classmethod
    def _build_map_api(cls, map_name: str) -> Any:
        return None
