"""A tiny hand-written OpenScene-format tree for the data tests (not the synthetic world).

Layout: ``<root>/navsim_logs/<split>/<log>.pkl`` and
``<root>/sensor_blobs/<split>/<log>/CAM_*/<token>.jpg`` with every key NAVSIM reads. Each image is a
flat colour that encodes its camera (red) and frame (green), so tests can check view and frame order.
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List

import numpy as np
from PIL import Image

CAMERA_KEYS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
FRAME_STEP_US = 500_000


def camera_colour(camera_key: str, frame_index: int) -> tuple:
    """(R, G, B) of a frame's image: red by camera, green by frame."""
    return (20 + 28 * CAMERA_KEYS.index(camera_key), 10 + 12 * frame_index, 128)


def yaw_quaternion(yaw: float) -> List[float]:
    """(w, x, y, z) of a rotation by ``yaw`` about z."""
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


@dataclass
class FixtureLog:
    name: str
    tokens: List[str]
    global_poses: np.ndarray  # (N, 3) x, y, yaw as written
    driving_commands: np.ndarray  # (N, 4) one-hot
    frames: List[dict] = field(repr=False, default_factory=list)


def _global_poses(num_frames: int, log_index: int) -> np.ndarray:
    # A left curve whose heading crosses +pi, so heading wrap-around is exercised.
    poses = np.zeros((num_frames, 3))
    x, y, yaw = 100.0 + 50.0 * log_index, -20.0, 2.8
    for i in range(num_frames):
        poses[i] = (x, y, math.atan2(math.sin(yaw), math.cos(yaw)))
        speed = 4.0 + 0.3 * i
        x += speed * 0.5 * math.cos(yaw)
        y += speed * 0.5 * math.sin(yaw)
        yaw += 0.09
    return poses


def write_openscene_tree(
    root: Path,
    split: str = "mini",
    num_frames: Dict[str, int] = None,
    image_size=(36, 64),
    no_route_frame: Dict[str, int] = None,
) -> Dict[str, FixtureLog]:
    """Write the logs (default ``log_a``: 16 frames, ``log_b``: 14) and their JPEGs; return what was written.

    ``no_route_frame[log]`` gives a frame index whose ``roadblock_ids`` is empty.
    """
    num_frames = num_frames if num_frames is not None else {"log_a": 16, "log_b": 14}
    no_route_frame = no_route_frame or {}
    logs_dir = Path(root) / "navsim_logs" / split
    blobs_dir = Path(root) / "sensor_blobs" / split
    logs_dir.mkdir(parents=True, exist_ok=True)
    height, width = image_size
    written: Dict[str, FixtureLog] = {}
    for log_index, (log_name, count) in enumerate(sorted(num_frames.items())):
        poses = _global_poses(count, log_index)
        tokens = [f"{log_index:02x}{i:014x}" for i in range(count)]
        commands = np.zeros((count, 4), dtype=np.int64)
        commands[np.arange(count), np.arange(count) % 4] = 1
        frames = []
        for i, token in enumerate(tokens):
            cams = {}
            for camera_key in CAMERA_KEYS:
                relative = f"{log_name}/{camera_key}/{token}.jpg"
                image_path = blobs_dir / relative
                image_path.parent.mkdir(parents=True, exist_ok=True)
                Image.new("RGB", (width, height), camera_colour(camera_key, i)).save(image_path, quality=95)
                cams[camera_key] = {
                    "data_path": relative,
                    "sensor2lidar_rotation": np.eye(3),
                    "sensor2lidar_translation": np.zeros(3),
                    "cam_intrinsic": np.array([[50.0, 0, width / 2], [0, 50.0, height / 2], [0, 0, 1]]),
                    "distortion": np.zeros(5),
                }
            x, y, yaw = poses[i]
            ego2global = np.eye(4)
            ego2global[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
            ego2global[:3, 3] = (x, y, 0.0)
            num_boxes = 1 + i % 3
            frames.append({
                "token": token,
                "frame_idx": i,
                "timestamp": 1_600_000_000_000_000 + i * FRAME_STEP_US,
                "log_name": log_name,
                "log_token": f"logtoken{log_index}",
                "scene_name": f"{log_name}-scene",
                "scene_token": f"scene{log_index:011x}",
                "map_location": "us-pa-pittsburgh-hazelwood",
                "roadblock_ids": [] if no_route_frame.get(log_name) == i else ["1001", "1002"],
                "vehicle_name": "fixture-car",
                "can_bus": np.zeros(18),
                "lidar_path": f"{log_name}/MergedPointCloud/{token}.pcd",
                "lidar2ego_translation": np.array([1.5, 0.0, 1.8]),
                "lidar2ego_rotation": np.array([1.0, 0.0, 0.0, 0.0]),
                "ego2global_translation": np.array([x, y, 0.0]),
                "ego2global_rotation": np.array(yaw_quaternion(yaw)),
                "ego2global": ego2global,
                "lidar2ego": np.eye(4),
                "lidar2global": ego2global,
                "ego_dynamic_state": np.array([4.0 + 0.3 * i, 0.1, 0.6, -0.05]),
                "traffic_lights": [(2001, False)],
                "driving_command": commands[i],
                "cams": cams,
                "sample_prev": tokens[i - 1] if i > 0 else None,
                "sample_next": tokens[i + 1] if i + 1 < count else None,
                "anns": {
                    "gt_boxes": np.tile(np.array([[5.0, 1.0, 0.0, 4.5, 1.9, 1.6, 0.1]]), (num_boxes, 1)),
                    "gt_names": np.array(["vehicle"] * num_boxes),
                    "gt_velocity_3d": np.zeros((num_boxes, 3)),
                    "instance_tokens": [f"inst{k}" for k in range(num_boxes)],
                    "track_tokens": [f"track{k}" for k in range(num_boxes)],
                },
            })
        write_log(logs_dir / f"{log_name}.pkl", frames)
        written[log_name] = FixtureLog(log_name, tokens, poses, commands, frames)
    return written


def write_log(path: Path, frames: List[dict]) -> None:
    """Pickle a frame list, written to a temporary name then renamed."""
    temporary = path.with_name(path.name + ".tmp")
    with open(temporary, "wb") as file:
        pickle.dump(frames, file)
    temporary.replace(path)
