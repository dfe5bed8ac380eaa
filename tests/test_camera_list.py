"""Checkpoints know their cameras: Stage 1 and Stage 2 record the list in order, and a checkpoint
trained with another list or order is refused (a reordered list would load without a shape error and
swap the camera embeddings)."""

from __future__ import annotations

import dataclasses
import logging

import pytest
import torch
from _tiny_config import tiny_test_config

from navsim_wajepa.agent.agent import WAJEPAAgent, load_stage1_into
from navsim_wajepa.data.camera_list import CAMERAS_KEY
from navsim_wajepa.devkit import TrajectorySampling
from navsim_wajepa.devkit.training import AgentLightningModule
from navsim_wajepa.model.checkpoint import CheckpointError
from navsim_wajepa.model.wajepa import WAJEPA
from navsim_wajepa.train.callbacks import CameraListCallback
from navsim_wajepa.train.pretrain import Stage1Module, stage1_model_config
from navsim_wajepa.vehicle import MODEL_CAMERA_ORDER

SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)
FOUR = ("cam_l0", "cam_f0", "cam_r0", "cam_b0")
REORDERED = ("cam_f0", "cam_l0", "cam_r0", "cam_b0")


def _stage1_checkpoint(path, cameras, record=True):
    """A `wajepa pretrain`-shaped checkpoint of a tiny Stage-1 model, written through the module's own hook."""
    agent_cfg = tiny_test_config(cameras=cameras)
    stage1_cfg = dataclasses.replace(agent_cfg.model_config(), stage=1)
    module = Stage1Module(stage1_cfg, optim={}, cameras=list(cameras))
    checkpoint = {"state_dict": {f"model.{k}": v for k, v in module.model.state_dict().items()}}
    module.on_save_checkpoint(checkpoint)
    if not record:
        del checkpoint[CAMERAS_KEY]
    torch.save(checkpoint, path)
    return checkpoint


def _stage2_checkpoint(path, cameras, record=True):
    """A NAVSIM-shaped Stage-2 checkpoint, its extra keys written by the agent's own training callbacks."""
    agent = WAJEPAAgent(SAMPLING, tiny_test_config(cameras=cameras))
    checkpoint = {"state_dict": AgentLightningModule(agent).state_dict(), "epoch": 0, "global_step": 1}
    for callback in agent.get_training_callbacks():
        callback.on_save_checkpoint(None, None, checkpoint)
    if not record:
        del checkpoint[CAMERAS_KEY]
    torch.save(checkpoint, path)
    return checkpoint


def test_stage1_and_stage2_checkpoints_record_their_cameras_in_order(tmp_path):
    assert _stage1_checkpoint(tmp_path / "s1.ckpt", REORDERED)[CAMERAS_KEY] == list(REORDERED)
    assert _stage2_checkpoint(tmp_path / "s2.ckpt", REORDERED)[CAMERAS_KEY] == list(REORDERED)
    loaded = torch.load(tmp_path / "s2.ckpt", weights_only=True)  # plain strings: a weights-only load reads them
    assert loaded[CAMERAS_KEY] == list(REORDERED)


def test_a_stage1_checkpoint_with_the_cameras_reordered_is_refused_naming_both_lists(tmp_path):
    ckpt = tmp_path / "stage1.ckpt"
    _stage1_checkpoint(ckpt, FOUR)
    with pytest.raises(CheckpointError) as error:
        WAJEPAAgent(SAMPLING, tiny_test_config(cameras=REORDERED, stage1_checkpoint=str(ckpt)))
    message = str(error.value)
    assert str(list(FOUR)) in message and str(list(REORDERED)) in message and "another order" in message
    assert "stage1.ckpt" in message
    WAJEPAAgent(SAMPLING, tiny_test_config(cameras=FOUR, stage1_checkpoint=str(ckpt)))  # the same order loads


def test_a_stage1_checkpoint_for_other_cameras_is_refused_before_the_embedding_shapes(tmp_path):
    ckpt = tmp_path / "stage1.ckpt"
    _stage1_checkpoint(ckpt, FOUR)
    with pytest.raises(CheckpointError, match=r"trained with cameras \['cam_l0', 'cam_f0', 'cam_r0', 'cam_b0'\], "
                                              r"the config has \['cam_l0', 'cam_f0', 'cam_r0'\]: other cameras"):
        WAJEPAAgent(SAMPLING, tiny_test_config(cameras=FOUR[:3], stage1_checkpoint=str(ckpt)))


def test_a_stage2_checkpoint_with_the_cameras_reordered_is_refused_at_initialize(tmp_path):
    ckpt = tmp_path / "epoch=0-step=1.ckpt"
    _stage2_checkpoint(ckpt, FOUR)
    agent = WAJEPAAgent(SAMPLING, tiny_test_config(cameras=REORDERED), checkpoint_path=str(ckpt))
    with pytest.raises(CheckpointError, match=r"epoch=0-step=1.ckpt was trained with cameras .*cam_l0', 'cam_f0'.*"
                                              r"the config has .*cam_f0', 'cam_l0'"):
        agent.initialize()
    WAJEPAAgent(SAMPLING, tiny_test_config(cameras=FOUR), checkpoint_path=str(ckpt)).initialize()


def test_an_old_checkpoint_without_a_camera_list_loads_with_a_warning_naming_the_assumption(tmp_path, caplog):
    stage1, stage2 = tmp_path / "stage1.ckpt", tmp_path / "stage2.ckpt"
    _stage1_checkpoint(stage1, FOUR, record=False)
    _stage2_checkpoint(stage2, FOUR, record=False)
    with caplog.at_level(logging.WARNING, logger="navsim_wajepa.data.camera_list"):
        model = WAJEPA(tiny_test_config(cameras=REORDERED).model_config())
        load_stage1_into(model, str(stage1), REORDERED)
        WAJEPAAgent(SAMPLING, tiny_test_config(cameras=FOUR), checkpoint_path=str(stage2)).initialize()
    warnings = [r.getMessage() for r in caplog.records if "records no camera list" in r.getMessage()]
    assert len(warnings) == 2
    assert "assuming it was trained with the configured cameras ['cam_f0', 'cam_l0'" in warnings[0]
    assert "stage2.ckpt" in warnings[1]


def test_resuming_a_fit_with_the_cameras_reordered_is_refused_in_stage1_and_stage2(tmp_path):
    stage1 = _stage1_checkpoint(tmp_path / "s1.ckpt", FOUR)
    model_cfg = stage1_model_config({"encoder_arch": "vit_tiny", "predictor_width": 32, "predictor_depth": 1,
                                     "predictor_heads": 2},
                                    {"cameras": list(REORDERED), "history_frames": 4, "future_frames": 8,
                                     "image_size": [32, 64]})
    with pytest.raises(CheckpointError, match="Stage-1 checkpoint to resume was trained with cameras"):
        Stage1Module(model_cfg, optim={}, cameras=list(REORDERED)).on_load_checkpoint(stage1)
    stage2 = _stage2_checkpoint(tmp_path / "s2.ckpt", FOUR)
    with pytest.raises(CheckpointError, match="Stage-2 checkpoint to resume was trained with cameras"):
        CameraListCallback(REORDERED).on_load_checkpoint(None, None, stage2)
    CameraListCallback(FOUR).on_load_checkpoint(None, None, stage2)


def test_stage1_refuses_model_num_cameras_and_says_to_set_data_cameras():
    with pytest.raises(ValueError, match=r"model.num_cameras cannot be set: Stage 1 derives num_cameras from data.cameras"):
        stage1_model_config({"num_cameras": 3}, {"cameras": None, "history_frames": 4, "future_frames": 8,
                                                 "image_size": [32, 64]})
    config = stage1_model_config({}, {"cameras": None, "history_frames": 4, "future_frames": 8, "image_size": [32, 64]})
    assert config.num_cameras == len(MODEL_CAMERA_ORDER)  # data.cameras: null is the default list
