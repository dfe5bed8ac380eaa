"""Stage 2 and checkpoints: a non-finite loss in NAVSIM's loop (the agent's ``compute_loss``) stops
the run naming the step's terms, and non-finite weights are refused at load, naming the tensors."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from navsim_wajepa.agent.agent import WAJEPAAgent
from navsim_wajepa.agent.config import tiny_agent_config
from navsim_wajepa.devkit import TrajectorySampling
from navsim_wajepa.model.checkpoint import CheckpointError
from navsim_wajepa.model.wajepa import WAJEPA
from navsim_wajepa.train.divergence import NonFiniteLossError

SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)
CONFIG = dict(image_size=(32, 64), predictor_width=32, predictor_depth=1, predictor_heads=4,
              stage2_design="cascaded", future_objective="none")  # no future targets: compute_loss needs poses only


def _batch():
    features = {"history_actions": torch.zeros(1, 4, 3), "ego_state": torch.zeros(1, 8)}
    return features, {"trajectory": torch.zeros(1, 8, 3)}, {"context": torch.zeros(1, 1, 1)}


@pytest.mark.parametrize("training,raises", [(True, True), (False, False)])
def test_a_nan_stage2_loss_stops_training_and_names_the_terms(training, raises, monkeypatch):
    agent = WAJEPAAgent(SAMPLING, tiny_agent_config(**CONFIG))
    nan = torch.tensor(float("nan"))
    monkeypatch.setattr(agent.model, "stage2_loss", lambda *a, **k: (nan, {"L_act": nan, "L_future": torch.tensor(0.1)}))
    agent.train(training)
    if raises:
        with pytest.raises(NonFiniteLossError, match=r"Stage-2 training step .*the loss is nan; non-finite terms: L_act\."):
            agent.compute_loss(*_batch())
    else:  # validation reports what it sees; it trains nothing
        assert torch.isnan(agent.compute_loss(*_batch()))


def test_an_all_nan_stage1_checkpoint_is_refused_naming_its_tensors(tmp_path):
    agent_cfg = tiny_agent_config(**{**CONFIG, "stage2_design": "joint", "future_objective": "flow"})
    stage1 = WAJEPA(dataclasses.replace(agent_cfg.model_config(), stage=1))
    state = {f"model.{k}": torch.full_like(v, float("nan")) if v.is_floating_point() else v
             for k, v in stage1.state_dict().items()}
    ckpt = tmp_path / "stage1.ckpt"
    torch.save({"state_dict": state}, ckpt)
    with pytest.raises(CheckpointError, match=r"non-finite weights .* encoder\.backbone\.patch_embed") as info:
        WAJEPAAgent(SAMPLING, dataclasses.replace(agent_cfg, stage1_checkpoint=str(ckpt)))
    assert str(ckpt) in str(info.value)


def test_one_inf_value_in_a_stage2_checkpoint_is_refused(tmp_path):
    agent = WAJEPAAgent(SAMPLING, tiny_agent_config(**CONFIG))
    state = {f"agent.{k}": v.clone() for k, v in agent.state_dict().items()}
    name = next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 1)
    state[name].view(-1)[0] = float("inf")
    ckpt = tmp_path / "agent.ckpt"
    torch.save({"state_dict": state}, ckpt)
    restored = WAJEPAAgent(SAMPLING, tiny_agent_config(**CONFIG), checkpoint_path=str(ckpt))
    with pytest.raises(CheckpointError, match=rf"{name[len('agent.'):]} \(1 of"):
        restored.initialize()


def test_the_target_builders_nan_pose_error_names_the_log_and_the_frame():
    from types import SimpleNamespace

    import numpy as np

    from navsim_wajepa.agent.targets import WAJEPATargetBuilder

    poses = np.zeros((8, 3))
    poses[2, 0] = np.nan
    scene = SimpleNamespace(scene_metadata=SimpleNamespace(log_name="2021.06.08.log", initial_token="tok0",
                                                           num_history_frames=4),
                            get_future_trajectory=lambda n: SimpleNamespace(poses=poses))
    with pytest.raises(ValueError, match=r"log 2021\.06\.08\.log, scene tok0: future pose 3 of 8 \(frame 6 of the scene"):
        WAJEPATargetBuilder(tiny_agent_config(**CONFIG)).compute_targets(scene)
