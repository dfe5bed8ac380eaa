"""Stage-1 video clips: fixed-length H history + K future frame windows of any camera subset of
OpenScene logs, decoded by the fast JPEG path of ``cameras.py`` into uint8 ``[C, H+K, 3, h, w]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import torch

from ..devkit.scene_loading import (
    OpenSceneError,
    frame_camera_entry,
    frame_token,
    list_log_files,
    load_log,
    require_frame_key,
)
from .cameras import CAMERA_ORDER, DEFAULT_IMAGE_SIZE, CameraImageError, load_camera_image

__all__ = ["ClipWindow", "ClipIndex", "ClipDataset"]

PathLike = Union[str, Path]
FrameDict = Dict[str, Any]


@dataclass(frozen=True)
class ClipWindow:
    """One clip: ``image_paths[camera][frame]`` are absolute file paths, ``tokens[frame]`` frame tokens."""

    log_name: str
    start: int  # index of the clip's first frame in its log
    tokens: Tuple[str, ...]
    image_paths: Tuple[Tuple[str, ...], ...]


class ClipIndex:
    """Valid fixed-length multi-camera windows of every log of a split.

    A window of ``num_history_frames + num_future_frames`` consecutive frames (starting every
    ``window_stride`` frames) is valid when each timestamp step is in (0, ``max_frame_gap_s``] (2 Hz
    logs step 0.5 s; a larger step is a recording gap) and, with ``skip_missing_images``, every image
    of the chosen cameras exists on disk (navtrain's sensor download lacks many future frames).
    Skipped windows are counted in ``skipped``. A log that cannot be read, or a frame without
    ``token``, ``timestamp`` or the camera's ``data_path``, is an error naming file, token and key.

    Logs are the ``*.pkl`` files of ``logs_path`` in sorted file-name order (``list_log_files``);
    a log's name is its file name without ``.pkl``. ``log_names`` (None = all) keeps only the logs
    so named, before any of them is read or an image checked; names without a file are ignored,
    as in NAVSIM's ``SceneFilter.log_names``.
    """

    def __init__(
        self,
        logs_path: PathLike,
        sensor_blobs_path: PathLike,
        num_history_frames: int = 4,
        num_future_frames: int = 8,
        camera_names: Sequence[str] = CAMERA_ORDER,
        window_stride: int = 1,
        max_frame_gap_s: float = 0.75,
        skip_missing_images: bool = True,
        log_names: Optional[Sequence[str]] = None,
    ):
        if num_history_frames < 1 or num_future_frames < 0 or window_stride < 1:
            raise ValueError(
                "ClipIndex needs num_history_frames >= 1, num_future_frames >= 0, window_stride >= 1; got "
                f"{num_history_frames}, {num_future_frames}, {window_stride}"
            )
        if not camera_names:
            raise ValueError("ClipIndex needs at least one camera")
        if isinstance(log_names, str):
            raise TypeError(f"ClipIndex log_names must be a sequence of log names, not the string {log_names!r}")
        wanted = set(log_names) if log_names is not None else None
        self.sensor_blobs_path = Path(sensor_blobs_path)
        self.num_history_frames = int(num_history_frames)
        self.num_future_frames = int(num_future_frames)
        self.camera_names = tuple(name.lower() for name in camera_names)
        self.window_stride = int(window_stride)
        self.max_frame_gap_us = int(round(max_frame_gap_s * 1e6))
        self.skip_missing_images = bool(skip_missing_images)
        self.windows: List[ClipWindow] = []
        self.windows_per_log: Dict[str, List[int]] = {}  # log name -> start frame indices of its valid windows
        self.skipped: Dict[str, int] = {"frame_gap": 0, "missing_image": 0}
        for log_path in list_log_files(logs_path):
            if wanted is None or log_path.stem in wanted:
                self._index_log(log_path)

    @classmethod
    def from_data_root(cls, data_root: PathLike, split: str, **kwargs: Any) -> ClipIndex:
        data_root = Path(data_root)
        return cls(data_root / "navsim_logs" / split, data_root / "sensor_blobs" / split, **kwargs)

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    def _index_log(self, log_path: Path) -> None:
        frames = load_log(log_path)
        tokens = [str(require_frame_key(frame, "token", log_path, i)) for i, frame in enumerate(frames)]
        timestamps = [int(require_frame_key(frame, "timestamp", log_path, i)) for i, frame in enumerate(frames)]
        paths = [
            tuple(
                str(self.sensor_blobs_path / self._data_path(frame, name, log_path, i)) for name in self.camera_names
            )
            for i, frame in enumerate(frames)
        ]
        present = [all(Path(p).is_file() for p in frame_paths) for frame_paths in paths] if self.skip_missing_images else None
        starts = self.windows_per_log.setdefault(log_path.stem, [])
        for start in range(0, len(frames) - self.num_frames + 1, self.window_stride):
            stop = start + self.num_frames
            steps = [timestamps[i + 1] - timestamps[i] for i in range(start, stop - 1)]
            if any(step <= 0 or step > self.max_frame_gap_us for step in steps):
                self.skipped["frame_gap"] += 1
                continue
            if present is not None and not all(present[start:stop]):
                self.skipped["missing_image"] += 1
                continue
            starts.append(start)
            self.windows.append(
                ClipWindow(
                    log_name=log_path.stem,
                    start=start,
                    tokens=tuple(tokens[start:stop]),
                    image_paths=tuple(
                        tuple(paths[i][view] for i in range(start, stop)) for view in range(len(self.camera_names))
                    ),
                )
            )

    @staticmethod
    def _data_path(frame: FrameDict, camera_name: str, log_path: Path, frame_index: int) -> str:
        entry = frame_camera_entry(frame, camera_name, log_path, frame_index)
        if "data_path" not in entry:
            raise OpenSceneError(
                f"OpenScene log {log_path}: frame {frame_index} (token {frame_token(frame)}) has no key "
                f"'cams'/{camera_name.upper()!r}/'data_path'"
            )
        return entry["data_path"]

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, index: int) -> ClipWindow:
        return self.windows[index]


class ClipDataset(torch.utils.data.Dataset):
    """uint8 clips ``[C, H+K, 3, h, w]`` (cameras in the index's order, frames oldest first)."""

    def __init__(self, index: ClipIndex, image_size: Sequence[int] = DEFAULT_IMAGE_SIZE):
        self.index = index
        self.image_size = (int(image_size[0]), int(image_size[1]))

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, item: int) -> torch.Tensor:
        window = self.index[item]
        height, width = self.image_size
        clip = torch.empty((len(window.image_paths), len(window.tokens), 3, height, width), dtype=torch.uint8)
        for view, camera_paths in enumerate(window.image_paths):
            for frame, path in enumerate(camera_paths):
                where = (
                    f"{self.index.camera_names[view]}, frame token {window.tokens[frame]}, "
                    f"log {window.log_name}"
                )
                try:
                    clip[view, frame] = load_camera_image(path, self.image_size)
                except FileNotFoundError:
                    raise FileNotFoundError(f"camera image {path} not found ({where})") from None
                except CameraImageError as error:
                    raise CameraImageError(f"{error} ({where})") from error
        return clip
