"""Stage-1 pre-training: hybrid future-masked latent flow matching on multi-view clips.

``wajepa pretrain data.root=$OPENSCENE_DATA_ROOT data.split=trainval [hydra overrides]`` (and
``scripts/pretrain_stage1.py`` for clusters) composes ``navsim_wajepa/configs/pretrain.yaml``
and trains with Lightning: DDP or DeepSpeed ZeRO-2 come from ``trainer.strategy``
(``ddp``, ``deepspeed_stage_2``), bf16 from ``trainer.precision=bf16-mixed``; there is no
home-made distribution code.

Exact resume: every random draw of a training step (masks, flow times, noise) comes from a
generator seeded by (seed, global step, rank), and the sampler shuffles by (seed, epoch), so a
run resumed from a checkpoint reproduces the losses of the uninterrupted run.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import pytorch_lightning as pl
import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader, Sampler, Subset

from ..data.camera_list import check_checkpoint_cameras, record_cameras, resolve_cameras
from ..data.clips import ClipDataset, ClipIndex
from ..devkit.scene_loading import list_log_files
from ..fileio import check_output_dir
from ..model.checkpoint import load_lightning_state, load_state_strictly
from ..model.masking import MaskingConfig
from ..model.wajepa import WAJEPA, WAJEPAConfig
from .callbacks import EMATargetCallback
from .divergence import NonFiniteLossError, check_finite_loss
from .optim import build_optimizer
from .pretrain_checks import check_output_dir_unused, check_resume_checkpoint, validate_pretrain_config

logger = logging.getLogger(__name__)


# Model fields Stage 1 derives from its data block (a model.<field> override would be a bare TypeError).
DATA_DERIVED = {"num_cameras": "cameras", "history_frames": "history_frames", "future_frames": "future_frames",
                "image_size": "image_size"}


def stage1_model_config(model_cfg: Dict[str, Any], data_cfg: Dict[str, Any]) -> WAJEPAConfig:
    model_cfg = dict(model_cfg)
    derived = sorted(set(model_cfg) & (set(DATA_DERIVED) | {"stage"}))
    if derived:
        raise ValueError(f"pretrain config: model.{', model.'.join(derived)} cannot be set: Stage 1 derives "
                         + ", ".join(f"{name} from data.{DATA_DERIVED[name]}" if name in DATA_DERIVED else "stage (1)"
                                     for name in derived))
    masking = MaskingConfig(**dict(model_cfg.pop("masking", {}) or {}))
    return WAJEPAConfig(
        stage=1, masking=masking, num_cameras=len(resolve_cameras(data_cfg["cameras"], "data.cameras")), history_frames=data_cfg["history_frames"],
        future_frames=data_cfg["future_frames"], image_size=tuple(data_cfg["image_size"]), **model_cfg,
    )


class Stage1Module(pl.LightningModule):
    """Lightning module of Stage 1. ``batch["clips"]`` is uint8 ``[B, C, H+K, 3, h, w]``."""

    def __init__(self, model_cfg: WAJEPAConfig, optim: Dict[str, Any], seed: int = 0,
                 encoder_checkpoint: Optional[str] = None, encoder_checkpoint_key: str = "encoder",
                 temporal_topk: float = 64, cameras: Optional[List[str]] = None):
        super().__init__()
        self.model_cfg = model_cfg
        self.cameras = resolve_cameras(cameras, "data.cameras")  # recorded in every checkpoint, in order
        if len(self.cameras) != model_cfg.num_cameras:
            raise ValueError(f"Stage 1: {len(self.cameras)} cameras {list(self.cameras)} for a model of "
                             f"num_cameras={model_cfg.num_cameras}")
        self.optim = dict(optim)
        self.seed = int(seed)
        self.temporal_topk = temporal_topk
        self.model = WAJEPA(model_cfg, build_target_encoder=True)
        if encoder_checkpoint:
            self.model.load_pretrained_encoder(encoder_checkpoint, key=encoder_checkpoint_key)
        # Training losses in step order (for tests and the demo), kept as detached tensors so that a GPU
        # step does not wait for the device; run_pretrain converts them once at the end.
        self.losses: List[torch.Tensor] = []

    def _generator(self, offset: int = 0) -> torch.Generator:
        g = torch.Generator(device=self.device)
        g.manual_seed(((self.seed * 1_000_003 + self.global_step) * 64 + self.global_rank) * 2 + offset)
        return g

    def _split(self, batch):
        clips = batch["clips"] if isinstance(batch, dict) else batch
        h = self.model_cfg.history_frames
        return clips[:, :, :h], clips[:, :, h:]

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        # The logged step is the optimizer step: Lightning keeps a counter of its own for the loggers
        # (``_batches_that_stepped``), which resuming from an epoch-end checkpoint with validation every
        # epoch advances once without a batch (2.6: a gap in TensorBoard at the resume, every later scalar
        # one step late). One optimizer, automatic optimization: the two counts are one.
        loop = getattr(self.trainer.fit_loop, "epoch_loop", None)
        if loop is not None and hasattr(loop, "_batches_that_stepped"):
            loop._batches_that_stepped = int(self.trainer.global_step)

    def training_step(self, batch: Dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        history, future = self._split(batch)
        loss, logs = self.model.stage1_loss(history, future, generator=self._generator())
        check_finite_loss(loss, f"Stage-1 training step {self.global_step}", logs)
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True, sync_dist=True)
        for name, value in logs.items():
            self.log(f"train/{name}", value, on_step=True, on_epoch=False)
        self.losses.append(loss.detach())
        return loss

    def validation_step(self, batch: Dict[str, torch.Tensor], batch_idx: int) -> None:
        from ..model.temporal import temporal_metrics

        history, future = self._split(batch)
        g = torch.Generator(device=self.device)
        g.manual_seed(self.seed * 7919 + batch_idx)
        # Encoded once for both the loss and the metrics (the encoders draw no random numbers, so g's
        # draws are those of stage1_loss followed by predict_future_one_step).
        z_ctx, targets = self.model.encode_context(history), self.model.future_targets(future)
        loss, _ = self.model.stage1_loss_encoded(z_ctx, targets, future, generator=g)
        self.log("val/loss", loss, on_epoch=True, prog_bar=True, sync_dist=True)
        # The appendix's temporal metrics on the one-step Full-mask prediction.
        pred, target = self.model.predict_future_one_step_encoded(z_ctx, targets, generator=g)
        metrics = temporal_metrics(self._grid(pred), self._grid(target), top_k=self.temporal_topk)
        self.log("val/delta_dir", metrics["delta_dir"], on_epoch=True, sync_dist=True)
        self.log("val/r_delta", metrics["r_delta"], on_epoch=True, sync_dist=True)

    def _grid(self, tokens: torch.Tensor) -> torch.Tensor:
        b = tokens.shape[0]
        t, h, w = self.model.future_grid
        return tokens.float().reshape(b, self.model_cfg.num_cameras, t, h, w, -1)

    def on_save_checkpoint(self, checkpoint: Dict[str, Any]) -> None:
        # The model config travels with the weights, so a checkpoint can be rebuilt alone.
        checkpoint["wajepa_model_config"] = self.model_cfg.to_dict()
        record_cameras(checkpoint, self.cameras)

    def on_load_checkpoint(self, checkpoint: Dict[str, Any]) -> None:
        # Resuming with the camera list reordered would swap the camera embeddings without a shape error.
        check_checkpoint_cameras(checkpoint, self.cameras, "the Stage-1 checkpoint to resume")
        resume_where_the_fit_stopped(checkpoint)

    @staticmethod
    def load_model(path: str) -> WAJEPA:
        """The Stage-1 ``WAJEPA`` of a ``wajepa pretrain`` checkpoint, in eval mode."""
        ckpt, state = load_lightning_state(path, "model.")
        if "wajepa_model_config" not in ckpt:
            raise ValueError(f"{path} is not a `wajepa pretrain` checkpoint (no 'wajepa_model_config')")
        model = WAJEPA(WAJEPAConfig(**ckpt["wajepa_model_config"]), build_target_encoder=True)
        load_state_strictly(model, state, f"Stage-1 checkpoint {path}")
        return model.eval()

    def configure_optimizers(self):
        o = self.optim
        return build_optimizer(self.model, o["lr_encoder"], o["lr_scene_projector"], o["lr_predictor"],
                               o["weight_decay"], o["warmup_steps"], o["total_steps"], o["min_lr_ratio"])


def resume_where_the_fit_stopped(checkpoint: Dict[str, Any]) -> None:
    """Lightning's loop state in a checkpoint written at an epoch's end or when a fit stopped, made
    what an uninterrupted run has at that step (in place, before Lightning restores its loops).

    Lightning 2.6 resumes three such checkpoints one off, so that after ``--resume`` every later
    TensorBoard step, epoch number and epoch-end log differed from the uninterrupted run's (the data
    and the losses were right: the sampler positions itself from the step counter):

    - written in ``on_train_epoch_end`` of an epoch that ran to its last batch (``ModelCheckpoint``
      with validation every epoch, as ``pretrain.yaml``): the epoch's end hooks run a second time, and
      the logger's step counter (``_batches_that_stepped``) comes one ahead: a gap at the resume, every
      later scalar one step late;
    - written in ``on_train_end`` after such an epoch (``last.ckpt`` of a run whose ``max_steps`` ends
      an epoch): the batch count of the ended epoch is kept, so the next epoch is a phantom of one batch;
    - written in ``on_train_end`` of an epoch that ``max_steps`` cut short: Lightning has counted that
      epoch as completed, so its remaining batches resume as the next epoch.

    The first two are made "epoch completed, the next one at its batch 0"; the third "this epoch in
    progress". Other checkpoints (inside an epoch, at a validation's end, an epoch cut short and
    written in its end hooks) Lightning resumes correctly: they are left as they are."""
    fit = (checkpoint.get("loops") or {}).get("fit_loop") or {}
    epochs, batches = fit.get("epoch_progress"), fit.get("epoch_loop.batch_progress")
    if not isinstance(epochs, dict) or not isinstance(batches, dict):
        return
    total = epochs.get("total", {})
    ready, started, processed, completed = (total.get(k) for k in ("ready", "started", "processed", "completed"))
    if not isinstance(completed, int) or not ready == started == processed:
        return
    ended = bool(batches.get("is_last_batch"))
    if ended and processed == completed + 1:  # in the ended epoch's end hooks: it is completed
        for counts in (epochs["total"], epochs["current"]):
            counts["completed"] = counts["processed"]
    elif processed != completed or completed < 1:
        return  # an epoch in progress, or no epoch yet: Lightning's own restart is right
    elif not ended:  # max_steps cut this epoch: it is still in progress
        for counts in (epochs["total"], epochs["current"]):
            counts["processed"] -= 1
            counts["completed"] -= 1
        checkpoint["epoch"] = epochs["current"]["completed"]
        return
    # the epoch ended: the next one starts at its batch 0 (what Lightning does at an epoch's start)
    for name in ("epoch_loop.batch_progress", "epoch_loop.scheduler_progress"):
        if isinstance(fit.get(name), dict):
            fit[name]["current"] = {k: 0 for k in fit[name]["current"]}
    optim = (fit.get("epoch_loop.automatic_optimization.optim_progress") or {}).get("optimizer") or {}
    for tracker in optim.values():
        tracker["current"] = {k: 0 for k in tracker["current"]}
    batches["is_last_batch"] = False
    checkpoint["epoch"] = epochs["current"]["completed"]


class EpochShuffleSampler(Sampler):
    """Shuffles by (seed, data epoch). With ``batches_done`` (a callable: batches already trained,
    from the trainer's step counter), the position in the data comes from that count, not from
    Lightning's epoch counter: a run resumed mid-epoch or at an epoch boundary, with or without
    ``max_steps``, draws exactly the batches the uninterrupted run draws (Lightning does not
    fast-forward a restarted map-style loader). Without it (e.g. under DDP, where Lightning
    substitutes its seeded DistributedSampler) the order follows ``set_epoch``."""

    def __init__(self, length: int, seed: int = 0, shuffle: bool = True, batch_size: int = 1,
                 batches_done: Optional[Callable[[], int]] = None):
        self.length, self.seed, self.shuffle, self.epoch = length, seed, shuffle, 0
        self.batch_size, self.batches_done = max(1, int(batch_size)), batches_done

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _order(self, epoch: int) -> List[int]:
        return np.random.default_rng((self.seed, epoch)).permutation(self.length).tolist()

    def __iter__(self):
        if not self.shuffle:
            return iter(range(self.length))
        per_epoch = self.length // self.batch_size  # full batches (the train loader drops the last)
        if self.batches_done is None or per_epoch == 0:
            return iter(self._order(self.epoch))
        epoch, offset = divmod(int(self.batches_done()), per_epoch)
        return iter(self._order(epoch)[offset * self.batch_size:per_epoch * self.batch_size])

    def __len__(self) -> int:
        return self.length


class ClipDataModule(pl.LightningDataModule):
    """Multi-camera clips (H history + K future frames at 2 Hz) over every OpenScene log of a
    split, split into train / val by log name."""

    def __init__(self, root: str, split: str, cameras: List[str], history_frames: int, future_frames: int,
                 image_size: List[int], frame_interval: int = 1, val_fraction: float = 0.02,
                 batch_size: int = 4, num_workers: int = 4, seed: int = 0, max_logs: Optional[int] = None,
                 max_skipped_fraction: float = 0.05):
        super().__init__()
        self.kw = dict(root=root, split=split, cameras=list(cameras), history_frames=history_frames,
                       future_frames=future_frames, image_size=tuple(image_size), frame_interval=frame_interval)
        self.val_fraction, self.batch_size, self.num_workers = val_fraction, batch_size, num_workers
        self.seed, self.max_logs, self.max_skipped_fraction = seed, max_logs, max_skipped_fraction
        self.train_set = self.val_set = None
        self.skipped: Dict[str, int] = {}
        self.windows = 0

    def setup(self, stage: Optional[str] = None) -> None:
        if self.train_set is None:
            self.train_set, self.val_set = clip_datasets(**self.kw, val_fraction=self.val_fraction,
                                                         max_logs=self.max_logs)
            index = self.train_set.dataset.index
            self.skipped, self.windows = {k: v for k, v in index.skipped.items() if v}, len(index)
            self._check_training_data()

    def skipped_line(self) -> str:
        """How many clip windows were skipped, why, and their share of all windows (printed by pretrain)."""
        total = sum(self.skipped.values())
        share = total / max(1, total + self.windows)
        reasons = ", ".join(f"{v} for {k.replace('_', ' ')}" for k, v in self.skipped.items())
        return f"skipped clip windows: {total} of {total + self.windows} ({share:.1%})" + (f": {reasons}" if reasons else "")

    def _check_training_data(self) -> None:
        """No training batch, or more skipped windows than ``max_skipped_fraction``, is an error: a run
        would train on nothing (and write an empty checkpoint path), or on a silently smaller set."""
        total = sum(self.skipped.values())
        if total / max(1, total + self.windows) > self.max_skipped_fraction:
            raise ValueError(f"{self.skipped_line()} in {self.kw['root']}/navsim_logs/{self.kw['split']}, above "
                             f"data.max_skipped_fraction={self.max_skipped_fraction}; repair the data (missing camera "
                             "images?) or raise the threshold")
        if len(self.train_set) // self.batch_size == 0:
            raise ValueError(f"no training batches: {len(self.train_set)} training clip windows in "
                             f"{self.kw['root']}/navsim_logs/{self.kw['split']}, fewer than data.batch_size="
                             f"{self.batch_size} ({len(self.val_set)} more are held out for validation)")

    def _batches_done(self) -> int:
        trainer = self.trainer
        return int(trainer.global_step) * int(trainer.accumulate_grad_batches) if trainer is not None else 0

    def _loader(self, dataset, shuffle: bool) -> DataLoader:
        sampler = EpochShuffleSampler(len(dataset), self.seed, shuffle, self.batch_size,
                                      batches_done=self._batches_done if shuffle else None)
        return DataLoader(
            dataset, batch_size=self.batch_size, sampler=sampler,
            num_workers=self.num_workers, pin_memory=torch.cuda.is_available(), drop_last=shuffle,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.train_set, True)

    def val_dataloader(self) -> DataLoader:
        if len(self.val_set) == 0:
            return []
        return self._loader(self.val_set, False)


def clip_datasets(root: str, split: str, cameras: List[str], history_frames: int, future_frames: int,
                  image_size, frame_interval: int = 1, val_fraction: float = 0.02,
                  max_logs: Optional[int] = None) -> Tuple[Subset, Subset]:
    """Train / val clip datasets over the logs of ``root/navsim_logs/<split>``, split by log
    name (the last ``val_fraction`` of the sorted log names, at least one, is validation)."""
    log_names = None
    if max_logs is not None:
        # The first max_logs logs by name; the others are never loaded or checked.
        log_names = sorted(path.stem for path in list_log_files(Path(root) / "navsim_logs" / split))[:max_logs]
    index = ClipIndex.from_data_root(root, split, num_history_frames=history_frames,
                                     num_future_frames=future_frames, camera_names=cameras,
                                     window_stride=frame_interval, log_names=log_names)
    logs = sorted(index.windows_per_log)
    if not logs or len(index) == 0:
        sensors = Path(root) / "sensor_blobs" / split
        causes = [f"{count} windows skipped for {reason.replace('_', ' ')}" for reason, count in index.skipped.items() if count]
        if not sensors.is_dir():
            causes.insert(0, f"there is no camera folder {sensors}")
        if not logs:
            causes.insert(0, f"no log pickles under {Path(root) / 'navsim_logs' / split}")
        raise ValueError(f"no valid {history_frames}+{future_frames}-frame clips in {root}/navsim_logs/{split}: "
                         + ("; ".join(causes) or f"every log is shorter than {history_frames + future_frames} frames"))
    num_val = min(len(logs) - 1, max(1, int(round(val_fraction * len(logs))))) if val_fraction > 0 else 0
    val_logs = set(logs[len(logs) - num_val:])
    train_logs = set(logs) - val_logs
    dataset = ClipDataset(index, image_size)
    train = [i for i, w in enumerate(index.windows) if w.log_name in train_logs]
    val = [i for i, w in enumerate(index.windows) if w.log_name in val_logs]
    logger.info("Stage-1 clips: %d train windows (%d logs), %d val windows (%d logs); skipped %s",
                len(train), len(train_logs), len(val), len(val_logs), index.skipped)
    return Subset(dataset, train), Subset(dataset, val)


def compose_config(overrides: List[str], config_name: str = "pretrain") -> DictConfig:
    from hydra import compose, initialize_config_module

    with initialize_config_module("navsim_wajepa.configs", version_base=None):
        return compose(config_name, overrides=overrides)


def run_pretrain(cfg: DictConfig, extra_callbacks: Sequence[pl.Callback] = ()) -> Dict[str, Any]:
    """Train Stage 1 from a composed config (``extra_callbacks`` join the fit, e.g. the study's held-out
    curve); returns the checkpoint path and the losses."""
    pl.seed_everything(int(cfg.seed), workers=True)
    data_cfg = OmegaConf.to_container(cfg.data, resolve=True)
    data_cfg["cameras"] = list(resolve_cameras(data_cfg.get("cameras"), "data.cameras"))
    model_cfg = stage1_model_config(OmegaConf.to_container(cfg.model, resolve=True), data_cfg)
    module = Stage1Module(model_cfg, OmegaConf.to_container(cfg.optim, resolve=True), seed=int(cfg.seed),
                          encoder_checkpoint=cfg.init.encoder_checkpoint,
                          encoder_checkpoint_key=cfg.init.encoder_checkpoint_key, cameras=data_cfg["cameras"])
    datamodule = ClipDataModule(**data_cfg, seed=int(cfg.seed))
    out_dir = Path(cfg.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    checkpoint_cb = pl.callbacks.ModelCheckpoint(dirpath=out_dir / "checkpoints", save_last=True,
                                                 every_n_epochs=1, save_top_k=-1)
    ema_cb = EMATargetCallback(model_cfg.ema_momentum_start, model_cfg.ema_momentum_end)
    trainer_kwargs = OmegaConf.to_container(cfg.trainer, resolve=True)
    trainer = pl.Trainer(
        **trainer_kwargs, default_root_dir=str(out_dir), callbacks=[checkpoint_cb, ema_cb, *extra_callbacks],
        logger=_logger(out_dir), deterministic=False,
    )
    OmegaConf.save(cfg, out_dir / "config.yaml")
    trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.resume)
    last = checkpoint_cb.last_model_path or checkpoint_cb.best_model_path
    losses = torch.stack(module.losses).float().tolist() if module.losses else []
    if not last:
        raise ValueError(f"the run in {out_dir} wrote no checkpoint ({len(losses)} training steps ran; trainer.max_steps="
                         f"{cfg.trainer.max_steps}, trainer.max_epochs={cfg.trainer.max_epochs})")
    return {"checkpoint": last, "losses": losses, "output_dir": str(out_dir), "skipped": datamodule.skipped_line(),
            "val": {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")}}


def _logger(out_dir: Path):
    try:
        return pl.loggers.TensorBoardLogger(str(out_dir), name="tensorboard")
    except ModuleNotFoundError:  # tensorboard not installed: CSV scalars instead
        return pl.loggers.CSVLogger(str(out_dir), name="csv")


def pretrain_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="wajepa pretrain",
        description="Stage-1 hybrid future-masked pre-training. Arguments are hydra overrides of "
                    "navsim_wajepa/configs/pretrain.yaml, e.g. data.root=$OPENSCENE_DATA_ROOT data.split=trainval "
                    "trainer.devices=8 trainer.strategy=deepspeed_stage_2.",
    )
    parser.add_argument("--config-name", default="pretrain", help="pretrain (paper) or pretrain_tiny (CPU smoke run)")
    parser.add_argument("--print-config", action="store_true", help="print the composed config and exit")
    parser.add_argument("--resume", type=Path, default=None,
                        help="resume from this checkpoint; any file name works, e.g. Lightning's 'epoch=1-step=14.ckpt' "
                             "(the override form needs Hydra quoting: resume=\"'PATH'\")")
    parser.add_argument("--overwrite", action="store_true",
                        help="output_dir holds an earlier run: delete its checkpoints and start again")
    parser.add_argument("--allow-config-change", action="store_true",
                        help="--resume with a model config that differs from the checkpoint's (each difference printed)")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args(argv)
    cfg = compose_config(args.overrides, args.config_name)
    if args.resume is not None:
        if not args.resume.is_file():
            parser.error(f"--resume: no checkpoint file at {args.resume}")
        cfg.resume = str(args.resume.resolve())  # set after composing: no override grammar to quote for
    if args.print_config:
        print(OmegaConf.to_yaml(cfg))
        return 0
    values = OmegaConf.to_container(cfg, resolve=True)
    validate_pretrain_config(values)
    out_dir = Path(cfg.output_dir)
    check_output_dir(out_dir, inputs=[args.resume] if args.resume else (), option="output_dir")
    if cfg.resume:
        model_config = stage1_model_config(dict(values["model"]), values["data"]).to_dict()
        for line in check_resume_checkpoint(Path(cfg.resume), model_config, args.allow_config_change):
            print(f"wajepa pretrain: warning: config changed on resume (--allow-config-change): {line}")
    if os.environ.get("LOCAL_RANK", "0") == "0" and os.environ.get("NODE_RANK", "0") == "0":
        # rank 0 only: Lightning's DDP launcher starts the other ranks with this command line after rank 0
        # has written config.yaml into output_dir
        for line in check_output_dir_unused(out_dir, resume=bool(cfg.resume), overwrite=args.overwrite):
            print(f"wajepa pretrain: {line}")
    try:
        result = run_pretrain(cfg)
    except (ValueError, NonFiniteLossError) as error:  # bad data, a diverged run: named, no traceback
        print(f"wajepa pretrain: error: {error}", file=sys.stderr)
        return 1
    print(f"wajepa pretrain: {result['skipped']}")
    print(f"Stage-1 checkpoint: {result['checkpoint']}")
    print(f"logs: {result['output_dir']}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(pretrain_cli())


__all__ = ["Stage1Module", "ClipDataModule", "EpochShuffleSampler", "run_pretrain", "compose_config", "pretrain_cli",
           "stage1_model_config"]
