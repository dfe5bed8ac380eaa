"""Second-stage synthetic scenes (``Scene.save_to_disk`` format): for a few stage-one scenes of
a log, the ego shifted laterally / longitudinally and blended back onto its logged track,
rendered, and written as reactive synthetic scenes with the mapping NAVSIM's two-stage
scoring reads (``two_stage_for_log``)."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import numpy as np

from navsim_wajepa.fileio import write_portable_pickle
from navsim_wajepa.vehicle import (
    EGO_FRONT_OVERHANG,
    EGO_HEIGHT,
    EGO_LENGTH,
    EGO_REAR_AXLE_TO_CENTER,
    EGO_WIDTH,
)
from navsim_wajepa.world.geometry import box_clearance, wrap_angle
from navsim_wajepa.world.logs import (
    LogWorld,
    camera_entries,
    driving_command,
    frame_annotations,
    render_frame,
    route_ahead,
    stable_token,
    traffic_light_states,
)
from navsim_wajepa.world.render import WorldRenderer, lidar_rays
from navsim_wajepa.world.traffic import FRAME_INTERVAL_S, SIM_DT, STEPS_PER_FRAME, junction_events

# --------------------------------------------------------------------------------------------
# Two-stage (second-stage synthetic scenes, Scene.save_to_disk format)
# --------------------------------------------------------------------------------------------

TWO_STAGE_NUM_FUTURE = 8
TWO_STAGE_VARIANTS = ((0.0, 0.0), (0.4, -3.0), (-0.4, 3.0))  # (lateral [m], longitudinal [m]) ego offsets


def _perturbed_ego(world: LogWorld, first_step: int, last_step: int, t_join: float, lateral: float, longitudinal: float):
    """Ego states over steps [first_step, last_step] shifted by (lateral, longitudinal) up to
    ``t_join`` and blended back onto the logged track over the next 3 s. Returns xy, heading,
    ego-frame velocity (T, 2) and acceleration (T, 2), arc length."""
    ego = world.ego
    steps = np.arange(max(first_step - 2, 0), min(last_step + 2, len(ego.s) - 1) + 1)
    t = steps * SIM_DT
    weight = np.where(t <= t_join, 1.0, 0.5 * (1 + np.cos(np.pi * np.clip((t - t_join) / 3.0, 0.0, 1.0))))
    v_join = float(np.interp(t_join, np.arange(len(ego.v)) * SIM_DT, ego.v))
    s = ego.s[steps] + longitudinal * min(1.0, v_join / 8.0) * weight
    x, y, h, _ = ego.path.pose(s)
    xy = np.stack([x, y], axis=1) + (lateral * weight)[:, None] * np.stack([-np.sin(h), np.cos(h)], axis=1)
    vel = np.gradient(xy, SIM_DT, axis=0)
    speed = np.linalg.norm(vel, axis=1)
    heading = np.where(speed > 0.3, np.arctan2(vel[:, 1], vel[:, 0]), h)
    heading = np.unwrap(heading)
    acc = np.gradient(vel, SIM_DT, axis=0)
    c, sn = np.cos(heading), np.sin(heading)
    vel_ego = np.stack([vel[:, 0] * c + vel[:, 1] * sn, -vel[:, 0] * sn + vel[:, 1] * c], axis=1)
    acc_ego = np.stack([acc[:, 0] * c + acc[:, 1] * sn, -acc[:, 0] * sn + acc[:, 1] * c], axis=1)
    keep = (steps >= first_step) & (steps <= last_step)
    return steps[keep], xy[keep], heading[keep], vel_ego[keep], acc_ego[keep], s[keep]


def _two_stage_picks(candidates: Sequence[int], count: int) -> List[int]:
    """Up to ``count`` current frames c spread over ``candidates`` (increasing), at least 2
    apart: each mapping entry uses frames c and c - 1, and NAVSIM's two-stage aggregation
    (``run_pdm_score.py``) indexes scores by token, so no frame may serve two entries."""
    picks: List[int] = []
    if not candidates:
        return picks
    for position in np.linspace(0, len(candidates) - 1, max(1, count)):
        c = max(candidates[int(round(position))], picks[-1] + 2 if picks else candidates[0])
        if c > candidates[-1]:
            break
        if not picks or c != picks[-1]:
            picks.append(c)
    return picks


def two_stage_for_log(
    world: LogWorld, renderer: WorldRenderer, sensor_root: Path, scenes_dir: Path, scenes_per_log: int,
    write_lidar: bool, quality: int,
) -> Tuple[List[list], List[str], List[str]]:
    """Second-stage scenes for a few stage-one scenes of the log. Returns (mapping entries
    [now, prev, [[s2_now, s2_prev], ...]], stage-one tokens, synthetic initial tokens)."""
    nh, nf = 4, TWO_STAGE_NUM_FUTURE
    n = world.num_frames
    candidates = list(range(nh, n - 2 * nf))  # current frame c: c-1 has history, c + 2 nf fits the log
    if not candidates:
        return [], [], []
    picks = _two_stage_picks(candidates, scenes_per_log)
    tokens = world.frame_tokens
    rays = lidar_rays() if write_lidar else None
    ego_size = np.array([EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT])
    events = junction_events(world.net, world.ego.path)
    mapping, stage_one, synthetic = [], [], []
    for c in picks:
        pairs = []
        first_frame, last_frame = c + nh, c + 2 * nf  # frames of the perturbed track
        for vi, (lateral, longitudinal) in enumerate(TWO_STAGE_VARIANTS):
            steps, xy, heading, vel, acc, s = _perturbed_ego(
                world, first_frame * STEPS_PER_FRAME, last_frame * STEPS_PER_FRAME, (c + nf) * FRAME_INTERVAL_S, lateral, longitudinal)
            centre = xy + EGO_REAR_AXLE_TO_CENTER * np.stack([np.cos(heading), np.sin(heading)], axis=1)
            valid = np.ones(len(steps), bool)
            if any(box_clearance(centre, heading, ego_size, valid, t.xy[steps], t.heading[steps], t.size, t.valid[steps]) < 0.2 for t in world.tracks):
                continue
            if any(world.lights.is_red(j, ph, k * SIM_DT) and s_line - 0.3 < sk + EGO_FRONT_OVERHANG < s_line + 40.0
                   for j, s_line, ph in events for k, sk in zip(steps, s)):
                continue
            frame_tokens = {f: stable_token(world.log_name, "two-stage", c, vi, f, length=17) for f in range(first_frame, last_frame + 1)}
            frame_dicts = {}
            for f in range(first_frame, last_frame + 1):
                i = int(np.searchsorted(steps, f * STEPS_PER_FRAME))
                pose = (float(xy[i, 0]), float(xy[i, 1]), float(heading[i]))
                render_frame(world, renderer, rays, pose, f * STEPS_PER_FRAME, sensor_root, frame_tokens[f], quality)
                frame_dicts[f] = _synthetic_frame(world, renderer.rig, f, frame_tokens[f], pose, vel[i], acc[i], float(s[i]), write_lidar, f"s2-{c}-{vi}")
            now_token, prev_token = frame_tokens[c + nf], frame_tokens[c + nf - 1]
            for initial, original, original_initial in ((c + nf, tokens[c + nf], tokens[c]), (c + nf - 1, tokens[c + nf - 1], tokens[c - 1])):
                scene = {
                    "scene_metadata": {
                        "log_name": world.log_name, "scene_token": frame_tokens[initial], "map_name": world.location,
                        "initial_token": frame_tokens[initial], "num_history_frames": nh, "num_future_frames": nf,
                        "corresponding_original_scene": original, "corresponding_original_initial_token": original_initial,
                    },
                    "frames": [frame_dicts[f] for f in range(initial - nh + 1, initial + nf + 1)],
                    "extended_traffic_light_data": None,
                    "extended_detections_tracks": None,
                }
                write_portable_pickle(scenes_dir / f"{frame_tokens[initial]}.pkl", scene)
            pairs.append([now_token, prev_token])
            synthetic += [now_token, prev_token]
        if pairs:
            mapping.append([tokens[c], tokens[c - 1], pairs])
            stage_one += [tokens[c], tokens[c - 1]]
    return mapping, stage_one, synthetic


def _synthetic_frame(world: LogWorld, rig, frame_idx: int, token: str, pose, vel, acc, s: float, write_lidar: bool, key: str) -> Dict[str, object]:
    x, y, yaw = pose
    step = frame_idx * STEPS_PER_FRAME
    anns = frame_annotations(world, step, frame_idx, pose, frame_key=key)
    cams = camera_entries(rig, world.log_name, token)
    return {
        "token": token,
        "timestamp": int(world.start_us + frame_idx * int(FRAME_INTERVAL_S * 1e6)),
        "roadblock_ids": route_ahead(world.net, world.route, world.ego.path, s),
        "traffic_lights": traffic_light_states(world, np.array([x, y]), step * SIM_DT),
        "annotations": {
            "boxes": anns["gt_boxes"], "names": list(anns["gt_names"]), "velocity_3d": anns["gt_velocity_3d"],
            "instance_tokens": anns["instance_tokens"], "track_tokens": anns["track_tokens"],
        },
        "ego_status": {
            "ego_pose": np.array([x + world.origin[0], y + world.origin[1], float(wrap_angle(yaw))], dtype=np.float64),
            "ego_velocity": np.asarray(vel, dtype=np.float32),
            "ego_acceleration": np.asarray(acc, dtype=np.float32),
            "driving_command": driving_command(world.net, world.ego.path, s),
            "in_global_frame": True,
        },
        "lidar_path": f"{world.log_name}/MergedPointCloud/{token}.pcd" if write_lidar else None,
        "camera_dict": {name.lower(): entry for name, entry in cams.items()},
    }
