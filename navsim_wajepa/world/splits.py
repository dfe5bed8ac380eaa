"""The NAVSIM split and scene-filter configs (yaml) of a written world, ``WorldInfo``: what
``write_world`` wrote and how to point NAVSIM at it, and ``split_digest``: the fingerprint of a
written split."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from navsim_wajepa.fileio import file_sha256

SPLIT_FOLDERS = ("navsim_logs", "sensor_blobs", "synthetic_world")  # what a split owns under the data root


def split_digest(root, split: str) -> Dict[str, object]:
    """The fingerprint of the written split ``split`` under ``root``: its file count and the first 16 hex
    digits of the sha256 of ``sha256sum``'s lines (``<sha256>  <path>``) for every file of its
    ``navsim_logs/``, ``sensor_blobs/`` and ``synthetic_world/`` folders, in bytewise path order. From
    ``root`` the shell prints the same digest with ``find navsim_logs/<split> sensor_blobs/<split>
    synthetic_world/<split> -type f | LC_ALL=C sort | xargs -d '\\n' sha256sum | sha256sum | cut -c1-16``.
    A world written again from the same settings on the same machine has the same digest. On another machine
    it may not: the study's world, written again by the same code on a rebuilt machine, had another digest
    while every metric of constant velocity on it was the same to the printed digit (docs/study.md, "The
    cascaded cells trained again"). The maps, shared by both splits, are left out."""
    root = Path(root)
    files = sorted(p.relative_to(root).as_posix() for folder in SPLIT_FOLDERS
                   for p in (root / folder / split).rglob("*") if p.is_file())
    if not files:
        expected = ", ".join(f"{folder}/{split}/" for folder in SPLIT_FOLDERS)
        raise FileNotFoundError(f"split_digest: no files of split {split!r} under {root} (expected {expected})")
    lines = hashlib.sha256()
    for rel in files:
        lines.update(f"{file_sha256(root / rel)}  {rel}\n".encode())
    return {"files": len(files), "sha256": lines.hexdigest()[:16]}


# --------------------------------------------------------------------------------------------
# NAVSIM configs
# --------------------------------------------------------------------------------------------


def _q(value: str) -> str:
    return "'" + str(value).replace("'", "''") + "'"


def _yaml_list(key: str, items: Optional[Sequence[str]]) -> str:
    if items is None:
        return f"{key}: null\n"
    if not items:
        return f"{key}: []\n"
    return f"{key}:\n" + "".join(f"  - {_q(i)}\n" for i in items)


def scene_filter_yaml(log_names: Sequence[str], num_future: int, tokens=None, synthetic_tokens=None) -> str:
    text = (
        "# written by `wajepa make-world` (navsim_wajepa.world)\n"
        "_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\n"
        f"num_history_frames: 4\nnum_future_frames: {num_future}\nframe_interval: 1\nhas_route: true\nmax_scenes: null\n"
    )
    text += _yaml_list("log_names", list(log_names)) + _yaml_list("tokens", tokens)
    if synthetic_tokens is not None:
        text += "include_synthetic_scenes: true\n"
        text += _yaml_list("synthetic_scene_tokens", synthetic_tokens)
        text += _yaml_list("reactive_synthetic_initial_tokens", synthetic_tokens)
    return text


def split_yaml(filter_name: str, data_split: str, mapping: Optional[List[list]] = None) -> str:
    text = f"# written by `wajepa make-world` (navsim_wajepa.world)\ndefaults:\n  - scene_filter: {filter_name}\n\ndata_split: {data_split}\n"
    if mapping is not None:
        text += "reactive_all_mapping:\n"
        for now, prev, pairs in mapping:
            text += f"- - {_q(now)}\n  - {_q(prev)}\n  -"
            for k, (s_now, s_prev) in enumerate(pairs):
                text += f"{' ' if k == 0 else '    '}- - {_q(s_now)}\n      - {_q(s_prev)}\n"
    return text


def train_val_logs(log_names: Sequence[str], val_fraction: float = 0.1) -> Tuple[List[str], List[str]]:
    """(training logs, validation logs) for NAVSIM's ``run_training.py`` on a synthetic world: the last tenth of
    the sorted logs (at least one) validate and the rest train; a one-log world trains and validates on it. (One
    validation log of a large world gives a validation loss too noisy to read a learning curve from: on 47 scenes
    it ranged from 0.068 to 0.107 over the epochs after the 15th of a 38-epoch run.)"""
    names = sorted(log_names)
    if len(names) < 2:
        return names, names
    count = max(1, int(math.ceil(val_fraction * len(names))))
    return names[:-count], names[-count:]


@dataclass
class WorldInfo:
    """What ``write_world`` wrote, and how to point NAVSIM at it."""

    out_dir: Path
    split: str
    log_names: List[str]
    map_locations: Dict[str, str]
    frame_tokens: Dict[str, List[str]]
    num_frames: int
    image_size: Tuple[int, int]
    maps_written: bool
    split_config: str
    two_stage_config: Optional[str] = None
    two_stage_mapping: List[list] = field(default_factory=list)
    synthetic_scene_tokens: List[str] = field(default_factory=list)
    scenario_mix: str = "default"
    situation_shares: Dict[str, float] = field(default_factory=dict)  # share of scenes per situation tag
    replaced: List[str] = field(default_factory=list)  # paths of the target that held data and were replaced
    recovered: List[str] = field(default_factory=list)  # what an interrupted earlier run left, and what was done

    @property
    def logs_dir(self) -> Path:
        return self.out_dir / "navsim_logs" / self.split

    @property
    def sensor_dir(self) -> Path:
        return self.out_dir / "sensor_blobs" / self.split

    @property
    def world_dir(self) -> Path:
        return self.out_dir / "synthetic_world" / self.split

    @property
    def maps_root(self) -> Path:
        return self.out_dir / "maps"

    @property
    def config_dir(self) -> Path:
        return self.out_dir / "navsim_config"

    @property
    def two_stage_dir(self) -> Path:
        return self.out_dir / f"{self.split}_two_stage"

    def environment(self) -> Dict[str, str]:
        return {
            "OPENSCENE_DATA_ROOT": str(self.out_dir),
            "NUPLAN_MAPS_ROOT": str(self.maps_root),
            "NAVSIM_EXP_ROOT": str(self.out_dir / "exp"),
        }

    def hydra_searchpath(self) -> str:
        return f"hydra.searchpath=[pkg://navsim.planning.script.config.common,file://{self.config_dir}]"

    def navsim_commands(self, agent: str = "constant_velocity_agent") -> List[str]:
        script = "python $NAVSIM_DEVKIT_ROOT/navsim/planning/script"
        sp = f"'{self.hydra_searchpath()}'"
        cpu = ("trainer.params.accelerator=cpu trainer.params.strategy=auto trainer.params.precision=32 "
               "dataloader.params.num_workers=0 dataloader.params.prefetch_factor=null")
        split = f"train_test_split={self.split_config}"
        # NAVSIM intersects the split's logs with cfg.train_logs / cfg.val_logs (its navtrain
        # log lists), so training on the synthetic logs must name them.
        train_names, val_names = train_val_logs(self.log_names)
        logs = f"'train_logs=[{','.join(train_names)}]' 'val_logs=[{','.join(val_names)}]'"
        cmds = [
            f"{script}/run_dataset_caching.py {split} {sp} agent=ego_status_mlp_agent experiment_name=synthetic_dataset_caching worker=sequential",
            f"{script}/run_training.py {split} {sp} agent=ego_status_mlp_agent experiment_name=synthetic_training {logs} trainer.params.max_epochs=1 {cpu}",
            f"{script}/run_metric_caching.py {split} {sp} metric_cache_path=$NAVSIM_EXP_ROOT/metric_cache_{self.split} worker=sequential",
            f"{script}/run_pdm_score_one_stage.py {split} {sp} agent={agent} experiment_name=synthetic_{agent} "
            f"metric_cache_path=$NAVSIM_EXP_ROOT/metric_cache_{self.split} worker=sequential",
        ]
        if self.two_stage_config:
            two = (f"train_test_split={self.two_stage_config} {sp} synthetic_sensor_path={self.two_stage_dir / 'sensor_blobs'} "
                   f"synthetic_scenes_path={self.two_stage_dir / 'synthetic_scene_pickles'} metric_cache_path=$NAVSIM_EXP_ROOT/metric_cache_{self.split}_two_stage")
            cmds += [
                f"{script}/run_metric_caching.py {two} worker=sequential",
                f"{script}/run_pdm_score.py {two} agent={agent} experiment_name=synthetic_two_stage_{agent} worker=sequential",
            ]
        return cmds

    def instructions(self) -> str:
        lines = [f"Synthetic world '{self.split}': {len(self.log_names)} logs x {self.num_frames} frames in {self.out_dir}"]
        if self.situation_shares:
            shares = ", ".join(f"{k} {v:.0%}" for k, v in self.situation_shares.items() if v > 0 and k != "vision")
            lines.append(f"scenario mix '{self.scenario_mix}': {shares}; cue only in the cameras: "
                         f"{self.situation_shares.get('vision', 0.0):.0%} of scenes (tags in {self.world_dir / 'situations.json'})")
        lines += [""]
        lines += [f"export {k}={v}" for k, v in self.environment().items()]
        lines += ["export NAVSIM_DEVKIT_ROOT=/path/to/navsim   # your NAVSIM checkout", ""]
        if not self.maps_written:
            lines += ["# no maps were written (install geopandas: pip install 'navsim-wajepa[maps]'); only AgentInput", "# loading works without maps, the commands below need them.", ""]
        lines += [c + "\n" for c in self.navsim_commands()]
        return "\n".join(lines)
