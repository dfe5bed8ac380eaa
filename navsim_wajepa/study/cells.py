"""The study's cells: one (planner, training seed) pair, or one Stage-1 run, trained and measured once.

A cell is the unit a stopped study resumes at. It lives in ``runs/<name>/`` under the study's output
folder and is *done* when its record ``cell.json`` is there; the record is written last and
atomically, after the cell's arrays (``cell.npz``: its predictions on the held-out scenes), so a
killed study leaves either a whole cell or a cell without a record, which ``--resume`` redoes from
the start, or, for a WA-JEPA or Stage-1 cell that wrote a resume point (``resume.ckpt``: ``resume.py``)
with the same settings, goes on from there. Nothing of a done cell is recomputed.

Every record carries the fingerprint of the study's settings (everything in ``StudySettings`` but the
list of planners and training seeds, which only choose *which* cells run). Resuming with other settings
that a done cell reads is an error that names the differences, never a silent mix of two protocols; the
settings a kind of cell never reads (``protocol.SETTINGS_NOT_READ``) may differ, so a done cell can also
be copied into another study folder of the same world and is taken as done there.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
from pathlib import Path
from typing import Any, Callable, Collection, Dict, List, Mapping, Optional

import numpy as np

from ..fileio import atomic_path, atomic_write_text

RECORD, ARRAYS, STARTED, RESUME = "cell.json", "cell.npz", "cell.started", "resume.ckpt"
# settings that pick which cells run, not what a cell computes
NOT_FINGERPRINTED = ("planners", "training_seeds")
# settings added after studies were run, left out of the fingerprint at the value that reproduces what
# those studies computed, so that their folders still resume
ADDED_LATER = {"open_loop_noise": "shared"}
# keys that the agent settings of older records carry although no cell read them (the study sets the image size and
# the cosine horizon itself, from ``image_size`` and ``stage2_steps``), with the values they carried: a record or
# resume point of that form is one of these settings, so that those folders still resume
DROPPED_AGENT_KEYS = {"image_size": [64, 128], "total_steps": 2000}


class StudyStateError(RuntimeError):
    """The output folder holds a study that this one must not silently extend or replace."""


def settings_fingerprint(settings: Mapping[str, Any]) -> Dict[str, Any]:
    """The settings a cell's result depends on, as a plain JSON-able dict."""
    plain = json.loads(json.dumps(dict(settings), default=list))
    return {k: v for k, v in plain.items() if k not in NOT_FINGERPRINTED and not (k in ADDED_LATER and v == ADDED_LATER[k])}


def legacy_form(fingerprint: Mapping[str, Any]) -> Dict[str, Any]:
    """``fingerprint`` as older records wrote it: its agent settings with ``DROPPED_AGENT_KEYS`` put back."""
    agent = fingerprint.get("agent")
    if not isinstance(agent, dict) or set(agent) & set(DROPPED_AGENT_KEYS):
        return dict(fingerprint)
    return {**fingerprint, "agent": {**agent, **DROPPED_AGENT_KEYS}}


def _has_dropped_keys(fingerprint: Mapping[str, Any]) -> bool:
    agent = fingerprint.get("agent")
    return isinstance(agent, dict) and bool(set(agent) & set(DROPPED_AGENT_KEYS))


def fingerprint_digest(fingerprint: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()[:16]


def differences(saved: Mapping[str, Any], wanted: Mapping[str, Any]) -> List[str]:
    """``key: saved -> wanted`` for every setting that differs."""
    keys = sorted(set(saved) | set(wanted))
    return [f"{k}: {saved.get(k)!r} -> {wanted.get(k)!r}" for k in keys if saved.get(k) != wanted.get(k)]


def _read_by(fingerprint: Mapping[str, Any], not_read: Collection[str]) -> Dict[str, Any]:
    """The part of ``fingerprint`` a cell that never reads ``not_read`` depends on."""
    skipped = set(not_read)
    return {k: v for k, v in fingerprint.items() if k not in skipped}


class CellStore:
    """The cells of one study under ``runs_dir``, all with one settings fingerprint."""

    def __init__(self, runs_dir: Path, fingerprint: Mapping[str, Any],
                 not_read: Optional[Callable[[str], Collection[str]]] = None):
        """``not_read(name)``: the settings cell ``name`` never reads (default: none; it reads them all)."""
        self.runs = Path(runs_dir)
        self.fingerprint = dict(fingerprint)
        self.digest = fingerprint_digest(self.fingerprint)
        # the digests a record or resume point of these settings may carry: this one, and the older records' form
        self.legacy = legacy_form(self.fingerprint)
        self.digests = {self.digest, fingerprint_digest(self.legacy)}
        self.not_read = not_read or (lambda name: ())

    def folder(self, name: str) -> Path:
        return self.runs / name

    def done_names(self) -> List[str]:
        return sorted(str(p.parent.relative_to(self.runs)) for p in self.runs.rglob(RECORD)) if self.runs.is_dir() else []

    def check_compatible(self) -> None:
        """Refuse a folder whose done cells were computed with other settings."""
        for name in self.done_names():
            path = self.folder(name) / RECORD
            saved = json.loads(path.read_text())
            if saved.get("cell") != name:
                raise StudyStateError(f"{path}: 'cell' is {saved.get('cell')!r} but the record is in the folder of cell "
                                      f"{name!r}; a record copied from another cell is not this one's result")
            recorded = saved.get("fingerprint")
            if isinstance(recorded, dict) and fingerprint_digest(recorded) != saved.get("fingerprint_digest"):
                raise StudyStateError(f"{path}: 'fingerprint_digest' is {saved.get('fingerprint_digest')!r} but its "
                                      f"'fingerprint' hashes to {fingerprint_digest(recorded)!r}; the record contradicts "
                                      "itself (edited?), so neither says which settings computed it")
            if saved.get("fingerprint_digest") in self.digests:
                continue
            recorded = recorded if isinstance(recorded, dict) else {}
            wanted = self.legacy if _has_dropped_keys(recorded) else self.fingerprint
            diff = differences(_read_by(recorded, self.not_read(name)), _read_by(wanted, self.not_read(name)))
            if diff or not recorded:
                raise StudyStateError(
                    f"{self.folder(name) / RECORD} was computed with other study settings ({'; '.join(diff) or 'unknown'}): "
                    "resume with the settings it was run with, or use another --out")

    def is_done(self, name: str) -> bool:
        return (self.folder(name) / RECORD).is_file()

    def was_started(self, name: str) -> bool:
        return (self.folder(name) / STARTED).is_file() and not self.is_done(name)

    def resume_point(self, name: str) -> Optional[Path]:
        """The resume point (``resume.py``) an interrupted attempt at cell ``name`` left, if that attempt ran
        with this study's settings (its marker records their digest); else None."""
        marker, point = self.folder(name) / STARTED, self.folder(name) / RESUME
        if not (self.was_started(name) and point.is_file()):
            return None
        try:
            started = json.loads(marker.read_text())
        except (OSError, ValueError):
            return None
        return point if isinstance(started, dict) and started.get("fingerprint_digest") in self.digests else None

    def start(self, name: str, resume: bool = False) -> Path:
        """A clean folder for a cell about to run (what an interrupted attempt left is the study's own and
        is removed), with a marker saying it is running; with ``resume``, the folder of the interrupted
        attempt whose ``resume_point`` the cell goes on from, kept as it is."""
        folder = self.folder(name)
        if self.is_done(name):
            raise StudyStateError(f"cell {name} is already done ({folder / RECORD}); it is never recomputed")
        if resume and self.resume_point(name) is None:
            raise StudyStateError(f"cell {name}: no resume point of these settings in {folder}")
        if not resume:
            if folder.exists():
                shutil.rmtree(folder)
            folder.mkdir(parents=True)
        atomic_write_text(folder / STARTED, json.dumps({"cell": name, "fingerprint_digest": self.digest}) + "\n")
        return folder

    def finish(self, name: str, record: Mapping[str, Any], arrays: Optional[Mapping[str, np.ndarray]] = None) -> None:
        """Write the cell's arrays, then its record (the record makes it done)."""
        folder = self.folder(name)
        if arrays:
            buffer = io.BytesIO()
            np.savez(buffer, **{k: np.asarray(v) for k, v in arrays.items()})
            with atomic_path(folder / ARRAYS) as tmp:
                tmp.write_bytes(buffer.getvalue())
        full = {"cell": name, "fingerprint_digest": self.digest, "fingerprint": self.fingerprint, **record}
        atomic_write_text(folder / RECORD, json.dumps(full, indent=1, default=_json_default) + "\n")
        (folder / STARTED).unlink(missing_ok=True)
        (folder / RESUME).unlink(missing_ok=True)  # the cell is done: its final checkpoint is all that is kept

    def read(self, name: str) -> Dict[str, Any]:
        return json.loads((self.folder(name) / RECORD).read_text())

    def resolve(self, name: str, recorded: str) -> Path:
        """A path that cell ``name`` recorded (e.g. its checkpoint), in this folder: a record keeps the absolute
        path of where it ran, and a study folder that was moved, or a cell copied from another study, has the
        file under its own ``runs/<name>/``."""
        path = Path(recorded)
        parts = path.parts
        cell = tuple(Path(name).parts)
        for i in range(len(parts) - len(cell), -1, -1):
            if parts[i:i + len(cell)] == cell:
                here = self.folder(name).joinpath(*parts[i + len(cell):])
                if here.exists() or not path.exists():
                    return here
                break
        return path

    def arrays(self, name: str) -> Dict[str, np.ndarray]:
        path = self.folder(name) / ARRAYS
        if not path.is_file():
            return {}
        with np.load(path, allow_pickle=False) as data:  # plain arrays only: no object pickles
            return {k: data[k] for k in data.files}


def _json_default(value: Any):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable in a study cell record: {type(value).__name__}")


__all__ = ["CellStore", "StudyStateError", "settings_fingerprint", "differences", "RECORD", "ARRAYS", "STARTED", "RESUME"]
