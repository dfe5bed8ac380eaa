"""``wajepa doctor``: which pieces of the environment were found, in one report.

When something fails, the first question is which devkit, which versions, which data roots and
maps, which torch and CUDA, and whether the fast JPEG path is there. Each check is one line:
``ok``, ``missing`` (an optional piece, or an unset variable) or ``problem`` (set but unusable:
a data root that does not exist, a half-installed devkit). ``--json PATH`` also writes the checks
as JSON (atomically; an existing file only with ``--overwrite``); ``--strict`` exits 1 when any
check is a problem (for CI and cluster preflight scripts).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
from pathlib import Path
from typing import Dict, List, Optional

from . import __version__

OK, MISSING, PROBLEM = "ok", "missing", "problem"
DATA_ROOTS = ("OPENSCENE_DATA_ROOT", "NUPLAN_MAPS_ROOT", "NAVSIM_EXP_ROOT", "NAVSIM_DEVKIT_ROOT")


def _check(name: str, status: str, detail: str) -> Dict[str, str]:
    return {"check": name, "status": status, "detail": detail}


def _module_version(name: str) -> Optional[str]:
    """``name``'s distribution version without importing it (None when it is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return None


def package_checks() -> List[Dict[str, str]]:
    """This package, the devkits and the libraries the pipeline depends on."""
    from . import devkit

    checks = [_check("python", OK, f"{platform.python_version()} at {sys.executable}"),
              _check("navsim_wajepa", OK, f"{__version__} at {Path(__file__).parent}")]
    status = OK if devkit.HAVE_NAVSIM else (PROBLEM if devkit.DEVKIT_HALF_INSTALLED else MISSING)
    checks.append(_check("devkit", status, devkit.DEVKIT_STATUS))
    for name, distribution in (("navsim", "navsim"), ("nuplan", "nuplan-devkit")):
        where = devkit.package_path(name)
        version = _module_version(distribution)
        checks.append(_check(name, OK if where else MISSING,
                             f"{version or 'version unknown'} at {where}" if where else "not installed"))
    for name in ("numpy", "pytorch_lightning", "hydra-core", "omegaconf", "transformers"):
        checks.append(_library_check(name, IMPORTED_AS.get(name)))
    checks.append(_simplejpeg_check())
    return checks


# the libraries whose import the doctor tries (transformers is only looked up: its import takes seconds), by module
IMPORTED_AS = {"numpy": "numpy", "pytorch_lightning": "pytorch_lightning", "hydra-core": "hydra", "omegaconf": "omegaconf"}


def _library_check(distribution: str, module: Optional[str]) -> Dict[str, str]:
    """A library's version; with ``module``, also whether it imports: an installed library that fails to
    (hydra-core 1.2 on Python 3.11, say) is a problem, named with its error and the fix where one is known."""
    from .devkit import known_fix

    version = _module_version(distribution)
    if not version:
        return _check(distribution, MISSING, "not installed")
    if module is not None:
        try:
            importlib.import_module(module)
        except Exception as error:  # noqa: BLE001 - any failure of the import is what this check reports
            fix = known_fix(error)
            return _check(distribution, PROBLEM, f"{version}, but import {module} fails ({type(error).__name__}: "
                                                 f"{error})" + (f": {fix}" if fix else ""))
    return _check(distribution, OK, version)


def _simplejpeg_check() -> Dict[str, str]:
    try:
        import simplejpeg
    except ImportError as error:
        return _check("simplejpeg", MISSING, f"not importable ({error}): camera JPEGs are decoded by PIL, "
                                             "several times slower (docs/performance.md)")
    return _check("simplejpeg", OK, f"{getattr(simplejpeg, '__version__', 'version unknown')}: the fast JPEG path")


def torch_checks() -> List[Dict[str, str]]:
    """torch, CUDA and its devices."""
    try:
        import torch
    except ImportError as error:
        return [_check("torch", PROBLEM, f"not importable: {error}")]
    checks = [_check("torch", OK, f"{torch.__version__} at {Path(torch.__file__).parent}")]
    if not torch.cuda.is_available():
        built = torch.version.cuda
        checks.append(_check("cuda", MISSING, f"not available (torch built with CUDA {built})" if built
                             else "not available (a CPU build of torch)"))
        return checks
    devices = ", ".join(f"{i}: {torch.cuda.get_device_name(i)}" for i in range(torch.cuda.device_count()))
    checks.append(_check("cuda", OK, f"CUDA {torch.version.cuda}, cuDNN {torch.backends.cudnn.version()}, "
                                     f"bf16 {'yes' if torch.cuda.is_bf16_supported() else 'no'}; devices {devices}"))
    return checks


def data_checks(environ: Optional[Dict[str, str]] = None) -> List[Dict[str, str]]:
    """The data roots NAVSIM's configs read, and what is below them."""
    env = os.environ if environ is None else environ
    checks = []
    for name in DATA_ROOTS:
        value = env.get(name)
        if not value:
            checks.append(_check(name, MISSING, "not set"))
            continue
        root = Path(value)
        if not root.is_dir():
            checks.append(_check(name, PROBLEM, f"{root} is not a directory"))
            continue
        checks.append(_check(name, *_describe_root(name, root)))
    return checks


def _describe_root(name: str, root: Path):
    """(status, detail) of an existing data root: the sub-folders NAVSIM expects below it."""
    if name == "OPENSCENE_DATA_ROOT":
        logs, sensors = root / "navsim_logs", root / "sensor_blobs"
        splits = sorted(p.name for p in logs.iterdir() if p.is_dir()) if logs.is_dir() else []
        if not splits:
            return PROBLEM, f"{root}: no split folders under navsim_logs/"
        sensor_splits = sorted(p.name for p in sensors.iterdir() if p.is_dir()) if sensors.is_dir() else []
        return OK, f"{root}: navsim_logs splits {splits}; sensor_blobs splits {sensor_splits or 'none'}"
    if name == "NUPLAN_MAPS_ROOT":
        maps = sorted(p.parent.parent.name for p in root.glob("*/*/map.gpkg"))
        if not maps:
            return PROBLEM, f"{root}: no <location>/<version>/map.gpkg (nuPlan maps)"
        return OK, f"{root}: maps {maps}"
    return OK, str(root)


def agent_config_check() -> Dict[str, str]:
    try:
        from .agent.config import AGENT_CONFIG_DIR
    except ImportError as error:
        return _check("agent configs", PROBLEM, str(error))
    presets = sorted(p.stem for p in AGENT_CONFIG_DIR.glob("*.yaml"))
    return _check("agent configs", OK if presets else PROBLEM, f"{len(presets)} presets at {AGENT_CONFIG_DIR}")


def all_checks() -> List[Dict[str, str]]:
    return package_checks() + torch_checks() + data_checks() + [agent_config_check()]


def format_checks(checks: List[Dict[str, str]]) -> str:
    width = max(len(c["check"]) for c in checks)
    return "\n".join(f"{c['status']:<8} {c['check']:<{width}}  {c['detail']}" for c in checks)


def _json_target(path: Path, overwrite: bool) -> Optional[str]:
    """Why ``--json`` cannot write ``path`` (None when it can)."""
    if path.is_dir():
        return f"--json {path}: is a directory; give a file name"
    if not path.parent.is_dir():
        return f"--json {path}: its folder {path.parent} does not exist"
    if path.exists() and not overwrite:
        return f"--json {path}: exists; pass --overwrite to replace it"
    return None


def doctor_cli(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="wajepa doctor", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, default=None, help="also write the checks as JSON to this file")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    parser.add_argument("--strict", action="store_true", help="exit 1 when any check is a problem")
    args = parser.parse_args(argv)
    if args.json is not None:
        refusal = _json_target(args.json, args.overwrite)
        if refusal:
            parser.error(refusal)
    checks = all_checks()
    print(format_checks(checks))
    if args.json is not None:
        from .fileio import atomic_write_text

        atomic_write_text(args.json, json.dumps({"navsim_wajepa": __version__, "checks": checks}, indent=1) + "\n")
    problems = [c["check"] for c in checks if c["status"] == PROBLEM]
    if problems:
        print(f"\n{len(problems)} problem(s): {', '.join(problems)}")
    return 1 if args.strict and problems else 0


def version_line() -> str:
    """``wajepa --version``: the package and which devkit was found."""
    from . import devkit

    return f"navsim-wajepa {__version__} ({Path(__file__).parent})\ndevkit: {devkit.DEVKIT_STATUS}"
