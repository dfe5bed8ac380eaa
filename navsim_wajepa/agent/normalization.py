"""Action normalisation Norm / Norm^-1 of (x, y, heading) trajectories, and the
``wajepa action-stats`` command that computes its statistics.

Statistics are a per-step, per-channel mean and standard deviation ``[K, 3]`` (a ``[3]``
pair broadcasts over steps). Per-step statistics matter for flow matching: the noise
eps ~ N(0, I) should have the scale of every coordinate of the data end of the path, and the
spread of x at +4 s is many times that at +0.5 s.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Iterable, List, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor, nn

from ..fileio import atomic_write_text, check_output_file

ArrayLike = Union[Sequence[float], Sequence[Sequence[float]], np.ndarray, Tensor]
MIN_STD = 1e-3


def validate_action_stats(mean: np.ndarray, std: np.ndarray, source: str) -> None:
    """Refuse statistics that would silently break Norm^-1: a std of 0 makes every trajectory the
    mean (all seeds identical), a NaN makes every trajectory NaN. The error names the entry and
    where the statistics came from (the agent config, a checkpoint, an ``action-stats`` file)."""
    for name, values, ok in (("action_mean", mean, np.isfinite(mean)), ("action_std", std, np.isfinite(std) & (std > 0))):
        if not ok.all():
            index = tuple(int(i) for i in np.argwhere(~ok)[0])
            raise ValueError(f"{source}: {name}{list(index)} = {values[index]!r}; expected finite values"
                             + (" > 0" if name == "action_std" else "") + f" (all of {name}: {np.asarray(values).tolist()})")


class ActionNormalizer(nn.Module):
    """Norm(y) = (y - mean) / std and Norm^-1(y_bar) = y_bar * std + mean, per step and channel.

    The statistics are persistent buffers ``[K, 3]``: inside the agent they are saved in every
    checkpoint, so a model is always scored with the statistics it was trained with."""

    def __init__(self, mean: ArrayLike, std: ArrayLike, num_steps: int = 8, source: str = "agent config"):
        super().__init__()
        mean_np = np.asarray(mean.detach().cpu() if isinstance(mean, Tensor) else mean, dtype=np.float32)
        std_np = np.asarray(std.detach().cpu() if isinstance(std, Tensor) else std, dtype=np.float32)
        shapes_ok = all(a.ndim in (1, 2) and a.shape[-1] == 3 and (a.ndim == 1 or a.shape[0] == num_steps)
                        for a in (mean_np, std_np))
        if not shapes_ok:
            raise ValueError(
                f"action_mean / action_std must each have shape [3] or [{num_steps}, 3], got {mean_np.shape} "
                f"and {std_np.shape}"
            )
        validate_action_stats(mean_np, std_np, source)
        # Explicit CPU: agents may be built under a meta-device context (shape checks).
        full = lambda a: torch.as_tensor(np.broadcast_to(a, (num_steps, 3)).copy(), device="cpu")  # noqa: E731
        self.register_buffer("mean", full(mean_np))
        self.register_buffer("std", full(std_np))

    def _stats(self, like: Tensor):
        if like.shape[-2] != self.mean.shape[0]:
            raise ValueError(f"trajectory has {like.shape[-2]} steps, the normalisation statistics have {self.mean.shape[0]}")
        return self.mean.to(like.device, like.dtype), self.std.to(like.device, like.dtype)

    def normalize(self, trajectory: Tensor) -> Tensor:
        """Eq. Norm(Y_{H+1:H+K}): metres/radians -> normalised action space."""
        mean, std = self._stats(trajectory)
        return (trajectory - mean) / std

    def denormalize(self, actions: Tensor) -> Tensor:
        """Eq. Y_hat = Norm^-1(Y_bar_hat): normalised action space -> metres/radians."""
        mean, std = self._stats(actions)
        return actions * std + mean


def compute_action_stats(trajectories: Iterable[np.ndarray], names: Optional[Sequence[str]] = None) -> dict:
    """Mean and standard deviation per step and channel over ``[K, 3]`` trajectories (``names``:
    where each came from, for errors). A std below ``MIN_STD`` (a channel that never varies, e.g.
    a stationary log) is clamped to it and listed under ``clamped``."""
    arrays = [np.asarray(t, dtype=np.float64) for t in trajectories]
    if not arrays:
        raise ValueError("no trajectories to compute statistics from")
    stacked = np.stack(arrays)
    if stacked.ndim != 3 or stacked.shape[-1] != 3:
        raise ValueError(f"expected trajectories of shape [K, 3], got a stack of shape {stacked.shape}")
    bad = ~np.isfinite(stacked).all(axis=(1, 2))
    if bad.any():
        first = int(np.argmax(bad))
        where = names[first] if names is not None else f"trajectory {first}"
        raise ValueError(f"non-finite pose in {where} ({int(bad.sum())} trajectories affected)")
    raw = stacked.std(axis=0)
    clamped = [{"step": int(k), "channel": "xyh"[c], "std": float(raw[k, c])} for k, c in np.argwhere(raw < MIN_STD)]
    std = np.maximum(raw, MIN_STD)
    return {"num_samples": int(stacked.shape[0]), "action_mean": stacked.mean(axis=0).round(6).tolist(),
            "action_std": std.round(6).tolist(), "clamped": clamped, "min_std": MIN_STD}


def _trajectories_from_logs(log_dir: Path, num_poses: int, num_history: int, frame_interval: int):
    """The future trajectories of every window of every log, and where each came from."""
    from ..devkit.scene_loading import list_log_files, load_log
    from ..geometry import convert_absolute_to_relative_se2_array, global_pose_from_frame_dict

    out, names, longest = [], [], 0
    for path in list_log_files(log_dir):
        poses = np.stack([global_pose_from_frame_dict(f) for f in load_log(path)])
        longest = max(longest, len(poses))
        finite = np.isfinite(poses).all(axis=1)
        if not finite.all():
            raise ValueError(f"{path}: non-finite ego pose at frame {int(np.argmin(finite))} "
                             f"({int((~finite).sum())} of {len(poses)} frames)")
        for start in range(0, len(poses) - num_history - num_poses + 1, frame_interval):
            current = poses[start + num_history - 1]
            future = poses[start + num_history:start + num_history + num_poses]
            out.append(convert_absolute_to_relative_se2_array(current, future))
            names.append(f"{path.name} frames {start}..{start + num_history + num_poses - 1}")
    if not out:
        raise ValueError(f"no log under {log_dir} has the --num-history {num_history} + --num-poses {num_poses} = "
                         f"{num_history + num_poses} frames a window needs (the longest has {longest})")
    return out, names


def _trajectories_from_cache(cache_dir: Path, target_name: str, key: str) -> List[np.ndarray]:
    from ..devkit.training import load_feature_target_from_pickle

    files = sorted(cache_dir.glob(f"*/*/{target_name}.gz"))
    if not files:
        raise FileNotFoundError(f"no NAVSIM cache files '<log>/<token>/{target_name}.gz' under {cache_dir}")
    out = []
    for path in files:
        data = load_feature_target_from_pickle(path)  # a corrupt file is a ValueError naming it
        if key not in data:
            raise KeyError(f"cache file {path} has no key {key!r} (keys: {sorted(data)})")
        out.append(np.asarray(data[key], dtype=np.float64))
    return out


def action_stats_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wajepa action-stats",
        description="Compute the trajectory normalisation statistics (action_mean, action_std) of the agent config "
                    "from OpenScene logs or from a NAVSIM training cache.",
    )
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--logs", type=Path, help="navsim_logs/<split> folder of OpenScene log pickles")
    src.add_argument("--cache", type=Path, help="NAVSIM training cache (cache_path of run_dataset_caching)")
    parser.add_argument("--num-poses", type=int, default=8)
    parser.add_argument("--num-history", type=int, default=4)
    parser.add_argument("--frame-interval", type=int, default=1)
    parser.add_argument("--target-name", default="wa_jepa_target", help="target builder unique name in the cache")
    parser.add_argument("--key", default="trajectory", help="cache key of the metric trajectory")
    parser.add_argument("--out", type=Path, help="write the statistics as JSON here (atomically)")
    parser.add_argument("--force", action="store_true", help="let --out replace an existing file that is not JSON")
    args = parser.parse_args(argv)
    for flag, value in (("--num-poses", args.num_poses), ("--num-history", args.num_history),
                        ("--frame-interval", args.frame_interval)):
        if value < 1:
            parser.error(f"{flag} must be a positive integer, got {value}")
    if args.out is not None:
        source = args.logs if args.logs is not None else args.cache
        check_output_file(args.out, [source], kinds=("JSON",), force=args.force)
    try:
        if args.logs is not None:
            trajs, names = _trajectories_from_logs(args.logs, args.num_poses, args.num_history, args.frame_interval)
        else:
            trajs = _trajectories_from_cache(args.cache, args.target_name, args.key)
            names = None
        stats = compute_action_stats(trajs, names)
    except (ValueError, KeyError, FileNotFoundError) as error:
        print(f"wajepa action-stats: error: {error}", file=sys.stderr)
        return 1
    for entry in stats["clamped"]:
        print(f"wajepa action-stats: warning: the std of {entry['channel']} at step {entry['step'] + 1} is "
              f"{entry['std']:.2g}, below {MIN_STD}; clamped to {MIN_STD} (does this data ever move?)", file=sys.stderr)
    text = json.dumps(stats, indent=2)
    if args.out is not None:
        atomic_write_text(args.out, text + "\n")
    print(text)
    print(
        "\n# paste into the agent config (hydra overrides):\n"
        f"# 'agent.config.action_mean={json.dumps(stats['action_mean'])}' "
        f"'agent.config.action_std={json.dumps(stats['action_std'])}'",
        file=sys.stderr,
    )
    return 0
