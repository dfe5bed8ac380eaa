"""The HUGSIM closed-loop client: the step core on hand-built observations, and the named-pipe client
launched as HUGSIM launches it, against the fake HUGSIM server."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from navsim_wajepa.closed_loop import fake_hugsim
from navsim_wajepa.closed_loop.hugsim import (
    HUGSIM_TO_NAVSIM_CAMERAS,
    HugsimInputError,
    HugsimPlanner,
    navsim_command,
    to_hugsim_plan,
)


def _compose_tiny():
    from hydra import compose, initialize_config_module
    from hydra.utils import instantiate

    with initialize_config_module("navsim_wajepa.agent_configs", version_base=None):
        cfg = compose(config_name="agent/wa_jepa_agent_tiny").agent
    cfg.trajectory_sampling._target_ = "navsim_wajepa.devkit.TrajectorySampling"
    return instantiate(cfg)


@pytest.fixture(scope="module")
def agent():
    torch.manual_seed(0)
    agent = _compose_tiny()
    with torch.no_grad():  # away from the adaLN-Zero start, whose plan is constant
        for p in agent.parameters():
            p.add_(0.02 * torch.randn_like(p))
    return agent.eval()


def _obs_info(step: int, x: float = 0.0, y: float = 0.0, yaw: float = 0.0, command: int = 2):
    obs = {"rgb": {name: np.full((450, 800, 3), 10 * i + step % 5, np.uint8) for i, name in enumerate(fake_hugsim.CAMERAS)}}
    info = {"ego_box": [x, y, 1.45, 1.6, 3.0, 1.5, yaw], "ego_velo": 4.0, "accelerate": 0.5, "command": command}
    return obs, info


def test_cameras_map_to_navsim_names_and_history_is_every_second_step_with_the_first_repeated(agent):
    planner = HugsimPlanner(agent)
    obs, info = _obs_info(0)
    planner.step(obs, info)
    assert planner.history_indices() == [0, 0, 0, 0]  # episode start: the first frame four times
    first = planner.agent_input(navsim_command(2))
    for hugsim_name, navsim_name in HUGSIM_TO_NAVSIM_CAMERAS.items():
        assert getattr(first.cameras[-1], navsim_name).image is obs["rgb"][hugsim_name]
    assert first.cameras[-1].cam_l1.image is None  # not part of the mapped rig
    for step in range(1, 10):  # driving forward along the world's y axis (yaw 90 deg) at 1 m per step
        planner.step(*_obs_info(step, x=0.0, y=float(step), yaw=np.pi / 2))
    assert planner.history_indices() == [0, 2, 4, 6]  # of the 7 kept steps 3..9: steps 3, 5, 7, 9
    agent_input = planner.agent_input(navsim_command(2))
    poses = np.stack([s.ego_pose for s in agent_input.ego_statuses])
    np.testing.assert_allclose(poses[:, 0], [-6.0, -4.0, -2.0, 0.0], atol=1e-5)  # behind the ego: negative x
    np.testing.assert_allclose(poses[:, 1:], 0.0, atol=1e-5)  # straight behind, same heading
    velocity = agent_input.ego_statuses[-1].ego_velocity
    assert velocity.tolist() == [4.0, 0.0] and agent_input.ego_statuses[-1].ego_acceleration.tolist() == [0.5, 0.0]


def test_commands_map_to_navsim_one_hots_or_stay_straight():
    assert navsim_command(0).tolist() == [0, 0, 1, 0]  # HUGSIM right -> NAVSIM right
    assert navsim_command(1).tolist() == [1, 0, 0, 0]  # left
    assert navsim_command(2).tolist() == [0, 1, 0, 0]  # forward -> straight
    assert navsim_command(0, "straight").tolist() == [0, 1, 0, 0]
    with pytest.raises(HugsimInputError, match="command"):
        navsim_command(5)


def test_plans_are_right_forward_a_straight_plan_goes_forward_and_a_left_turn_goes_left():
    straight = np.stack([np.arange(1, 9) * 2.0, np.zeros(8), np.zeros(8)], axis=1)
    plan = to_hugsim_plan(straight)
    assert plan.shape == (8, 2) and plan.dtype == np.float64
    assert np.all(plan[:, 0] == 0) and np.all(np.diff(plan[:, 1]) > 0)
    left = straight.copy()
    left[:, 1] = np.linspace(0.1, 3.0, 8)  # NAVSIM: +y is left
    assert np.all(to_hugsim_plan(left)[:, 0] < 0)  # HUGSIM: column 0 is right, so left is negative


def test_the_step_core_answers_eight_finite_waypoints_and_names_bad_input(agent):
    planner = HugsimPlanner(agent, command="straight", seed=3)
    plan = planner.step(*_obs_info(0))
    fake_hugsim.check_plan(plan)
    assert plan.shape == (8, 2)
    obs, info = _obs_info(1)
    del obs["rgb"]["CAM_BACK"]
    with pytest.raises(HugsimInputError, match="CAM_BACK"):
        planner.step(obs, info)
    with pytest.raises(HugsimInputError, match="ego_box"):
        planner.step(_obs_info(2)[0], {"ego_velo": 1.0, "accelerate": 0.0, "command": 2})


# The launched client against the fake server and the world's server, with one test suite:
# tests/test_closed_loop_world.py (the protocol suite).
