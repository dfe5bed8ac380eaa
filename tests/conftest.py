"""Shared fixtures: the tiny agent configuration every test builds on (defined in ``_tiny_config.py``) and
the ``--quick`` study world."""

from __future__ import annotations

from typing import Callable

import pytest
from _tiny_config import tiny_test_config

from navsim_wajepa.agent.config import WAJEPAAgentConfig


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
