"""Helpers of the fault-injection suite (imported by its tests as ``fault_helpers``; a module of its
own, not ``conftest``, whose name the tests folder above already uses)."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Sequence, Tuple


def run_wajepa_cli(argv: Sequence[str], capsys) -> Tuple[int, str, str]:
    """``wajepa ARGV`` in this process: (exit code, stdout, stderr). argparse's exits count as exit codes."""
    from navsim_wajepa.cli import main

    try:
        code = main(list(argv))
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 2
    captured = capsys.readouterr()
    return code, captured.out, captured.err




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
