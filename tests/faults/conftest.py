"""The fault-injection suite: one table per command, each row a bad input, an output path naming an
input, or an interruption, and the outcome it must give (a named error with exit code 2 and no
file changed, or a documented skip that is counted and shown). The fixture ``run_wajepa`` runs a command as
``wajepa`` would (``fault_helpers``: also ``snapshot`` / ``assert_unchanged``, which prove that a
refused run changed nothing)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the shared writers of fixture files

from fault_helpers import run_wajepa_cli  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

# A fixed profile for CI: no deadline (a shared runner is slow), a bounded number of examples, and
# derandomised, so that a run is reproducible and the whole suite stays under two minutes.
settings.register_profile("ci", max_examples=25, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture
def run_wajepa(capsys):
    return lambda *argv: run_wajepa_cli([str(a) for a in argv], capsys)
