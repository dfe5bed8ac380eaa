"""The fault-injection suite: one table per command, each row a bad input, an output path naming an
input, or an interruption, and the outcome it must give (a named error with exit code 2 and no
file changed, or a documented skip that is counted and shown). ``run_wajepa`` runs a command as
``wajepa`` would; ``snapshot`` / ``assert_unchanged`` prove that a refused run changed nothing."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the shared writers of fixture files

from hypothesis import HealthCheck, settings  # noqa: E402

# A fixed profile for CI: no deadline (a shared runner is slow), a bounded number of examples, and
# derandomised, so that a run is reproducible and the whole suite stays under two minutes.
settings.register_profile("ci", max_examples=25, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def run_wajepa_cli(argv: Sequence[str], capsys) -> Tuple[int, str, str]:
    """``wajepa ARGV`` in this process: (exit code, stdout, stderr). argparse's exits count as exit codes."""
    from navsim_wajepa.cli import main

    try:
        code = main(list(argv))
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 2
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture
def run_wajepa(capsys):
    return lambda *argv: run_wajepa_cli([str(a) for a in argv], capsys)


def snapshot(paths: Sequence[Path]) -> Dict[str, Tuple[bytes, int]]:
    """The bytes and modification time of every file under ``paths``."""
    found: Dict[str, Tuple[bytes, int]] = {}
    for root in paths:
        root = Path(root)
        files: List[Path] = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for f in files:
            found[str(f)] = (f.read_bytes(), f.stat().st_mtime_ns)
    return found


def assert_unchanged(before: Dict[str, Tuple[bytes, int]], paths: Sequence[Path]) -> None:
    after = snapshot(paths)
    assert after == before, f"files changed: {sorted(set(after.items()) ^ set(before.items()))[:3]}"
