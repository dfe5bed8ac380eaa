"""Reading OpenScene logs into NAVSIM scenes, the way NAVSIM's ``SceneLoader`` does.

On-disk layout (NAVSIM / OpenScene v1.1)::

    <data_root>/navsim_logs/<split>/<log_name>.pkl        a list of frame dicts, in time order, 2 Hz
    <data_root>/sensor_blobs/<split>/<log_name>/CAM_F0/<token>.jpg ...  (cams[*]["data_path"] is
                                                           relative to sensor_blobs/<split>/)

``OpenSceneLogs`` applies NAVSIM's windowing (``SceneFilter``: windows ``frames[i:i+nh+nf]`` every
``frame_interval`` frames; dropped when short, when ``has_route`` and the current frame has no
roadblock ids, or when not in ``tokens``; keyed by the current frame's token) and NAVSIM's own
constructors, real or stand-in (``AgentInput.from_scene_dict_list``: float32 poses local to the
current frame; ``Scene.from_scene_dict_list``: global float64 poses, ``get_future_trajectory``
float64). Maps: the stand-ins never build one (``map_api=None``). With the real devkit the map is
built when ``build_map_api`` is True, or (default ``None``) when ``NUPLAN_MAPS_ROOT`` names an
existing folder; otherwise the real ``Scene`` is built with ``map_api=None`` (see
``scene_from_scene_dict_list``), so map-reading target builders cannot run.

Differences from NAVSIM, all in the direction of clearer errors: logs are the ``*.pkl`` files of
the folder in sorted order (NAVSIM opens every entry in ``iterdir()`` order), and every key and
image file a constructor will read is checked first, so that bad input is an error naming the
file, the frame token and the key. The log-level readers (``list_log_files``, ``load_log``,
``require_frame_key``, ``frame_camera_entry``) are shared with Stage 1's clip index
(``data/clips.py``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

from ..fileio import DATA_CLASSES, UnsafePickleError, load_pickle
from . import (
    CAMERA_FIELD_NAMES,
    HAVE_NAVSIM,
    MODEL_CAMERA_ORDER,
    AgentInput,
    Scene,
    SceneFilter,
    SensorConfig,
    scene_from_scene_dict_list,
)

__all__ = [
    "OpenSceneError",
    "OPENSCENE_CAMERA_KEYS",
    "default_sensor_config",
    "list_log_files",
    "load_log",
    "split_windows",
    "OpenSceneLogs",
    "frame_token",
    "require_frame_key",
    "frame_camera_entry",
]

PathLike = Union[str, Path]
FrameDict = Dict[str, Any]

# Keys of a frame's "cams" dict; NAVSIM lowercases them and needs all eight.
OPENSCENE_CAMERA_KEYS: Tuple[str, ...] = tuple(name.upper() for name in CAMERA_FIELD_NAMES)
CAMERA_ENTRY_KEYS: Tuple[str, ...] = (
    "data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic", "distortion",
)
# What NAVSIM reads.
AGENT_INPUT_KEYS: Tuple[str, ...] = (
    "ego2global_translation", "ego2global_rotation", "ego_dynamic_state", "driving_command", "cams", "lidar_path",
)
SCENE_FRAME_KEYS: Tuple[str, ...] = AGENT_INPUT_KEYS + ("token", "timestamp", "roadblock_ids", "traffic_lights", "anns")
SCENE_CURRENT_FRAME_KEYS: Tuple[str, ...] = ("log_name", "scene_token", "map_location", "token")
ANNOTATION_KEYS: Tuple[str, ...] = ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens")


class OpenSceneError(ValueError):
    """An OpenScene log is unreadable or lacks a key NAVSIM reads."""


def default_sensor_config(camera_names: Sequence[str] = MODEL_CAMERA_ORDER) -> SensorConfig:
    """The model's cameras at every frame, nothing else (no lidar)."""
    config = SensorConfig.build_no_sensors()
    for name in camera_names:
        if not hasattr(config, name):
            raise ValueError(f"unknown camera {name!r}; NAVSIM cameras are {list(CAMERA_FIELD_NAMES)}")
        setattr(config, name, True)
    return config


def list_log_files(logs_path: PathLike) -> List[Path]:
    """``*.pkl`` files of a ``navsim_logs/<split>`` folder (sorted), or a single log file."""
    logs_path = Path(logs_path)
    if logs_path.is_file():
        return [logs_path]
    if not logs_path.is_dir():
        raise FileNotFoundError(f"OpenScene log folder or file not found: {logs_path}")
    files = sorted(path for path in logs_path.iterdir() if path.suffix == ".pkl" and path.is_file())
    if not files:
        raise FileNotFoundError(f"no OpenScene log (*.pkl) in {logs_path}")
    return files


def load_log(log_path: PathLike) -> List[FrameDict]:
    """One log pickle -> its list of frame dicts (checked to be a list of dicts).

    Read with the restricted unpickler: a log that names anything but containers, scalars and
    numpy data is refused (``UnsafePickleError``, naming the file and the class) unexecuted."""
    log_path = Path(log_path)
    try:
        frames = load_pickle(log_path, DATA_CLASSES)
    except FileNotFoundError:
        raise FileNotFoundError(f"OpenScene log not found: {log_path}") from None
    except UnsafePickleError:
        raise
    except Exception as error:  # any unpickling failure: truncated file, wrong format, missing class
        raise OpenSceneError(f"cannot read OpenScene log {log_path}: {type(error).__name__}: {error}") from error
    if not isinstance(frames, list) or not all(isinstance(frame, dict) for frame in frames):
        raise OpenSceneError(f"OpenScene log {log_path} must hold a list of frame dicts, got {type(frames).__name__}")
    return frames


def frame_token(frame: FrameDict) -> str:
    return str(frame.get("token", "<no token>"))


def require_frame_key(frame: FrameDict, key: str, log_path: Path, frame_index: int) -> Any:
    if key not in frame:
        raise OpenSceneError(
            f"OpenScene log {log_path}: frame {frame_index} (token {frame_token(frame)}) has no key {key!r}"
        )
    return frame[key]


def split_windows(frames: List[Any], num_frames: int, frame_interval: int) -> List[Tuple[int, List[Any]]]:
    """NAVSIM's split: (start, frames[start:start+num_frames]) for start = 0, interval, ...; short ones kept."""
    return [(start, frames[start:start + num_frames]) for start in range(0, len(frames), frame_interval)]


def frame_camera_entry(frame: FrameDict, camera_name: str, log_path: Path, frame_index: int) -> Dict[str, Any]:
    cams = require_frame_key(frame, "cams", log_path, frame_index)
    for key, entry in cams.items():
        if key.lower() == camera_name:
            return entry
    raise OpenSceneError(
        f"OpenScene log {log_path}: frame {frame_index} (token {frame_token(frame)}) has no key "
        f"'cams'/{camera_name.upper()!r}"
    )


class OpenSceneLogs:
    """NAVSIM-style scenes of OpenScene logs: tokens, ``AgentInput`` and ``Scene`` per token.

    Args:
        logs_path: ``navsim_logs/<split>`` folder or one ``<log>.pkl``.
        sensor_blobs_path: ``sensor_blobs/<split>`` (the root of ``cams[*]["data_path"]``).
        scene_filter: windowing (``devkit.SceneFilter``); default ``SceneFilter()`` (nh=4, nf=10,
            non-overlapping, has_route).
        sensor_config: sensors to load; default the 4 model cameras at every frame, no lidar.
        build_map_api: real devkit only; None = build when ``NUPLAN_MAPS_ROOT`` is an existing folder.
    """

    def __init__(
        self,
        logs_path: PathLike,
        sensor_blobs_path: PathLike,
        scene_filter: Optional[SceneFilter] = None,
        sensor_config: Optional[SensorConfig] = None,
        build_map_api: Optional[bool] = None,
    ):
        self.sensor_blobs_path = Path(sensor_blobs_path)
        self.scene_filter = scene_filter if scene_filter is not None else SceneFilter()
        self.sensor_config = sensor_config if sensor_config is not None else default_sensor_config()
        if build_map_api is None:
            maps_root = os.environ.get("NUPLAN_MAPS_ROOT")
            build_map_api = HAVE_NAVSIM and bool(maps_root) and Path(maps_root).is_dir()
        self.build_map_api = bool(build_map_api)
        self._windows: Dict[str, Tuple[Path, int, List[FrameDict]]] = {}  # token -> (log, start, frames)
        self._load(list_log_files(logs_path))

    @classmethod
    def from_data_root(cls, data_root: PathLike, split: str, **kwargs: Any) -> OpenSceneLogs:
        """``<data_root>/navsim_logs/<split>`` with ``<data_root>/sensor_blobs/<split>``."""
        data_root = Path(data_root)
        return cls(data_root / "navsim_logs" / split, data_root / "sensor_blobs" / split, **kwargs)

    def _load(self, log_files: List[Path]) -> None:
        scene_filter = self.scene_filter
        history = scene_filter.num_history_frames
        log_names = set(scene_filter.log_names) if scene_filter.log_names is not None else None
        tokens = set(scene_filter.tokens) if scene_filter.tokens is not None else None
        for log_path in log_files:
            if log_names is not None and log_path.stem not in log_names:
                continue
            frames = load_log(log_path)
            for start, window in split_windows(frames, scene_filter.num_frames, scene_filter.frame_interval):
                if len(window) < scene_filter.num_frames:
                    continue
                current = window[history - 1]
                current_index = start + history - 1
                if scene_filter.has_route and len(require_frame_key(current, "roadblock_ids", log_path, current_index)) == 0:
                    continue
                token = require_frame_key(current, "token", log_path, current_index)
                if tokens is not None and token not in tokens:
                    continue
                self._windows[token] = (log_path, start, window)
                if scene_filter.max_scenes is not None and len(self._windows) >= scene_filter.max_scenes:
                    return

    @property
    def tokens(self) -> List[str]:
        return list(self._windows.keys())

    def __len__(self) -> int:
        return len(self._windows)

    def __getitem__(self, index: int) -> str:
        return self.tokens[index]

    def get_tokens_list_per_log(self) -> Dict[str, List[str]]:
        per_log: Dict[str, List[str]] = {}
        for token, (log_path, _, _) in self._windows.items():
            per_log.setdefault(log_path.stem, []).append(token)
        return per_log

    def scene_frame_dicts(self, token: str) -> List[FrameDict]:
        """The raw frame dicts of one scene window (history + future)."""
        return self._entry(token)[2]

    def _entry(self, token: str) -> Tuple[Path, int, List[FrameDict]]:
        if token not in self._windows:
            raise KeyError(f"unknown scene token {token!r} ({len(self._windows)} scenes loaded)")
        return self._windows[token]

    def _check_frames(self, token: str, num_frames: int, keys: Sequence[str]) -> None:
        """Every key and sensor file the NAVSIM constructors will read, for the first ``num_frames`` frames."""
        log_path, start, window = self._entry(token)
        for offset in range(num_frames):
            frame, frame_index = window[offset], start + offset
            for key in keys:
                require_frame_key(frame, key, log_path, frame_index)
            if "anns" in keys:
                anns = frame["anns"]
                for key in ANNOTATION_KEYS:
                    if key not in anns:
                        raise OpenSceneError(
                            f"OpenScene log {log_path}: frame {frame_index} (token {frame_token(frame)}) has no key 'anns'/{key!r}"
                        )
            cams = frame["cams"]
            camera_keys = {key.lower(): key for key in cams}
            for name in CAMERA_FIELD_NAMES:
                if name not in camera_keys:  # NAVSIM's Cameras.from_camera_dict needs all eight
                    raise OpenSceneError(
                        f"OpenScene log {log_path}: frame {frame_index} (token {frame_token(frame)}) has no key 'cams'/{name.upper()!r}"
                    )
            for sensor in self.sensor_config.get_sensors_at_iteration(offset):
                if sensor == "lidar_pc":
                    if frame["lidar_path"] is None or not (self.sensor_blobs_path / frame["lidar_path"]).is_file():
                        raise FileNotFoundError(
                            f"lidar file {self.sensor_blobs_path / str(frame['lidar_path'])} of frame {frame_index} "
                            f"(token {frame_token(frame)}) in {log_path} not found"
                        )
                    continue
                entry = cams[camera_keys[sensor]]
                for key in CAMERA_ENTRY_KEYS:
                    if key not in entry:
                        raise OpenSceneError(
                            f"OpenScene log {log_path}: frame {frame_index} (token {frame_token(frame)}) has no key "
                            f"'cams'/{camera_keys[sensor]!r}/{key!r}"
                        )
                image_path = self.sensor_blobs_path / entry["data_path"]
                if not image_path.is_file():
                    raise FileNotFoundError(
                        f"camera image {image_path} ({sensor}, frame {frame_index}, token {frame_token(frame)}) "
                        f"of log {log_path} not found"
                    )

    def _camera_images(self, token: str, num_frames: int) -> List[Tuple[str, int, Path]]:
        """(camera, frame index, image path) of every image the constructors read in the first
        ``num_frames`` frames (checked by ``_check_frames`` to exist)."""
        log_path, start, window = self._entry(token)
        images = []
        for offset in range(num_frames):
            cams = window[offset]["cams"]
            camera_keys = {key.lower(): key for key in cams}
            for sensor in self.sensor_config.get_sensors_at_iteration(offset):
                if sensor != "lidar_pc":
                    images.append((sensor, start + offset, self.sensor_blobs_path / cams[camera_keys[sensor]]["data_path"]))
        return images

    def _constructed(self, token: str, num_frames: int, construct: Callable[[], Any]) -> Any:
        """``construct()``; when it fails to decode an image (NAVSIM's ``Image.open`` raises an
        ``OSError`` such as "image file is truncated", which names no file), the error names the
        first image of the window that does not decode."""
        try:
            return construct()
        except FileNotFoundError:
            raise
        except OSError as error:
            from PIL import Image

            for sensor, frame_index, path in self._camera_images(token, num_frames):
                try:
                    with Image.open(path) as image:
                        image.load()
                except OSError:
                    raise OSError(f"camera {sensor} image {path} (frame {frame_index}) is corrupt or truncated: "
                                  f"{error}") from error
            raise

    def get_agent_input_from_token(self, token: str) -> AgentInput:
        """``AgentInput.from_scene_dict_list`` of the window: nh frames, float32 local poses."""
        history = self.scene_filter.num_history_frames
        self._check_frames(token, history, AGENT_INPUT_KEYS)
        return self._constructed(token, history, lambda: AgentInput.from_scene_dict_list(
            self.scene_frame_dicts(token),
            self.sensor_blobs_path,
            num_history_frames=history,
            sensor_config=self.sensor_config,
        ))

    def get_scene_from_token(self, token: str) -> Scene:
        """``Scene.from_scene_dict_list`` of the window (history + future frames, global poses)."""
        log_path, start, window = self._entry(token)
        current_index = self.scene_filter.num_history_frames - 1
        for key in SCENE_CURRENT_FRAME_KEYS:
            require_frame_key(window[current_index], key, log_path, start + current_index)
        self._check_frames(token, len(window), SCENE_FRAME_KEYS)
        for offset, frame in enumerate(window):
            if frame["lidar_path"] is None:  # NAVSIM's Scene does Path(lidar_path) without a None guard
                raise OpenSceneError(
                    f"OpenScene log {log_path}: frame {start + offset} (token {frame_token(frame)}): key 'lidar_path' "
                    "is None; a Scene needs a lidar_path string"
                )
        return self._constructed(token, len(window), lambda: scene_from_scene_dict_list(
            window,
            self.sensor_blobs_path,
            num_history_frames=self.scene_filter.num_history_frames,
            num_future_frames=self.scene_filter.num_future_frames,
            sensor_config=self.sensor_config,
            build_map_api=self.build_map_api,
        ))
