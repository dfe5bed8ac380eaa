"""``write_world``: every log of a split built, rendered and written (frame dicts, sensors,
world records), then the maps, the NAVSIM configs and, optionally, the second stage, all
under a temporary sibling directory renamed into place at the end; and ``make_world_cli``,
the ``wajepa make-world`` command."""

from __future__ import annotations

import argparse
import json
import os
import pickle
import shutil
import tempfile
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

from navsim_wajepa.fileio import atomic_write_text, write_portable_pickle
from navsim_wajepa.world.logs import build_log_world, make_renderer, render_log, world_record
from navsim_wajepa.world.maps import write_maps
from navsim_wajepa.world.render import camera_rig
from navsim_wajepa.world.scenarios import SCENARIO_MIXES, scenario_mix
from navsim_wajepa.world.situations import situation_shares
from navsim_wajepa.world.splits import WorldInfo, scene_filter_yaml, split_yaml
from navsim_wajepa.world.two_stage import TWO_STAGE_NUM_FUTURE, two_stage_for_log

# --------------------------------------------------------------------------------------------
# The public entry point and the CLI
# --------------------------------------------------------------------------------------------


def _geopandas_available() -> bool:
    try:
        import geopandas  # noqa: F401
        import pyogrio  # noqa: F401
    except ImportError:
        return False
    return True


def _commit(tmp: Path, out: Path, replace: Sequence[str]) -> None:
    """Move each relative path of ``replace`` from ``tmp`` into ``out`` (each a single rename,
    the old version moved aside first); a path missing in ``tmp`` is removed from ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    trash = tmp / ".replaced"
    for rel in replace:
        src, dst = tmp / rel, out / rel
        if dst.exists() or dst.is_symlink():
            (trash / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(dst, trash / rel)
        if src.exists():
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)


def write_world(
    out_dir,
    split: str = "mini",
    num_logs: int = 4,
    num_frames: int = 60,
    seed: int = 0,
    image_size: Tuple[int, int] = (384, 216),
    maps: Optional[bool] = None,
    two_stage: bool = False,
    two_stage_scenes_per_log: int = 3,
    write_lidar: bool = True,
    jpeg_quality: int = 90,
    progress: bool = False,
    scenarios: str = "default",
) -> WorldInfo:
    """Write a synthetic OpenScene-format world (see the ``navsim_wajepa.world`` docstring for the layout).

    ``maps=None`` writes nuPlan GPKG maps when geopandas is installed. Regenerating a split
    replaces it; maps always cover every split present in ``out_dir``. ``scenarios`` names the
    scenario mix (``world.scenarios``: ``default`` or ``vision``); every scene's situation tag is
    written with the world (``synthetic_world/<split>/situations.json`` and each log's record).
    """
    mix = scenario_mix(scenarios)
    if not split or not all(ch.isalnum() or ch in "_-" for ch in split):
        raise ValueError(f"split must be a non-empty name of letters, digits, '_' or '-', got {split!r}")
    if num_logs < 1:
        raise ValueError(f"num_logs must be >= 1, got {num_logs}")
    if num_frames < 14:
        raise ValueError(f"num_frames must be >= 14 (one NAVSIM scene = 4 history + 10 future frames), got {num_frames}")
    if two_stage and num_frames < 4 + 2 * TWO_STAGE_NUM_FUTURE + 1:
        raise ValueError(f"two_stage needs num_frames >= {4 + 2 * TWO_STAGE_NUM_FUTURE + 1}, got {num_frames}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    image_size = (int(image_size[0]), int(image_size[1]))
    maps_on = _geopandas_available() if maps is None else bool(maps)
    if maps_on and not _geopandas_available():
        raise ImportError("maps=True needs geopandas and pyogrio: pip install 'navsim-wajepa[maps]'")
    out = Path(out_dir).expanduser().resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.make-world-", dir=out.parent))
    try:
        logs_dir = tmp / "navsim_logs" / split
        sensor_dir = tmp / "sensor_blobs" / split
        world_dir = tmp / "synthetic_world" / split
        two_dir = tmp / f"{split}_two_stage"
        for d in (logs_dir, sensor_dir, world_dir):
            d.mkdir(parents=True)
        if two_stage:
            (two_dir / "sensor_blobs").mkdir(parents=True)
            (two_dir / "synthetic_scene_pickles").mkdir(parents=True)
        records, log_names, locations, frame_tokens = [], [], {}, {}
        mapping, stage_one, synthetic = [], [], []
        rig = camera_rig(image_size)
        for i in range(num_logs):
            world = build_log_world(split, i, seed, num_frames, mix)
            bar = _progress_bar(world.log_name, num_frames, progress)
            renderer = make_renderer(world, rig)
            frames = render_log(world, renderer, sensor_dir, write_lidar, jpeg_quality, bar)
            if bar is not None:
                bar.close()
            write_portable_pickle(logs_dir / f"{world.log_name}.pkl", frames)
            record = world_record(world)
            write_portable_pickle(world_dir / f"{world.log_name}.pkl", record)
            if two_stage:
                m, s1, s2 = two_stage_for_log(world, renderer, two_dir / "sensor_blobs", two_dir / "synthetic_scene_pickles",
                                               two_stage_scenes_per_log, write_lidar, jpeg_quality)
                mapping += m
                stage_one += s1
                synthetic += s2
            records.append(record)
            log_names.append(world.log_name)
            locations[world.log_name] = world.location
            frame_tokens[world.log_name] = world.frame_tokens
            del world, renderer, frames
        situations = {e["token"]: {"log": r["log_name"], **{k: e[k] for k in ("frame", "tag", "tags", "responding_now")}}
                      for r in records for e in r["situations"]}
        summary = {"scenario_mix": mix.name, "num_scenes": len(situations),
                   "shares": situation_shares(list(situations.values())), "scenes": situations}
        atomic_write_text(world_dir / "situations.json", json.dumps(summary, indent=1) + "\n")
        if maps_on:
            others = []
            for other_dir in sorted((out / "synthetic_world").glob("*")) if (out / "synthetic_world").is_dir() else []:
                if other_dir.name != split and other_dir.is_dir():
                    for path in sorted(other_dir.glob("*.pkl")):  # the log records (not situations.json)
                        with open(path, "rb") as fh:
                            others.append(pickle.load(fh))
            write_maps(tmp / "maps", others + records)
        cfg = tmp / "navsim_config" / "train_test_split"
        (cfg / "scene_filter").mkdir(parents=True)
        split_config = f"synthetic_{split}"
        two_config = f"synthetic_{split}_two_stage"
        (cfg / f"{split_config}.yaml").write_text(split_yaml(split_config, split))
        (cfg / "scene_filter" / f"{split_config}.yaml").write_text(scene_filter_yaml(log_names, 10))
        if two_stage:
            (cfg / f"{two_config}.yaml").write_text(split_yaml(two_config, split, mapping))
            (cfg / "scene_filter" / f"{two_config}.yaml").write_text(
                scene_filter_yaml(log_names, TWO_STAGE_NUM_FUTURE, tokens=stage_one, synthetic_tokens=synthetic))
        tts = "navsim_config/train_test_split"
        replace = [
            f"sensor_blobs/{split}", f"synthetic_world/{split}", f"{split}_two_stage",
            f"{tts}/{split_config}.yaml", f"{tts}/scene_filter/{split_config}.yaml",
            f"{tts}/{two_config}.yaml", f"{tts}/scene_filter/{two_config}.yaml",
        ]
        if maps_on:
            replace.append("maps")
        replace.append(f"navsim_logs/{split}")  # last: NAVSIM discovers logs here
        _commit(tmp, out, replace)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return WorldInfo(
        out, split, log_names, locations, frame_tokens, num_frames, image_size, maps_on, split_config,
        two_config if two_stage else None, mapping, synthetic, scenario_mix=mix.name, situation_shares=summary["shares"],
    )


def _progress_bar(name: str, total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=name, unit="frame")


def _image_size(text: str) -> Tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must look like 384x216, got {text!r}") from None
    return w, h


def make_world_cli(argv: List[str]) -> int:
    parser = argparse.ArgumentParser(prog="wajepa make-world", description="Write a synthetic OpenScene-format world with nuPlan maps.")
    parser.add_argument("out", help="output directory (becomes OPENSCENE_DATA_ROOT)")
    parser.add_argument("--split", default="mini", help="data split name (navsim_logs/<split>)")
    parser.add_argument("--logs", type=int, default=4, help="number of logs")
    parser.add_argument("--frames", type=int, default=60, help="frames per log (2 Hz)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=_image_size, default=(384, 216), help="camera image size WxH (nuPlan: 1920x1080)")
    parser.add_argument("--maps", dest="maps", action="store_true", default=None, help="write nuPlan GPKG maps (default: when geopandas imports)")
    parser.add_argument("--no-maps", dest="maps", action="store_false")
    parser.add_argument("--two-stage", action="store_true", help="also write second-stage synthetic scenes and a two-stage split")
    parser.add_argument("--no-lidar", action="store_true", help="do not write MergedPointCloud .pcd files")
    parser.add_argument("--scenarios", choices=sorted(SCENARIO_MIXES), default="default",
                        help="scenario mix: default (NAVSIM smoke benchmark) or vision (most scenes set by what only the "
                             "cameras show: red lights, obstacles, crossing pedestrians, braking lead vehicles, curves)")
    args = parser.parse_args(argv)
    info = write_world(
        args.out, split=args.split, num_logs=args.logs, num_frames=args.frames, seed=args.seed, image_size=args.image_size,
        maps=args.maps, two_stage=args.two_stage, write_lidar=not args.no_lidar, progress=True, scenarios=args.scenarios,
    )
    print(info.instructions())
    return 0
