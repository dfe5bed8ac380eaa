"""A small vision world for the closed-loop tests: seed 9's log 1 has a stationary truck in the lane,
seed 10's log 0 a red light the ego waits at, seed 9's log 0 a crossing pedestrian and a turn, seed 23's
log 1 a vehicle close behind the ego (found by searching the vision mix's first logs)."""

from __future__ import annotations

from pathlib import Path

OBSTACLE, RED_LIGHT, PEDESTRIAN, FOLLOWED = ("cl_a", 1), ("cl_b", 0), ("cl_a", 0), ("cl_c", 1)
SEEDS = {"cl_a": 9, "cl_b": 10, "cl_c": 23}


def write_closed_loop_world(root: Path) -> Path:
    from navsim_wajepa.world import write_world

    kwargs = dict(num_frames=40, image_size=(64, 36), maps=False, write_lidar=False, scenarios="vision")
    write_world(root, split="cl_a", num_logs=2, seed=SEEDS["cl_a"], **kwargs)
    write_world(root, split="cl_b", num_logs=1, seed=SEEDS["cl_b"], **kwargs)
    write_world(root, split="cl_c", num_logs=2, seed=SEEDS["cl_c"], **kwargs)
    return root


def log_name(which) -> str:
    split, index = which
    return f"synthetic_{split}_s{SEEDS[split]}_{index:04d}"
