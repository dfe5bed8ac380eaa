"""The package's layout keeps its promises: no import cycle, no private name imported across
modules, no source module over 600 lines (``scripts/layout_report.py`` prints the details)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_layout_report_finds_no_cycle_no_private_import_and_no_oversized_module():
    result = subprocess.run([sys.executable, str(ROOT / "scripts" / "layout_report.py"), "--check"],
                            capture_output=True, text=True)
    report = result.stdout
    assert "## package dependencies" in report and "navsim_wajepa.devkit" in report
    assert result.returncode == 0, report


def test_layout_report_flags_a_cycle(tmp_path, monkeypatch):
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import layout_report
    finally:
        sys.path.pop(0)
    assert layout_report.find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert layout_report.find_cycles({"a": {"b"}, "b": set()}) == []
