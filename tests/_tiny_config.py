"""The tiny agent configuration every test builds on (``make_agent_config`` in ``conftest.py`` serves it as a
fixture; a module-level helper imports ``tiny_test_config`` from here, never from ``conftest``, whose module
name ``tests/faults/conftest.py`` shares).

The tiny preset has one definition, ``agent_configs/agent/wa_jepa_agent_tiny.yaml`` (read by
``navsim_wajepa.agent.config.tiny_agent_config``). Tests shrink it further, once here, so that a training step
takes milliseconds: 32x64 images, a predictor of width 32, a short warm-up and fast learning rates.
"""

from __future__ import annotations

from typing import Any, Dict

from navsim_wajepa.agent.config import WAJEPAAgentConfig, tiny_agent_config

TEST_SIZE: Dict[str, Any] = dict(
    image_size=(32, 64), predictor_width=32, warmup_steps=2, total_steps=50,
    lr_encoder=1e-3, lr_scene_projector=1e-3, lr_predictor=1e-3,
)


def tiny_test_config(**overrides: Any) -> WAJEPAAgentConfig:
    """The tiny preset at test size, with ``overrides`` on top."""
    return tiny_agent_config(**{**TEST_SIZE, **overrides})
