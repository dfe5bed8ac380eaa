"""One source of truth for the agent's configuration: the dataclasses, and yamls that restate
only the defaults (wa_jepa_agent) or only what they change (every other preset)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from navsim_wajepa.agent.config import (
    AGENT_CONFIG_DIR,
    WAJEPAAgentConfig,
    agent_preset_overrides,
    tiny_agent_config,
)
from navsim_wajepa.model.wajepa import WAJEPAConfig

PRESETS = sorted(path.stem for path in AGENT_CONFIG_DIR.glob("*.yaml"))
DEFAULTS = WAJEPAAgentConfig()
SETTABLE = {f.name for f in dataclasses.fields(WAJEPAAgentConfig) if f.init}


def _comparable(value):
    return list(value) if isinstance(value, tuple) else value


def resolved_preset(name: str) -> dict:
    """Every settable field of a preset: the defaults, then each yaml of its chain."""
    raw = OmegaConf.load(AGENT_CONFIG_DIR / f"{name}.yaml")
    base = ({f: getattr(DEFAULTS, f) for f in SETTABLE} if name == "wa_jepa_agent"
            else resolved_preset(list(raw.defaults)[0]))
    return {**base, **agent_preset_overrides(name)}


def test_every_preset_is_found():
    assert "wa_jepa_agent" in PRESETS and "wa_jepa_agent_tiny" in PRESETS and len(PRESETS) >= 10


def test_the_default_yaml_restates_the_dataclass_defaults_exactly():
    block = agent_preset_overrides("wa_jepa_agent")
    assert set(block) <= SETTABLE, sorted(set(block) - SETTABLE)
    # compared as the dataclass resolves them (cameras: null is the default camera list)
    differing = {key: (value, getattr(DEFAULTS, key)) for key, value in block.items()
                 if _comparable(getattr(WAJEPAAgentConfig(**{key: value}), key)) != _comparable(getattr(DEFAULTS, key))}
    assert differing == {}


@pytest.mark.parametrize("preset", [p for p in PRESETS if p != "wa_jepa_agent"])
def test_every_other_preset_sets_only_what_it_changes(preset):
    raw = OmegaConf.load(AGENT_CONFIG_DIR / f"{preset}.yaml")
    assert list(raw.defaults)[0] in ("wa_jepa_agent", "wa_jepa_agent_tiny"), "a preset extends another one"
    block = agent_preset_overrides(preset)
    assert set(block) <= SETTABLE, sorted(set(block) - SETTABLE)
    parent = resolved_preset(list(raw.defaults)[0])
    restated = [key for key, value in block.items()
                if value != "???" and _comparable(value) == _comparable(parent[key])]
    assert restated == []


def test_every_model_field_is_an_agent_field_with_the_same_default():
    model_defaults = WAJEPAConfig()
    for f in dataclasses.fields(WAJEPAConfig):
        if f.name in ("stage", "masking"):  # the agent is Stage 2 with Full-mask
            continue
        assert getattr(DEFAULTS, f.name) == getattr(model_defaults, f.name), f.name


def test_derived_model_fields_cannot_be_set_on_the_agent():
    for name in ("stage", "num_cameras", "masking", "encoder_config_path", "action_dim", "ego_state_dim"):
        with pytest.raises(ValueError, match=f"{name} cannot be set"):
            WAJEPAAgentConfig(**{name: 1})
    config = WAJEPAAgentConfig(cameras=("cam_f0", "cam_b0"))
    model = config.model_config()
    assert type(model) is WAJEPAConfig
    assert (model.stage, model.num_cameras, model.masking.strategy) == (2, 2, "full")


def test_an_ablation_is_one_override_that_reaches_the_model():
    for field, value in (("stage2_design", "cascaded"), ("future_objective", "regression"),
                         ("causal_context", True), ("num_sampling_steps", 8), ("lambda_future", 0.5)):
        assert getattr(WAJEPAAgentConfig(**{field: value}).model_config(), field) == value


def test_the_tiny_preset_is_read_from_its_yaml():
    config = tiny_agent_config(seed=3)
    raw = agent_preset_overrides("wa_jepa_agent_tiny")
    assert config.encoder_arch == raw["encoder_arch"] == "vit_tiny"
    assert list(config.image_size) == raw["image_size"] and config.seed == 3
    assert config.activation_checkpointing is False
    # the toy scale's evidenced departure from the paper (docs/study.md, "The cameras under regression")
    assert config.future_objective == raw["future_objective"] == "regression"
    assert WAJEPAAgentConfig().future_objective == "flow"  # the paper's full-size default stays flow


def test_stage1_tiny_yaml_agrees_with_the_tiny_agent_preset():
    import navsim_wajepa.configs

    stage1_dir = Path(navsim_wajepa.configs.__file__).parent
    stage1 = OmegaConf.to_container(OmegaConf.load(stage1_dir / "pretrain_tiny.yaml").model)
    tiny = agent_preset_overrides("wa_jepa_agent_tiny")
    shared = set(stage1) & set(tiny)
    assert {"encoder_arch", "predictor_width", "predictor_depth", "predictor_heads", "future_objective"} <= shared
    assert {key: stage1[key] for key in shared} == {key: tiny[key] for key in shared}


def test_num_action_steps_must_match_the_trajectory_sampling():
    from navsim_wajepa.agent.agent import WAJEPAAgent
    from navsim_wajepa.devkit import TrajectorySampling

    with pytest.raises(ValueError, match="num_action_steps=8 but trajectory_sampling has 6"):
        WAJEPAAgent(TrajectorySampling(num_poses=6, interval_length=0.5), tiny_agent_config())


def test_num_cameras_is_refused_with_a_message_that_says_to_set_cameras():
    with pytest.raises(ValueError, match=r"num_cameras cannot be set.*set cameras, e.g. agent.config.cameras="):
        WAJEPAAgentConfig(num_cameras=3)


def test_every_camera_default_is_the_one_constant():
    import inspect

    from navsim_wajepa.data.cameras import CAMERA_ORDER, stack_cameras
    from navsim_wajepa.data.clips import ClipIndex
    from navsim_wajepa.devkit import MODEL_CAMERA_ORDER as exported
    from navsim_wajepa.devkit.scene_loading import default_sensor_config
    from navsim_wajepa.model.predictor_config import PredictorConfig
    from navsim_wajepa.vehicle import MODEL_CAMERA_ORDER

    assert exported is CAMERA_ORDER is MODEL_CAMERA_ORDER
    assert DEFAULTS.cameras == MODEL_CAMERA_ORDER and WAJEPAAgentConfig(cameras=None).cameras == MODEL_CAMERA_ORDER
    assert WAJEPAConfig().num_cameras == PredictorConfig().num_cameras == len(MODEL_CAMERA_ORDER)
    for function, name in ((ClipIndex.__init__, "camera_names"), (stack_cameras, "camera_names"),
                           (default_sensor_config, "camera_names")):
        assert inspect.signature(function).parameters[name].default is MODEL_CAMERA_ORDER, function
    sensors = default_sensor_config()
    assert [name for name in MODEL_CAMERA_ORDER if getattr(sensors, name)] == list(MODEL_CAMERA_ORDER)
    # the yamls do not restate the list: null is the constant
    assert agent_preset_overrides("wa_jepa_agent")["cameras"] is None
    import navsim_wajepa.configs

    stage1 = OmegaConf.load(Path(navsim_wajepa.configs.__file__).parent / "pretrain.yaml")
    assert stage1.data.cameras is None


@pytest.mark.parametrize("cameras, message", [
    (("cam_f0", "cam_f0"), "listed more than once"), (("cam_x",), "not among NAVSIM's cameras"),
    ((), "none given"), ("cam_f0", "got the string"),
])
def test_a_bad_camera_list_is_an_error_naming_the_field(cameras, message):
    with pytest.raises(ValueError, match=f"agent config cameras: .*{message}|agent config cameras: {message}"):
        WAJEPAAgentConfig(cameras=cameras)
