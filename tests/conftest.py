"""Shared fixtures: the tiny agent configuration every test builds on.

The tiny preset has one definition, ``agent_configs/agent/wa_jepa_agent_tiny.yaml``
(read by ``navsim_wajepa.agent.config.tiny_agent_config``). Tests shrink it further, once here,
so that a training step takes milliseconds: 32x64 images, a predictor of width 32, a short
warm-up and fast learning rates.
"""

from __future__ import annotations

from typing import Any, Callable, Dict

import pytest

from navsim_wajepa.agent.config import WAJEPAAgentConfig, tiny_agent_config

TEST_SIZE: Dict[str, Any] = dict(
    image_size=(32, 64), predictor_width=32, warmup_steps=2, total_steps=50,
    lr_encoder=1e-3, lr_scene_projector=1e-3, lr_predictor=1e-3,
)


def tiny_test_config(**overrides: Any) -> WAJEPAAgentConfig:
    """The tiny preset at test size, with ``overrides`` on top (``from conftest import tiny_test_config``
    where a module-level helper needs it)."""
    return tiny_agent_config(**{**TEST_SIZE, **overrides})


@pytest.fixture(scope="session")
def make_agent_config() -> Callable[..., WAJEPAAgentConfig]:
    """``make_agent_config(**overrides)``: the tiny preset at test size."""
    return tiny_test_config


@pytest.fixture(scope="session")
def quick_world(tmp_path_factory):
    """The world of ``wajepa study --quick`` (both splits), written once per test session; a study given a
    copy of it as ``<out>/world`` reuses it (its stamp matches)."""
    from navsim_wajepa.study.protocol import StudySettings
    from navsim_wajepa.study.run import write_study_world

    root = tmp_path_factory.mktemp("quick_study_world") / "world"
    write_study_world(root, StudySettings.quick(), progress=False)
    return root
