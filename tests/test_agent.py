"""The NAVSIM agent: builders, hydra composition, NAVSIM's loop shape, checkpoints, inference."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from _openscene_fixture import write_openscene_tree
from _tiny_config import tiny_test_config
from torch.utils.data import DataLoader

from navsim_wajepa.agent.agent import WAJEPAAgent
from navsim_wajepa.agent.config import WAJEPAAgentConfig
from navsim_wajepa.agent.normalization import ActionNormalizer, compute_action_stats
from navsim_wajepa.data.cameras import CAMERA_ORDER
from navsim_wajepa.devkit import SceneFilter, Trajectory, TrajectorySampling
from navsim_wajepa.devkit.scene_loading import OpenSceneLogs
from navsim_wajepa.devkit.training import (
    AgentLightningModule,
    SceneFeatureDataset,
    scene_entries,
    train_agent,
)
from navsim_wajepa.model.checkpoint import CheckpointError

SAMPLING = TrajectorySampling(time_horizon=4, interval_length=0.5)


def tiny_agent_config(**overrides) -> WAJEPAAgentConfig:
    base = dict(action_mean=[[2.0 * (i + 1), 0.0, 0.0] for i in range(8)], action_std=[3.0, 1.0, 0.2])
    return tiny_test_config(**{**base, **overrides})


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> OpenSceneLogs:
    root = tmp_path_factory.mktemp("openscene")
    write_openscene_tree(root, num_frames={"log_a": 16, "log_b": 14})
    return OpenSceneLogs.from_data_root(root, "mini", scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8,
                                                                               frame_interval=2))


def test_feature_builder_gives_uint8_history_cameras_in_view_order(logs):
    agent = WAJEPAAgent(SAMPLING, tiny_agent_config())
    token = logs.tokens[0]
    features = agent.get_feature_builders()[0].compute_features(logs.get_agent_input_from_token(token))
    assert features["cameras"].shape == (4, 4, 3, 32, 64) and features["cameras"].dtype == torch.uint8
    assert features["ego_state"].shape == (8,) and features["ego_state"].dtype == torch.float32
    assert features["history_actions"].shape == (4, 3) and features["history_actions"].dtype == torch.float32
    torch.testing.assert_close(features["history_actions"][-1], torch.zeros(3))
    assert tuple(agent.config.cameras) == CAMERA_ORDER == ("cam_l0", "cam_f0", "cam_r0", "cam_b0")
    # The fixture paints each camera its own colour: the stack follows the configured order.
    means = features["cameras"][:, -1].float().mean(dim=(1, 2, 3))
    assert len(set(means.round().tolist())) == 4


def test_training_and_eval_paths_give_the_same_features_despite_float64_vs_float32(logs):
    agent = WAJEPAAgent(SAMPLING, tiny_agent_config())
    token = logs.tokens[0]
    builder = agent.get_feature_builders()[0]
    eval_features = builder.compute_features(logs.get_agent_input_from_token(token))
    train_features = builder.compute_features(logs.get_scene_from_token(token).get_agent_input())
    for key in eval_features:
        assert eval_features[key].dtype == train_features[key].dtype
        torch.testing.assert_close(eval_features[key], train_features[key])


def test_target_builder_normalises_the_future_trajectory_and_keeps_future_frames(logs):
    cfg = tiny_agent_config()
    agent = WAJEPAAgent(SAMPLING, cfg)
    scene = logs.get_scene_from_token(logs.tokens[0])
    targets = agent.get_target_builders()[0].compute_targets(scene)
    expected = torch.as_tensor(scene.get_future_trajectory(8).poses, dtype=torch.float32)
    torch.testing.assert_close(targets["trajectory"], expected)
    norm = ActionNormalizer(cfg.action_mean, cfg.action_std)
    torch.testing.assert_close(norm.denormalize(targets["trajectory_normalized"]), expected, atol=1e-5, rtol=1e-5)
    assert targets["future_cameras"].shape == (4, 8, 3, 32, 64) and targets["future_cameras"].dtype == torch.uint8


def test_sensor_config_lists_history_and_future_frames_of_the_four_cameras_and_no_lidar():
    sensors = WAJEPAAgent(SAMPLING, tiny_agent_config()).get_sensor_config()
    for cam in CAMERA_ORDER:
        assert getattr(sensors, cam) == list(range(12))
    assert sensors.cam_l1 is False and sensors.lidar_pc is False
    inference_only = WAJEPAAgent(SAMPLING, tiny_agent_config(future_objective="none")).get_sensor_config()
    assert inference_only.cam_f0 == [0, 1, 2, 3]


def _dataset(logs, agent, cache_path=None):
    return SceneFeatureDataset(scene_entries(logs), agent.get_feature_builders(), agent.get_target_builders(),
                               cache_path=cache_path, progress=False)


def test_the_agent_constructs_and_plans_against_a_navsim_v1_1_shaped_abstract_agent(logs, monkeypatch):
    from navsim_wajepa.agent import agent as agent_module

    def v1_init(self, requires_scene: bool = False):  # NAVSIM v1.1: no trajectory_sampling argument
        torch.nn.Module.__init__(self)
        self.requires_scene = requires_scene

    monkeypatch.setattr(agent_module.AbstractAgent, "__init__", v1_init)
    monkeypatch.setattr(agent_module, "agent_init_takes_trajectory_sampling", lambda: False)
    agent = WAJEPAAgent(None, tiny_agent_config())  # a v1.1 yaml passes no trajectory_sampling
    assert agent._trajectory_sampling.num_poses == 8 and agent._trajectory_sampling.interval_length == 0.5
    trajectory = agent.compute_trajectory(logs.get_agent_input_from_token(logs.tokens[0]))
    assert trajectory.poses.shape == (8, 3)


def test_an_unknown_camera_is_named_before_any_checkpoint_is_read():
    with pytest.raises(ValueError, match=r"cameras: \['cam_x'\] not among NAVSIM's cameras"):
        tiny_agent_config(cameras=("cam_f0", "cam_x"))


def test_a_truncated_camera_jpeg_in_the_stage2_path_names_the_token_and_the_log(tmp_path):
    from navsim_wajepa.data.cameras import CameraImageError

    root = tmp_path / "openscene"
    write_openscene_tree(root, num_frames={"log_a": 14}, image_size=(72, 128))
    logs = OpenSceneLogs.from_data_root(root, "mini", scene_filter=SceneFilter(num_history_frames=4, num_future_frames=8,
                                                                               frame_interval=20))
    victim = sorted((root / "sensor_blobs" / "mini" / "log_a" / "CAM_F0").glob("*.jpg"))[3]  # a history frame
    victim.write_bytes(victim.read_bytes()[:-40])
    dataset = _dataset(logs, WAJEPAAgent(SAMPLING, tiny_agent_config(image_size=(32, 64))))
    with pytest.raises(CameraImageError, match=r"token [0-9a-f]{16} of log log_a: .*truncated") as error:
        dataset[0]
    assert victim.name in str(error.value)  # named by our reader, also where NAVSIM's Image.open names no file


@pytest.mark.parametrize("camera_cache", ["uint8", "jpeg"])
def test_navsim_shaped_training_loop_reduces_the_loss(logs, tmp_path, camera_cache):
    torch.manual_seed(0)
    trajectories = [np.asarray(logs.get_scene_from_token(t).get_future_trajectory(8).poses) for t in logs.tokens]
    stats = compute_action_stats(trajectories)
    agent = WAJEPAAgent(SAMPLING, tiny_agent_config(camera_cache=camera_cache, action_mean=stats["action_mean"],
                                                    action_std=stats["action_std"]))
    dataset = _dataset(logs, agent, cache_path=tmp_path / "cache")
    cached = sorted(p.name for p in (tmp_path / "cache").rglob("*.gz"))
    assert set(cached) == {"wa_jepa_feature.gz", "wa_jepa_target.gz"}
    module = AgentLightningModule(agent)
    opt = agent.get_optimizers()["optimizer"]
    loader = DataLoader(dataset, batch_size=2, shuffle=False)
    batch = next(iter(loader))
    if camera_cache == "jpeg":
        assert "cameras_jpeg" in batch[0] and "cameras" not in batch[0]
    agent.train()
    losses = []
    for _ in range(40):
        features, targets = batch  # NAVSIM's _step: forward(features), then compute_loss(...)
        loss = module.agent.compute_loss(features, targets, module.agent.forward(features))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.75 * np.mean(losses[:3]), losses


def test_lightning_fit_runs_navsims_callbacks_and_updates_the_ema_target(logs):
    agent = WAJEPAAgent(SAMPLING, tiny_agent_config())
    before = [p.clone() for p in agent.model.target_encoder.parameters()]
    module, trainer = train_agent(agent, _dataset(logs, agent), max_epochs=5, max_steps=3, batch_size=2,
                                    progress=False)
    assert trainer.global_step == 3
    moved = [not torch.equal(a, b) for a, b in zip(before, agent.model.target_encoder.parameters())]
    assert any(moved)


def test_the_validation_loss_is_a_function_of_the_weights_and_leaves_the_global_generator_alone(logs):
    agent = WAJEPAAgent(SAMPLING, tiny_agent_config())
    features, targets = next(iter(DataLoader(_dataset(logs, agent), batch_size=2, shuffle=False)))
    agent.eval()
    with torch.no_grad():
        state = torch.get_rng_state()
        first = agent.compute_loss(features, targets, agent.forward(features))
        assert torch.equal(torch.get_rng_state(), state)  # no draw from the global generator
        torch.manual_seed(123)  # whatever the global generator holds
        assert torch.equal(agent.compute_loss(features, targets, agent.forward(features)), first)
        agent.train()  # training draws from the global generator, as every other draw of a step
        state = torch.get_rng_state()
        agent.compute_loss(features, targets, agent.forward(features))
        assert not torch.equal(torch.get_rng_state(), state)


def _save_lightning_checkpoint(agent: WAJEPAAgent, path: Path) -> None:
    module = AgentLightningModule(agent)
    torch.save({"state_dict": module.state_dict(), "epoch": 0, "global_step": 1}, path)


def test_compute_trajectory_returns_eight_poses_and_survives_save_initialize(logs, tmp_path):
    cfg = tiny_agent_config()
    trained = WAJEPAAgent(SAMPLING, cfg)
    with torch.no_grad():  # move away from the adaLN-Zero start, whose output is constant
        for p in trained.parameters():
            p.add_(0.02 * torch.randn_like(p))
    ckpt = tmp_path / "epoch=0-step=1.ckpt"
    _save_lightning_checkpoint(trained, ckpt)
    agent_input = logs.get_agent_input_from_token(logs.tokens[1])
    expected = trained.compute_trajectory(agent_input)
    assert isinstance(expected, Trajectory) and expected.poses.shape == (8, 3)

    # Scoring with the yaml's default normalisation statistics still uses the trained ones:
    # they are buffers of the checkpoint.
    scoring_cfg = tiny_agent_config(action_mean=[0.0, 0.0, 0.0], action_std=[10.0, 2.0, 0.2])
    loaded = WAJEPAAgent(SAMPLING, scoring_cfg, checkpoint_path=str(ckpt))
    assert loaded.model.target_encoder is None  # inference does not build the EMA target
    assert loaded.get_sensor_config().cam_f0 == [0, 1, 2, 3]  # no future frames at inference
    loaded.initialize()
    np.testing.assert_allclose(loaded.compute_trajectory(agent_input).poses, expected.poses, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(loaded.normalizer.mean, trained.normalizer.mean)


def test_initialize_with_a_wrong_checkpoint_fails_and_names_the_keys(tmp_path):
    cfg = tiny_agent_config()
    other = WAJEPAAgent(SAMPLING, tiny_agent_config(predictor_width=64))
    ckpt = tmp_path / "other.ckpt"
    _save_lightning_checkpoint(other, ckpt)
    agent = WAJEPAAgent(SAMPLING, cfg, checkpoint_path=str(ckpt))
    with pytest.raises(CheckpointError, match="mis-shaped"):
        agent.initialize()
    (tmp_path / "garbage.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="garbage.ckpt"):
        WAJEPAAgent(SAMPLING, cfg, checkpoint_path=str(tmp_path / "garbage.ckpt")).initialize()


@pytest.mark.parametrize("bad", [0.0, float("nan")])
def test_normalisation_statistics_of_zero_or_nan_are_refused_where_they_enter(tmp_path, bad):
    with pytest.raises(ValueError, match=r"agent config: action_std\[1\]"):
        WAJEPAAgent(SAMPLING, tiny_agent_config(action_std=[1.0, bad, 0.2]))
    trained = WAJEPAAgent(SAMPLING, tiny_agent_config())
    trained.normalizer.std[3, 2] = bad  # a checkpoint written with broken statistics
    ckpt = tmp_path / "broken.ckpt"
    _save_lightning_checkpoint(trained, ckpt)
    with pytest.raises(ValueError, match=r"broken\.ckpt.*action_std\[3, 2\]"):
        WAJEPAAgent(SAMPLING, tiny_agent_config(), checkpoint_path=str(ckpt)).initialize()


def test_action_stats_validates_its_arguments_and_names_the_log_and_frame_of_bad_data(tmp_path, capsys):
    import pickle

    from navsim_wajepa.agent.normalization import action_stats_cli

    write_openscene_tree(tmp_path / "data", num_frames={"log_a": 20})
    logs_dir = tmp_path / "data" / "navsim_logs" / "mini"
    for flag, value in (("--num-poses", "-3"), ("--frame-interval", "0"), ("--num-history", "0")):
        with pytest.raises(SystemExit):
            action_stats_cli(["--logs", str(logs_dir), flag, value])
        assert f"{flag} must be a positive integer" in capsys.readouterr().err
    assert action_stats_cli(["--logs", str(logs_dir), "--num-poses", "100"]) == 1
    assert "the longest has 20" in capsys.readouterr().err
    log = logs_dir / "log_a.pkl"
    frames = pickle.loads(log.read_bytes())
    frames[7]["ego2global_translation"] = np.array([np.nan, 0.0, 0.0])
    frames[7]["ego2global"][0, 3] = np.nan
    log.write_bytes(pickle.dumps(frames))
    assert action_stats_cli(["--logs", str(logs_dir)]) == 1
    assert "log_a.pkl: non-finite ego pose at frame 7" in capsys.readouterr().err


def test_action_stats_says_when_it_clamps_the_std_of_a_stationary_log():
    stationary = [np.zeros((8, 3)) for _ in range(4)]
    stats = compute_action_stats(stationary)
    assert len(stats["clamped"]) == 24 and stats["action_std"][0] == [stats["min_std"]] * 3


def test_sample_trajectories_treats_seeds_as_a_batch_axis(logs):
    agent = WAJEPAAgent(SAMPLING, tiny_agent_config()).double()
    with torch.no_grad():
        for p in agent.parameters():
            p.add_(0.05 * torch.randn_like(p))
    builder = agent.get_feature_builders()[0]
    feats = [builder.compute_features(logs.get_agent_input_from_token(t)) for t in logs.tokens[:2]]
    batch = {k: torch.stack([f[k] for f in feats]) for k in feats[0]}
    batch = {k: v.double() if v.is_floating_point() else v for k, v in batch.items()}
    ten = agent.sample_trajectories(batch, list(range(10)))
    assert ten.shape == (2, 10, 8, 3)
    alone = agent.sample_trajectories(batch, [4])
    torch.testing.assert_close(alone[:, 0], ten[:, 4], rtol=1e-8, atol=1e-8)
    assert not torch.allclose(ten[:, 0], ten[:, 1])


def test_blind_agent_plans_the_same_whatever_its_cameras_show(logs):
    import copy
    import dataclasses

    agent = WAJEPAAgent(SAMPLING, tiny_agent_config(blind=True))
    with torch.no_grad():  # move away from the adaLN-Zero start, whose output ignores every input
        for p in agent.parameters():
            p.add_(0.05 * torch.randn_like(p))
    agent_input = logs.get_agent_input_from_token(logs.tokens[1])
    other = copy.copy(agent_input)
    other.cameras = [dataclasses.replace(cams, **{name: dataclasses.replace(getattr(cams, name), image=255 - getattr(cams, name).image)
                                                   for name in agent.config.cameras})
                     for cams in agent_input.cameras]
    a, b = agent.compute_trajectory(agent_input).poses, agent.compute_trajectory(other).poses
    np.testing.assert_array_equal(a, b)
    seeing = WAJEPAAgent(SAMPLING, tiny_agent_config(blind=False))
    seeing.load_state_dict(agent.state_dict())
    assert not np.allclose(seeing.compute_trajectory(agent_input).poses, seeing.compute_trajectory(other).poses)


def test_agent_composes_from_the_shipped_yaml_and_instantiates_like_navsim(tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    primary = tmp_path / "cfg"
    primary.mkdir()
    (primary / "main.yaml").write_text("defaults:\n  - agent: ???\n")
    overrides = ["agent=wa_jepa_agent", "agent.trajectory_sampling._target_=navsim_wajepa.devkit.TrajectorySampling",
                 "agent.config.encoder_arch=vit_tiny", "agent.config.image_size=[32,64]",
                 "agent.config.predictor_width=32", "agent.config.predictor_depth=1", "agent.config.predictor_heads=4",
                 "agent.config.activation_checkpointing=false"]
    with initialize_config_dir(str(primary), version_base=None):
        cfg = compose("main", overrides=overrides)
    agent = instantiate(cfg.agent)
    assert isinstance(agent, WAJEPAAgent)
    assert agent.config.future_objective == "flow" and agent.config.num_sampling_steps == 4
    assert agent.config.causal_context is False and agent.config.blind is False  # the paper's full joint attention
    assert agent.config.lr_encoder == 1e-5 and agent.config.lr_predictor == 1.5e-4
    assert agent._trajectory_sampling.num_poses == 8


@pytest.mark.parametrize("variant,field,value", [
    ("wa_jepa_agent_regression", "future_objective", "regression"),
    ("wa_jepa_agent_action_only", "stage2_design", "cascaded"),
    ("wa_jepa_agent_joint_no_future", "future_objective", "none"),
    ("wa_jepa_agent_tiny", "encoder_arch", "vit_tiny"),
    ("wa_jepa_agent_causal", "causal_context", True),
    ("wa_jepa_agent_blind", "blind", True),
    ("wa_jepa_agent_encoder_mae", "encoder_family", "mae"),
    ("wa_jepa_agent_encoder_siglip2", "encoder_family", "siglip2"),
    ("wa_jepa_agent_encoder_dinov3", "encoder_family", "dinov3"),
])
def test_every_ablation_variant_is_one_agent_config(tmp_path, variant, field, value):
    from hydra import compose, initialize_config_dir

    (tmp_path / "main.yaml").write_text("defaults:\n  - agent: ???\n")
    with initialize_config_dir(str(tmp_path), version_base=None):
        cfg = compose("main", overrides=[f"agent={variant}"])
    assert cfg.agent.config[field] == value
    assert cfg.agent._target_ == "navsim_wajepa.agent.agent.WAJEPAAgent"


def test_full_size_default_agent_builds_on_the_meta_device():
    with torch.device("meta"):
        agent = WAJEPAAgent(SAMPLING, WAJEPAAgentConfig(), checkpoint_path="unused-at-construction.ckpt")
    encoder = sum(p.numel() for p in agent.model.encoder.backbone.parameters())
    total = sum(p.numel() for p in agent.parameters())
    assert encoder == 303_885_312
    assert agent.model.target_encoder is None
    assert 600_000_000 < total < 700_000_000, total


def test_optimizer_uses_the_papers_learning_rates_and_weight_decay():
    agent = WAJEPAAgent(SAMPLING, WAJEPAAgentConfig(encoder_arch="vit_tiny", image_size=(32, 64), predictor_width=32,
                                                    predictor_depth=1, predictor_heads=4))
    opt = agent.get_optimizers()["optimizer"]
    lrs = {g["name"]: (g["initial_lr"], g["weight_decay"]) for g in opt.param_groups}
    assert lrs["encoder"] == (1e-5, 0.04) and lrs["scene_projector"] == (1e-4, 0.04)
    assert lrs["predictor"] == (1.5e-4, 0.04) and lrs["encoder_no_decay"][1] == 0.0


@pytest.mark.parametrize("overrides,stage1_source", [
    ({}, "predictor"),
    ({"causal_context": True}, "predictor"),
    ({"future_objective": "regression"}, "predictor"),
    ({"stage2_design": "cascaded"}, "cascade_future"),  # the separate future predictor is Stage 1's
    ({"stage2_design": "cascaded", "future_objective": "none"}, None),  # action only: the encoders alone
])
def test_a_stage1_checkpoint_initialises_every_stage2_design(tmp_path, overrides, stage1_source):
    import dataclasses

    from navsim_wajepa.model.wajepa import WAJEPA

    agent_cfg = tiny_agent_config(**overrides)
    model_cfg = agent_cfg.model_config()
    stage1_cfg = dataclasses.replace(model_cfg, stage=1, stage2_design="joint", future_objective=(
        "flow" if model_cfg.future_objective == "none" else model_cfg.future_objective))
    torch.manual_seed(1)
    stage1 = WAJEPA(stage1_cfg)
    with torch.no_grad():
        for p in stage1.parameters():
            p.add_(torch.randn_like(p))
    ckpt = tmp_path / "stage1.ckpt"
    torch.save({"state_dict": {f"model.{k}": v for k, v in stage1.state_dict().items()}}, ckpt)
    agent = WAJEPAAgent(SAMPLING, dataclasses.replace(agent_cfg, stage1_checkpoint=str(ckpt)))
    torch.testing.assert_close(agent.model.encoder.backbone.blocks[0].attn.qkv.weight,
                               stage1.encoder.backbone.blocks[0].attn.qkv.weight)
    if agent.model.target_encoder is not None:  # built only when Stage 2 has a future objective
        torch.testing.assert_close(agent.model.target_encoder.patch_embed.proj.weight,
                                   stage1.target_encoder.patch_embed.proj.weight)
    if stage1_source is not None:
        loaded = getattr(agent.model, stage1_source)
        torch.testing.assert_close(loaded.blocks[0].future.qkv.weight, stage1.predictor.blocks[0].future.qkv.weight)
        torch.testing.assert_close(loaded.scene_projector.weight, stage1.predictor.scene_projector.weight)
