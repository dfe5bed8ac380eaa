"""The synthetic world as a HUGSIM-protocol closed loop: the protocol is the fake server's, the ego's own
plans move it, red lights and the stopped truck are where the world put them, and the log's own drive
scores what HUGSIM would give it."""

from __future__ import annotations

import contextlib
import json
import math
import sys

import numpy as np
import pytest

from navsim_wajepa.closed_loop import fake_hugsim
from navsim_wajepa.closed_loop.hd_score import comfort, drivable_area_compliance, frame_pdms, planned_poses
from navsim_wajepa.closed_loop.serve import expert_planner, run_episode
from navsim_wajepa.closed_loop.world_sim import (
    EpisodeSpec,
    WorldSim,
    WorldSimError,
    ego_polygon,
    log_world,
    split_episodes,
)
from tests._closed_loop_world import (
    FOLLOWED,
    OBSTACLE,
    PEDESTRIAN,
    RED_LIGHT,
    log_name,
    write_closed_loop_world,
)

WINDOW_S = 8.0


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_closed_loop_world(tmp_path_factory.mktemp("closed_loop_world"))


def _episode(world, which):
    (spec,) = [e for e in split_episodes(world, which[0], WINDOW_S) if e.log_name == log_name(which)]
    return spec


def _route_follower(sim: WorldSim, speed: float):
    """A plan along the log's route ahead of the ego at a constant ``speed``: it ignores lights and objects."""
    path = sim.world.ego.path

    def plan(obs, info):
        s_now = float(path.s[int(np.argmin(np.hypot(path.xy[:, 0] - sim.state.x, path.xy[:, 1] - sim.state.y)))])
        x, y, _, _ = path.pose(s_now + speed * 0.5 * np.arange(1, 9))
        c, s = math.cos(sim.state.yaw), math.sin(sim.state.yaw)
        dx, dy = x - sim.state.x, y - sim.state.y
        return np.stack([-(-s * dx + c * dy), c * dx + s * dy], axis=1)

    return plan


def test_the_episodes_are_windows_of_the_held_out_logs_tagged_with_their_situations(world):
    assert _episode(world, OBSTACLE).tag == "obstacle"
    assert _episode(world, RED_LIGHT).tag == "red_light"
    spec = _episode(world, PEDESTRIAN)
    assert spec.start_frame == 3 and spec.frames == 16 and "pedestrian" in spec.tags
    with pytest.raises(WorldSimError, match="no world split 'nope'"):
        split_episodes(world, "nope")


def test_the_rebuilt_world_drives_the_ego_of_its_world_record(world):
    spec = _episode(world, OBSTACLE)
    rebuilt = log_world(world, spec.split, spec.log_name)
    assert any(t.role == "obstacle" for t in rebuilt.tracks)
    with pytest.raises(WorldSimError, match="not a log of split 'cl_b'"):
        log_world(world, "cl_b", spec.log_name)


def test_the_world_server_sends_what_the_fake_server_sends(world, tmp_path):
    sim = WorldSim(world, _episode(world, PEDESTRIAN))
    fake = fake_hugsim.FakeHugsim(tmp_path / "fake")
    (obs, info), (fake_obs, fake_info) = sim.observation(), fake.observation()
    assert set(info) == set(fake_info) and set(obs) == set(fake_obs)
    for kind in ("rgb", "semantic", "depth"):
        assert set(obs[kind]) == set(fake_obs[kind]) == set(fake_hugsim.CAMERAS)
        for camera in fake_hugsim.CAMERAS:
            assert obs[kind][camera].shape == fake_obs[kind][camera].shape
            assert obs[kind][camera].dtype == fake_obs[kind][camera].dtype
    for key in ("ego_pos", "ego_rot"):
        assert np.asarray(info[key]).shape == (3,)
    assert len(info["ego_box"]) == 7 and all(len(b) == 7 for b in info["obj_boxes"]) and info["obj_boxes"]
    assert set(info["cam_params"]) == set(fake_info["cam_params"])
    for camera, params in info["cam_params"].items():
        assert set(params) == {"intrinsic", "v2c", "l2c"} and params["v2c"].shape == (4, 4)
        assert set(params["intrinsic"]) == set(fake_info["cam_params"][camera]["intrinsic"])
        assert 0.3 < params["intrinsic"]["fovx"] < 3.0  # radians, as HUGSIM sends them
    assert info["command"] in (0, 1, 2) and np.allclose(info["ego_box"][:2], 0.0) and info["timestamp"] == 0.0
    sim.apply(np.stack([np.zeros(8), np.arange(1, 9) * 2.0], axis=1))
    _, second = sim.observation()
    assert set(second) == set(info) | {"rc", "collision"} and second["timestamp"] == 0.25


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A Stage-2 checkpoint of the tiny preset (weights moved off the adaLN-Zero start, so plans vary)."""
    import torch
    from hydra import compose, initialize_config_module
    from hydra.utils import instantiate

    with initialize_config_module("navsim_wajepa.agent_configs", version_base=None):
        cfg = compose(config_name="agent/wa_jepa_agent_tiny").agent
    cfg.trajectory_sampling._target_ = "navsim_wajepa.devkit.TrajectorySampling"
    torch.manual_seed(0)
    agent = instantiate(cfg)
    with torch.no_grad():
        for p in agent.parameters():
            p.add_(0.02 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("client") / "tiny.ckpt"
    torch.save({"state_dict": {f"agent.{k}": v for k, v in agent.state_dict().items()}}, path)
    return path


def _client_env(checkpoint):
    import os

    return dict(os.environ, WAJEPA_CHECKPOINT=str(checkpoint), WAJEPA_AGENT_CONFIG="wa_jepa_agent_tiny",
                WAJEPA_PYTHON=sys.executable, WAJEPA_DEVICE="cpu", OMP_NUM_THREADS="1")


# ---- the protocol suite: the same tests, with the same client, against the fake server and the world's


def _server(kind, world, episode_dir, client):
    """A simulator side of the pipes, and its ``observation()``: the fake server's or the world's."""
    from navsim_wajepa.closed_loop.serve import WorldServer

    if kind == "fake":
        server = fake_hugsim.FakeHugsim(episode_dir, data_type="waymo", client=client, timeout=100.0)
        return server, server.observation
    # the ego on the log's poses, so that an untrained client's plans cannot end the episode within the suite
    sim = WorldSim(world, _episode(world, PEDESTRIAN), replay_ego=True)
    server = WorldServer(sim, episode_dir, client=client, timeout=100.0)
    return server, server.sim.observation


@contextlib.contextmanager
def _launched_client(episode_dir, checkpoint):
    """The client as HUGSIM launches it (``zsh <script> <cuda id> <episode folder>``), its output in the
    episode's ``output.txt``; killed on the way out if it has not exited by then."""
    import subprocess

    from navsim_wajepa.closed_loop.drive import CLIENT_SCRIPT

    episode_dir.mkdir(parents=True, exist_ok=True)
    with open(episode_dir / "output.txt", "w") as log:
        process = subprocess.Popen(["sh", str(CLIENT_SCRIPT), "0", str(episode_dir)], stdout=log, stderr=log,
                                   env=_client_env(checkpoint))
        try:
            yield process
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()


@pytest.mark.parametrize("kind", ["fake", "world"])
def test_the_launched_client_answers_every_observation_with_a_plan_and_exits_on_done(kind, world, checkpoint, tmp_path):
    episode = tmp_path / "scene-0001_easy_00"
    with _launched_client(episode, checkpoint) as process:
        server, _ = _server(kind, world, episode, process)
        plans = [server.exchange() for _ in range(12)]  # 12 steps: the history fills and moves on
        server.send_done()
        assert process.wait(timeout=100) == 0
    output = (episode / "output.txt").read_text()
    assert all(p is not None for p in plans), output[-3000:]
    for plan in plans:
        fake_hugsim.check_plan(plan)
    assert "12 plans sent" in output


@pytest.mark.parametrize("kind", ["fake", "world"])
def test_an_internal_error_is_answered_with_none_and_the_client_keeps_serving(kind, world, checkpoint, tmp_path):
    episode = tmp_path / "scene-0002_hard_00"
    with _launched_client(episode, checkpoint) as process:
        server, observation = _server(kind, world, episode, process)
        server.send(observation())
        assert server.receive_plan() is not None
        server.send((observation()[0], {"command": 2}))  # an info without ego_box
        assert server.receive_plan() is None  # answered, not silent
        server.send(observation())
        assert server.receive_plan() is not None
        server.send_done()
        assert process.wait(timeout=100) == 0
    assert "ego_box" in (episode / "wajepa_client_errors.log").read_text()


def test_the_launched_client_drives_a_whole_episode_which_is_scored_in_hugsims_format(world, checkpoint, tmp_path):
    from navsim_wajepa.closed_loop.drive import CLIENT_SCRIPT

    sim = WorldSim(world, _episode(world, PEDESTRIAN))
    sim.time_limit = 2.0  # 8 exchanges
    record = run_episode(sim, tmp_path / "episode", client_argv=["sh", str(CLIENT_SCRIPT)], env=_client_env(checkpoint))
    log = (tmp_path / "episode" / "output.txt").read_text()
    assert record["status"] == "scored", (record, log[-3000:])
    assert record["steps"] >= 1 and f"{record['steps']} plans sent" in log
    scores = json.loads((tmp_path / "episode" / "eval.json").read_text())
    assert set(scores) == {"nc", "dac", "ttc", "c", "pdms", "rc", "hdscore", "details"}
    assert len(scores["details"]) == record["steps"]


def test_any_navsim_agent_config_is_launched_as_a_hugsim_client_with_the_cameras_it_asks_for(world, tmp_path):
    from navsim_wajepa.closed_loop.drive import agent_planner, run_closed_loop
    from tests._hugsim_agents import write_agent_configs

    write_agent_configs(tmp_path / "configs")
    planners = [agent_planner(f"agent:{name}", tmp_path / "configs") for name in ("front_camera_cv", "lidar_agent")]
    summary = run_closed_loop(tmp_path / "out", world, "cl_a", planners, [_episode(world, PEDESTRIAN)], progress=False,
                              image_size=(36, 64))
    seeing, lidar = summary["runs"]["agent-front_camera_cv"], summary["runs"]["agent-lidar_agent"]
    assert not seeing["failed"] and seeing["groups"]["all"]["hdscore"] > 0.0
    assert lidar["failed"] and lidar["groups"]["all"]["hdscore"] == 0.0
    errors = tmp_path / "out" / "results" / "synthetic_agent-lidar_agent" / _episode(world, PEDESTRIAN).name
    assert "lidar" in (errors / "wajepa_client_errors.log").read_text()


def test_braking_to_a_stop_before_the_red_light_gives_no_violation_and_driving_through_gives_one(world, tmp_path):
    short = _episode(world, RED_LIGHT)
    # 13.5 s: the log's ego stops at the light at 10 s and waits past the window's end (release at 15.5 s)
    spec = EpisodeSpec(short.split, short.log_name, short.start_frame, 27, short.tag, short.tags)
    sim = WorldSim(world, spec, image_size=(36, 64))
    stopped = run_episode(sim, tmp_path / "expert", planner=expert_planner(sim))
    assert stopped["red_light_violations"] == 0 and not stopped["collision"]
    assert min(f["ego"][3] for f in stopped["frames"]) < 0.5  # it did stand at the light
    sim = WorldSim(world, spec, image_size=(36, 64))
    through = run_episode(sim, tmp_path / "through", planner=_route_follower(sim, speed=8.0))
    assert through["red_light_violations"] >= 1
    assert through["events"][0]["event"] == "red_light"


def test_driving_into_the_stopped_truck_collides_at_the_step_its_box_is_first_reached(world, tmp_path):
    spec = _episode(world, OBSTACLE)
    sim = WorldSim(world, spec, image_size=(36, 64))
    record = run_episode(sim, tmp_path / "truck", planner=_route_follower(sim, speed=8.0))
    assert record["end"] == "collision" and record["collision"]
    (truck,) = [t for t in sim.world.tracks if t.role == "obstacle"]
    from navsim_wajepa.closed_loop.world_sim import _box_polygon

    def touches(frame_index):  # the ego after the step that frame recorded, against the truck's box
        x, y, yaw = sim.frames[frame_index + 1].ego[:3] if frame_index + 1 < len(sim.frames) else \
            (sim.state.x, sim.state.y, sim.state.yaw)
        i = int(round(sim.log_index((frame_index + 1) * 0.25)))
        box = _box_polygon(float(truck.xy[i, 0]), float(truck.xy[i, 1]), float(truck.heading[i]), truck.size[0], truck.size[1])
        return ego_polygon(x, y, yaw).intersects(box)

    hit = [i for i, f in enumerate(sim.frames) if f.collision]
    assert hit == [len(sim.frames) - 1]  # the episode ends at its first collision
    assert touches(hit[0]) and not any(touches(i) for i in range(hit[0]))


def _brake_to_a_stop(obs, info):
    """Brake at 3 m/s^2 to a stop, straight ahead."""
    t = 0.5 * np.arange(1, 9)
    v = float(info["ego_velo"])
    return np.stack([np.zeros(8), np.where(t < v / 3, v * t - 1.5 * t * t, v * v / 6)], axis=1)


def test_a_replayed_follower_runs_into_an_ego_that_stops_and_a_reactive_one_stops_behind_it(world, tmp_path):
    spec = _episode(world, FOLLOWED)
    replayed = WorldSim(world, spec, image_size=(36, 64))
    record = run_episode(replayed, tmp_path / "replay", planner=_brake_to_a_stop)
    assert record["end"] == "collision"
    x, y, yaw = replayed.state.x, replayed.state.y, replayed.state.yaw
    footprint = ego_polygon(x, y, yaw)
    hit = [i for i, p in replayed.agents.polygons(replayed.sizes) if p.intersects(footprint)]
    rel = [math.cos(yaw) * (replayed.agents.xy[i, 0] - x) + math.sin(yaw) * (replayed.agents.xy[i, 1] - y) for i in hit]
    assert hit and min(rel) < 0 and replayed.tracks[hit[int(np.argmin(rel))]].name == "vehicle"  # from behind
    reactive = WorldSim(world, spec, image_size=(36, 64), reactive=True)
    record = run_episode(reactive, tmp_path / "reactive", planner=_brake_to_a_stop)
    assert record["end"] == "time limit" and not record["collision"]
    follower = hit[int(np.argmin(rel))]
    x, y, yaw = reactive.state.x, reactive.state.y, reactive.state.yaw
    behind = math.cos(yaw) * (reactive.agents.xy[follower, 0] - x) + math.sin(yaw) * (reactive.agents.xy[follower, 1] - y)
    logged = reactive.replay_at(reactive.step_index * 0.25)
    assert behind < -4.0  # it is still behind the ego, held back by it
    assert reactive.agents.speed[follower] < logged.speed[follower] - 1.0


def test_on_the_logs_own_poses_the_cameras_show_the_logs_frames_and_every_metric_is_perfect(world, tmp_path):
    from PIL import Image

    for which in (PEDESTRIAN, RED_LIGHT):
        spec = _episode(world, which)
        sim = WorldSim(world, spec, image_size=None, replay_ego=True)
        tokens = sim.world.frame_tokens
        plan = expert_planner(sim)
        differences = []
        while not sim.done:
            obs, info = sim.observation()
            if sim.step_index % 2 == 0:  # a log frame every 0.5 s
                token = tokens[spec.start_frame + sim.step_index // 2]
                jpeg = np.asarray(Image.open(world / "sensor_blobs" / spec.split / spec.log_name / "CAM_F0" / f"{token}.jpg"))
                differences.append(np.abs(obs["rgb"]["CAM_FRONT"].astype(int) - jpeg.astype(int)).mean())
            sim.apply(plan(obs, info))
        assert len(differences) >= 8 and max(differences) < 4.0  # the JPEG's own error
        from navsim_wajepa.closed_loop.hd_score import score_episode

        scores = score_episode(sim.frames, sim.obstacles_at_time, sim.drivable)
        assert {k: scores[k] for k in ("nc", "dac", "ttc", "c", "rc", "hdscore")} == \
            {"nc": 1.0, "dac": 1.0, "ttc": 1.0, "c": 1.0, "rc": 1.0, "hdscore": 1.0}, sim.spec.name


def test_the_experts_plans_through_the_controller_score_above_095_and_constant_velocity_lower(world, tmp_path):
    from navsim_wajepa.closed_loop.drive import cv_planner

    expert, cv = [], []
    for which in (PEDESTRIAN, RED_LIGHT, OBSTACLE):
        spec = _episode(world, which)
        for planner, scores in ((expert_planner, expert), (lambda sim: cv_planner, cv)):
            sim = WorldSim(world, spec, image_size=(36, 64))
            record = run_episode(sim, tmp_path / f"{len(scores)}{spec.name}", planner=planner(sim))
            scores.append(record.get("hdscore", 0.0))
    assert min(expert) >= 0.95, expert
    assert np.mean(cv) < np.mean(expert) - 0.2, (cv, expert)


def test_hugsims_frame_metrics_on_hand_made_plans():
    straight = planned_poses((0.0, 0.0, 0.0), np.stack([np.arange(1, 9) * 5.0, np.zeros(8)], axis=1))
    assert straight.shape == (8, 3) and np.allclose(straight[:, 2], 0.0)  # the last waypoint is not scored
    assert comfort(straight) == 1.0
    stop = planned_poses((0.0, 0.0, 0.0), np.stack([np.r_[5.0, 10.0, 10.5, 10.5, 10.5, 10.5, 10.5, 10.5], np.zeros(8)], axis=1))
    assert comfort(stop) == 0.0  # 10 m/s to 1 m/s in 0.5 s
    from shapely.geometry import box

    road = box(-10, -2, 100, 2)
    assert drivable_area_compliance(straight, road) == 1.0
    half_off = straight.copy()
    half_off[:, 1] += 1.5  # the left half of the footprint off the road: 2 of 4 cells, not below 0.5
    assert drivable_area_compliance(half_off, road) == 1.0
    corner = straight[:1] + [0, 1.5, 0.6]  # turned towards the kerb: 3 of its 4 cells off the road
    assert drivable_area_compliance(corner, road) == 0.0
    assert drivable_area_compliance(straight + [0, 10, 0], road) == 0.0
    assert frame_pdms(1, 1, 1, 1) == 1.0 and frame_pdms(1, 1, 0, 1) == pytest.approx(2 / 7)
    assert frame_pdms(0, 1, 1, 1) == 0.0
    creeping = planned_poses((0.0, 0.0, 0.3), np.array([[0.0, 0.0]] * 3 + [[0.5 * k, 0.0] for k in range(1, 6)]))
    assert np.allclose(creeping[1:3, 2], 0.3) and creeping[3, 2] == 0.0  # standing segments keep the yaw before them, not atan2(0, 0)


def test_an_episode_spec_names_the_folder_hugsim_would_write():
    spec = EpisodeSpec("cl_a", "synthetic_cl_a_s9_0001", 3, 16, "obstacle", ("obstacle",))
    assert spec.name == "synthetic_cl_a_s9_0001-f003_easy_00"


def test_a_chosen_episode_gets_a_gif_of_the_front_camera_beside_the_birds_eye_view(world, tmp_path):
    from PIL import Image

    from navsim_wajepa.closed_loop.drive import PlannerSpec, run_closed_loop

    spec = _episode(world, RED_LIGHT)
    summary = run_closed_loop(tmp_path, world, spec.split, [PlannerSpec("expert", kind="expert")], [spec],
                              progress=False, image_size=(36, 64), picture_tags=["red_light", "obstacle"])
    record = json.loads((tmp_path / "results" / "synthetic_expert" / spec.name / "episode.json").read_text())
    with Image.open(tmp_path / "pictures" / "expert" / f"{spec.name}.gif") as gif:
        assert gif.n_frames == record["steps"] and gif.size[1] == 240 and gif.size[0] > 240
    assert summary["runs"]["expert"]["groups"]["red_light"]["n"] == 1
    assert "| expert (1 run) |" in (tmp_path / "closed_loop.md").read_text()


def test_a_study_folder_gives_its_wajepa_checkpoints_and_mlp_cells_as_planners(world, tmp_path):
    import torch

    from navsim_wajepa.closed_loop.drive import StudyMLPAgent, mlp_planner, study_planners
    from navsim_wajepa.eval.baselines import EgoStatusMLP
    from navsim_wajepa.study.protocol import StudySettings
    from navsim_wajepa.study.run import save_mlp

    settings = StudySettings.quick().with_overrides(stage2_steps=60).to_dict()  # its checkpoints' names below
    (tmp_path / "results.json").write_text(json.dumps({"settings": settings}))
    torch.manual_seed(0)
    mlp = EgoStatusMLP(hidden=16, state_dim=8 + 4 * 3)
    save_mlp(mlp, "status+history", tmp_path / "runs" / "ego_history_mlp" / "seed_1" / "mlp.pt")
    (tmp_path / "runs" / "blind" / "seed_0" / "checkpoints").mkdir(parents=True)
    (tmp_path / "runs" / "blind" / "seed_0" / "checkpoints" / "epoch=1-step=60.ckpt").write_bytes(b"")
    root, split, specs = study_planners(tmp_path)
    assert root == tmp_path / "world" and split == "study_test"
    by_label = {s.label: s for s in specs}
    assert set(by_label) == {"ego_history_mlp-seed1", "blind-seed0"}
    assert by_label["ego_history_mlp-seed1"].kind == "mlp"
    blind = by_label["blind-seed0"]
    assert blind.kind == "client" and "config.blind=true" in blind.overrides
    assert "config.future_objective=flow" in blind.overrides  # the study's blind, not the tiny preset's regression
    assert f"config.image_size=[{settings['image_size'][0]},{settings['image_size'][1]}]" in blind.overrides
    # the MLP plans from the ego status and history the client builds, as the study trained it
    sim = WorldSim(world, _episode(world, PEDESTRIAN), image_size=(36, 64))
    obs, info = sim.observation()
    plan = mlp_planner(tmp_path / "runs" / "ego_history_mlp" / "seed_1" / "mlp.pt")(obs, info)
    agent = StudyMLPAgent(tmp_path / "runs" / "ego_history_mlp" / "seed_1" / "mlp.pt")
    assert plan.shape == (8, 2) and np.isfinite(plan).all()
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(WorldSimError, match="could not be read"):
        StudyMLPAgent(tmp_path / "bad.pt")
    assert agent.inputs == "status+history"
    # a cell whose checkpoints stop short of the last Stage-2 step is refused, not driven at an earlier step
    (tmp_path / "runs" / "blind" / "seed_0" / "checkpoints" / "epoch=1-step=60.ckpt").rename(
        tmp_path / "runs" / "blind" / "seed_0" / "checkpoints" / "epoch=0-step=30.ckpt")
    with pytest.raises(WorldSimError, match=r"last Stage-2 step 60 .*epoch=0-step=30\.ckpt"):
        study_planners(tmp_path)
