"""Fault table of ``wajepa doctor`` (and ``wajepa --version``): bad inputs, an output path naming an
input, an interrupted write, and the environments it exists to diagnose (a half-installed devkit,
data roots that are not what NAVSIM expects). Each row says what goes wrong and what the user sees."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from navsim_wajepa import doctor
from navsim_wajepa.cli import main as wajepa


def _run(argv, capsys):
    """(exit code, stdout + stderr) of ``wajepa doctor argv`` in this process."""
    try:
        code = doctor.doctor_cli(argv)
    except SystemExit as exit_:  # argparse's refusals
        code = exit_.code
    out = capsys.readouterr()
    return code, out.out + out.err


@pytest.fixture
def clean_roots(monkeypatch):
    for name in doctor.DATA_ROOTS:
        monkeypatch.delenv(name, raising=False)


# ------------------------------------------------------------------------------ bad inputs and outputs
@pytest.mark.parametrize("fault, argv, message", [
    ("an unknown flag", ["--jsn", "x.json"], "unrecognized arguments: --jsn"),
    ("--json in a folder that does not exist", ["--json", "{tmp}/nowhere/report.json"], "its folder {tmp}/nowhere does not exist"),
    ("--json naming a directory (a data root)", ["--json", "{tmp}"], "{tmp}: is a directory"),
])
def test_doctor_refuses_a_bad_argument_with_exit_2_naming_it(tmp_path, capsys, clean_roots, fault, argv, message):
    code, out = _run([a.format(tmp=tmp_path) for a in argv], capsys)
    assert code == 2, fault
    assert message.format(tmp=tmp_path) in out, fault


def test_doctor_does_not_replace_an_existing_file_unless_asked(tmp_path, capsys, clean_roots):
    """An output path naming an input (here a config file) is refused; with --overwrite it is replaced."""
    existing = tmp_path / "config.yaml"
    existing.write_text("data: keep me\n")
    code, out = _run(["--json", str(existing)], capsys)
    assert code == 2 and "exists; pass --overwrite" in out and existing.read_text() == "data: keep me\n"
    code, _ = _run(["--json", str(existing), "--overwrite"], capsys)
    assert code == 0 and json.loads(existing.read_text())["checks"]


def test_an_interrupted_json_write_leaves_the_old_file_and_no_temporary(tmp_path, capsys, clean_roots, monkeypatch):
    report = tmp_path / "doctor.json"
    report.write_text('{"old": true}\n')

    def interrupted(self, text, *args, **kwargs):
        Path.write_bytes(self, text[: len(text) // 2].encode())
        raise KeyboardInterrupt

    monkeypatch.setattr(Path, "write_text", interrupted)
    with pytest.raises(KeyboardInterrupt):
        doctor.doctor_cli(["--json", str(report), "--overwrite"])
    monkeypatch.undo()
    assert report.read_text() == '{"old": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["doctor.json"]


# ------------------------------------------------------------------------------ what it diagnoses
def test_a_data_root_that_is_not_a_directory_is_a_problem_and_strict_exits_1(tmp_path, capsys, clean_roots, monkeypatch):
    monkeypatch.setenv("OPENSCENE_DATA_ROOT", str(tmp_path / "missing"))
    code, out = _run([], capsys)
    assert code == 0 and "problem  OPENSCENE_DATA_ROOT" in out and f"{tmp_path / 'missing'} is not a directory" in out
    code, _ = _run(["--strict"], capsys)
    assert code == 1


def test_data_roots_without_what_navsim_expects_are_named(tmp_path, capsys, clean_roots, monkeypatch):
    (tmp_path / "openscene" / "navsim_logs" / "mini").mkdir(parents=True)
    (tmp_path / "maps").mkdir()
    monkeypatch.setenv("OPENSCENE_DATA_ROOT", str(tmp_path / "openscene"))
    monkeypatch.setenv("NUPLAN_MAPS_ROOT", str(tmp_path / "maps"))
    _, out = _run([], capsys)
    assert "navsim_logs splits ['mini']; sensor_blobs splits none" in out
    assert "problem  NUPLAN_MAPS_ROOT" in out and "no <location>/<version>/map.gpkg" in out
    (tmp_path / "maps" / "us-ma-boston" / "9.12.1817").mkdir(parents=True)
    (tmp_path / "maps" / "us-ma-boston" / "9.12.1817" / "map.gpkg").write_bytes(b"")
    _, out = _run([], capsys)
    assert "ok       NUPLAN_MAPS_ROOT" in out and "maps ['us-ma-boston']" in out


def test_doctor_reports_every_piece_and_writes_the_same_checks_as_json(tmp_path, capsys, clean_roots):
    code, out = _run(["--json", str(tmp_path / "doctor.json")], capsys)
    names = [c["check"] for c in json.loads((tmp_path / "doctor.json").read_text())["checks"]]
    assert code == 0
    for piece in ("devkit", "navsim", "nuplan", "torch", "cuda", "simplejpeg", "OPENSCENE_DATA_ROOT", "NUPLAN_MAPS_ROOT"):
        assert piece in names and piece in out


def _fake_half_installed_navsim(root: Path) -> Path:
    """A navsim package whose agents module needs nuplan, which is not installed."""
    (root / "navsim" / "agents").mkdir(parents=True)
    (root / "navsim" / "__init__.py").write_text("")
    (root / "navsim" / "agents" / "__init__.py").write_text("")
    (root / "navsim" / "agents" / "abstract_agent.py").write_text("import nuplan_not_installed_here.planning\n")
    return root


def _version_beside(fake: Path) -> subprocess.CompletedProcess:
    """``wajepa --version`` in a fresh process that finds the package ``fake`` holds before any other."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(fake)] + sys.path))
    env.pop("NAVSIM_WAJEPA_FORCE_STANDINS", None)
    result = subprocess.run([sys.executable, "-m", "navsim_wajepa.cli", "--version"], env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return result


def test_a_half_installed_devkit_is_named_with_its_import_error(tmp_path):
    fake = _fake_half_installed_navsim(tmp_path)
    result = _version_beside(fake)
    assert f"the navsim package at {fake / 'navsim'} failed to import" in result.stdout
    assert "No module named 'nuplan_not_installed_here'" in result.stdout
    assert "half-installed devkit" in result.stderr  # the warning logged at import of the devkit module


def test_version_says_which_devkit_was_found(capsys):
    from navsim_wajepa import devkit

    assert wajepa(["--version"]) == 0
    out = capsys.readouterr().out
    assert "navsim-wajepa" in out and f"devkit: {devkit.DEVKIT_STATUS}" in out
    assert devkit.DEVKIT_STATUS.startswith("NAVSIM found: version" if devkit.HAVE_NAVSIM else "stand-ins: ")


# ------------------------------------------------------------------------------ a NAVSIM environment on a newer Python
# the errors as Python 3.11 prints them with NAVSIM's pins (hydra-core 1.2.0; pytorch-lightning 2.2.1 beside setuptools 81)
HYDRA_12_ON_311 = ("mutable default <class 'hydra.conf.JobConf.JobConfig.OverrideDirname'> for field override_dirname "
                   "is not allowed: use default_factory")
NO_PKG_RESOURCES = "No module named 'pkg_resources'"


def test_the_newer_python_import_errors_are_given_their_fix_and_no_other_error_is():
    from navsim_wajepa.devkit import known_fix

    assert "pip install 'hydra-core>=1.3'" in known_fix(ValueError(HYDRA_12_ON_311))
    assert "pip install 'setuptools<81'" in known_fix(ModuleNotFoundError(NO_PKG_RESOURCES))
    assert known_fix(ModuleNotFoundError("No module named 'nuplan'")) is None
    assert known_fix(ValueError("mutable default <class 'list'> for field x is not allowed")) is None


def test_an_installed_hydra_that_does_not_import_is_a_problem_named_with_its_fix(capsys, clean_roots, monkeypatch):
    real_import = doctor.importlib.import_module

    def hydra_12_on_python_311(name, *args, **kwargs):
        if name == "hydra":
            raise ValueError(HYDRA_12_ON_311)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(doctor.importlib, "import_module", hydra_12_on_python_311)
    code, out = _run([], capsys)
    line = next(row for row in out.splitlines() if "hydra-core" in row)
    assert code == 0 and line.startswith("problem  hydra-core")
    assert f"import hydra fails (ValueError: {HYDRA_12_ON_311}): hydra-core 1.2" in line
    assert line.endswith("pip install 'hydra-core>=1.3'")
    code, _ = _run(["--strict"], capsys)
    assert code == 1


def test_a_devkit_that_needs_pkg_resources_is_named_with_the_setuptools_fix(tmp_path):
    fake = _fake_half_installed_navsim(tmp_path)
    (fake / "navsim" / "agents" / "abstract_agent.py").write_text(f"raise ModuleNotFoundError({NO_PKG_RESOURCES!r})\n")
    result = _version_beside(fake)
    assert f"failed to import (ModuleNotFoundError: {NO_PKG_RESOURCES}): setuptools 81 and newer" in result.stdout
    assert "pip install 'setuptools<81'" in result.stdout and "half-installed" not in result.stdout
