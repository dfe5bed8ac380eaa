"""Stage-1 pre-training entry point: loss goes down, exact resume, 2-process CPU DDP."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _openscene_fixture import write_openscene_tree

from navsim_wajepa.train.pretrain import compose_config, run_pretrain


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("stage1_data")
    write_openscene_tree(root, num_frames={"log_a": 20, "log_b": 16, "log_c": 14})
    return root


def tiny_overrides(data_root: Path, out: Path, **extra) -> list:
    base = {
        "data.root": str(data_root), "data.image_size": "[32,64]", "data.batch_size": 2, "data.val_fraction": 0.34,
        "output_dir": str(out), "trainer.enable_progress_bar": "false", "trainer.log_every_n_steps": 5,
        "model.predictor_width": 32, "model.predictor_depth": 2, "model.predictor_heads": 4,
    }
    base.update(extra)
    return [f"{k}={v}" for k, v in base.items()]


def test_stage1_loss_decreases_clearly_on_cpu(data_root, tmp_path):
    cfg = compose_config(tiny_overrides(data_root, tmp_path / "run", **{
        "trainer.max_steps": 200, "optim.total_steps": 200, "optim.warmup_steps": 10,
        "optim.lr_encoder": 1e-3, "optim.lr_predictor": 1e-3, "optim.lr_scene_projector": 1e-3,
        "trainer.check_val_every_n_epoch": 1000}), "pretrain_tiny")
    result = run_pretrain(cfg)
    losses = np.asarray(result["losses"])
    assert losses.size == 200
    assert losses[-40:].mean() < 0.8 * losses[:10].mean(), (losses[:10].mean(), losses[-40:].mean())
    assert Path(result["checkpoint"]).exists()
    ckpt = torch.load(result["checkpoint"], map_location="cpu", weights_only=False)
    assert any(k.startswith("model.target_encoder.") for k in ckpt["state_dict"])


def test_resume_from_a_checkpoint_reproduces_the_next_losses_exactly(data_root, tmp_path):
    common = {"trainer.max_steps": -1, "optim.total_steps": 50, "optim.warmup_steps": 2}
    full = run_pretrain(compose_config(tiny_overrides(data_root, tmp_path / "full", **common,
                                                      **{"trainer.max_epochs": 2}), "pretrain_tiny"))
    first = run_pretrain(compose_config(tiny_overrides(data_root, tmp_path / "part", **common,
                                                       **{"trainer.max_epochs": 1}), "pretrain_tiny"))
    resumed = run_pretrain(compose_config(tiny_overrides(data_root, tmp_path / "resumed", **common, **{
        "trainer.max_epochs": 2, "resume": first["checkpoint"]}), "pretrain_tiny"))
    n_first = len(first["losses"])
    assert n_first > 0 and len(full["losses"]) == 2 * n_first
    np.testing.assert_array_equal(np.asarray(first["losses"]), np.asarray(full["losses"][:n_first]))
    np.testing.assert_array_equal(np.asarray(resumed["losses"]), np.asarray(full["losses"][n_first:]))
    assert "val/delta_dir" in full["val"] and "val/r_delta" in full["val"]


def test_resume_with_max_steps_is_exact_mid_epoch_and_at_an_epoch_boundary(data_root, tmp_path, capsys):
    from navsim_wajepa.train.pretrain import pretrain_cli

    common = {"optim.total_steps": 50, "optim.warmup_steps": 2, "trainer.max_epochs": 100,
              "trainer.check_val_every_n_epoch": 1000}
    one_epoch = run_pretrain(compose_config(tiny_overrides(data_root, tmp_path / "epoch", **{
        **common, "trainer.max_epochs": 1, "trainer.max_steps": -1}), "pretrain_tiny"))
    per_epoch = len(one_epoch["losses"])
    assert per_epoch >= 3
    total = 2 * per_epoch + 1
    full = run_pretrain(compose_config(tiny_overrides(data_root, tmp_path / "full", **common, **{
        "trainer.max_steps": total}), "pretrain_tiny"))["losses"]
    for stop in (per_epoch + 1, per_epoch):  # mid-epoch, then exactly at the end of an epoch
        part = run_pretrain(compose_config(tiny_overrides(data_root, tmp_path / f"part{stop}", **common, **{
            "trainer.max_steps": stop}), "pretrain_tiny"))
        last = tmp_path / f"part{stop}" / "checkpoints" / "last.ckpt"
        checkpoints = [last.with_name(f"epoch={stop // per_epoch}-step={stop}.ckpt")]  # Lightning's naming
        shutil.copy(last, checkpoints[0])
        out = tmp_path / f"resumed{stop}"
        # Lightning's own checkpoint name, given as the CLI option that needs no Hydra quoting
        assert pretrain_cli(["--config-name", "pretrain_tiny", "--resume", str(checkpoints[-1]),
                             *tiny_overrides(data_root, out, **common, **{"trainer.max_steps": total})]) == 0
        assert "Stage-1 checkpoint:" in capsys.readouterr().out
        resumed = torch.load(sorted((out / "checkpoints").glob("last*.ckpt"))[-1], map_location="cpu", weights_only=False)
        assert resumed["global_step"] == total
        np.testing.assert_array_equal(np.asarray(part["losses"]), np.asarray(full[:stop]))
        ours = run_pretrain(compose_config(tiny_overrides(data_root, tmp_path / f"again{stop}", **common, **{
            "trainer.max_steps": total, "resume": f"'{checkpoints[-1]}'"}), "pretrain_tiny"))["losses"]
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(full[stop:]), err_msg=f"resumed at step {stop}")


def test_no_clips_says_why_when_the_camera_folder_is_missing(tmp_path):
    from navsim_wajepa.train.pretrain import clip_datasets

    root = tmp_path / "data"
    write_openscene_tree(root, num_frames={"log_a": 14})
    shutil.rmtree(root / "sensor_blobs")
    with pytest.raises((ValueError, FileNotFoundError), match="sensor_blobs"):
        clip_datasets(str(root), "mini", ["cam_f0"], 4, 8, (32, 64))


def test_two_process_cpu_ddp_run_completes(data_root, tmp_path):
    out = tmp_path / "ddp"
    args = [sys.executable, "-m", "navsim_wajepa.cli", "pretrain", "--config-name", "pretrain_tiny",
            *tiny_overrides(data_root, out, **{"trainer.max_steps": 3, "trainer.devices": 2,
                                                "trainer.strategy": "ddp", "trainer.check_val_every_n_epoch": 1000})]
    env = dict(os.environ, OMP_NUM_THREADS="1", PL_DISABLE_FORK="1")
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "Stage-1 checkpoint:" in proc.stdout
    assert list((out / "checkpoints").glob("*.ckpt"))
