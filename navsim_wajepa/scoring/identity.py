"""What determines a ``wajepa score`` folder's results (checkpoint, agent config, split, metric
cache, devkit commit, scorer overrides), and the check that every seed scored the whole split."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from ..fileio import atomic_write_text
from .errors import ScoringError
from .navsim_runner import is_agent_override
from .plan import FAILURES_FILE, IDENTITY_FILE, PARTIAL_FILE, SPLIT_TOKENS_FILE, SUBMISSION_FILE
from .score_csv import read_score_csv

logger = logging.getLogger(__name__)


def _file_identity(path: Optional[str]) -> Optional[Dict[str, Any]]:
    """Path, size, mtime and a SHA-256 of the first and last MiB: a changed checkpoint is noticed
    without reading gigabytes."""
    if not path:
        return None
    file = Path(path).expanduser()
    if not file.is_file():
        return {"path": str(path), "exists": False}
    stat = file.stat()
    digest = hashlib.sha256()
    with open(file, "rb") as handle:
        digest.update(handle.read(1 << 20))
        if stat.st_size > 2 << 20:
            handle.seek(-(1 << 20), 2)
            digest.update(handle.read())
    return {"path": str(file.resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns,
            "sha256_head_tail": digest.hexdigest()}


def _metric_cache_identity(path: str) -> Dict[str, Any]:
    """The metric cache's path and its metadata listing (NAVSIM's ``metadata/*.csv`` name every entry)."""
    metadata = Path(path) / "metadata"
    files = sorted(metadata.glob("*.csv")) if metadata.is_dir() else []
    digest = hashlib.sha256()
    for file in files:
        digest.update(file.name.encode())
        digest.update(file.read_bytes())
    return {"path": str(Path(path).resolve()), "metadata_files": len(files), "metadata_sha256": digest.hexdigest()}


def run_identity(cfg: Any, overrides: Sequence[str], split: str, protocol: str, metric_cache_path: Optional[str],
                 navsim_commit_id: Optional[str]) -> Dict[str, Any]:
    """What determines a ``wajepa score`` folder's trajectories and scores."""
    from omegaconf import OmegaConf

    agent = OmegaConf.to_container(cfg.agent, resolve=True) if "agent" in cfg else None
    return {
        "checkpoint": _file_identity(OmegaConf.select(cfg, "agent.checkpoint_path", default=None)),
        "agent": agent,
        "split": split,
        "protocol": protocol,
        "metric_cache": _metric_cache_identity(metric_cache_path) if metric_cache_path else None,
        "navsim_commit": navsim_commit_id,
        "scorer_overrides": sorted(o for o in overrides if not is_agent_override(o)),
    }


def identity_changes(old: Dict[str, Any], new: Dict[str, Any]) -> List[str]:
    """One line per top-level field that differs (the checkpoint's content, the agent config, ...)."""
    def short(value: Any) -> str:
        text = json.dumps(value, sort_keys=True, default=str)
        return text if len(text) <= 160 else text[:157] + "..."

    return [f"{key}: {short(old.get(key))} -> {short(new.get(key))}" for key in sorted(set(old) | set(new))
            if old.get(key) != new.get(key)]


def _has_results(out_dir: Path) -> bool:
    return any(out_dir.glob("seed_*/*.csv")) or any(out_dir.glob(f"seed_*/{SUBMISSION_FILE}")) or (out_dir / PARTIAL_FILE).is_file()


def check_identity(out_dir: Path, identity: Dict[str, Any], overwrite: bool, resume: bool) -> List[str]:
    """Compare ``out_dir``'s recorded identity with this run's; returns the changes it accepted.
    Without a record or with a differing one, earlier results are an error unless ``overwrite``
    (they are deleted and redone) or ``resume`` (they are kept, and the changes are recorded)."""
    path = out_dir / IDENTITY_FILE
    recorded = json.loads(path.read_text()) if path.is_file() else None
    changes = identity_changes(recorded, identity) if recorded is not None else ["no run_identity.json (an older run)"]
    if _has_results(out_dir) and (recorded is None or changes):
        if overwrite:
            for seed_folder in out_dir.glob("seed_*"):
                shutil.rmtree(seed_folder)
            for name in (PARTIAL_FILE, FAILURES_FILE, SPLIT_TOKENS_FILE):
                (out_dir / name).unlink(missing_ok=True)
            logger.warning("--overwrite: deleted the earlier results in %s (%s)", out_dir, "; ".join(changes))
            changes = []
        elif resume:
            logger.warning("--resume: keeping earlier results in %s although %s", out_dir, "; ".join(changes))
        else:
            raise ScoringError(
                f"{out_dir} holds results of another run; what changed: " + "; ".join(changes)
                + ". Pass --overwrite to delete them and score again, or --resume to keep them anyway")
    else:
        changes = []
    atomic_write_text(path, json.dumps(identity, indent=2, sort_keys=True, default=str) + "\n")
    return changes


def split_token_count(out_dir: Path) -> Optional[int]:
    record = Path(out_dir) / SPLIT_TOKENS_FILE
    return len(json.loads(record.read_text())["stage_one"]) if record.is_file() else None


def check_scored_tokens(out_dir: Path, csvs: Sequence[Path], allow_missing: bool) -> Optional[int]:
    """Every stage-one token of the split must have a row in every seed's CSV: NAVSIM's one-stage
    script silently scores only the tokens its metric cache holds. Returns the split's token count."""
    record = out_dir / SPLIT_TOKENS_FILE
    if not record.is_file():
        logger.warning("%s is missing (trajectories from an older run): the scored tokens are not checked", record)
        return None
    failures = json.loads((out_dir / FAILURES_FILE).read_text()) if (out_dir / FAILURES_FILE).is_file() else {}
    expected = set(json.loads(record.read_text())["stage_one"])
    for csv in csvs:
        scored = read_score_csv(str(csv)).tokens
        missing = sorted(expected - scored)
        if not missing:
            continue
        message = (f"{csv} scored {len(expected) - len(missing)} of the split's {len(expected)} tokens; missing, e.g. "
                   f"{missing[:3]}" + (f" ({sum(t in failures for t in missing)} of them failed to load)" if failures else "")
                   + ". Is the metric cache complete for this split? (rebuild it with run_metric_caching.py)")
        if not allow_missing:
            raise ScoringError(message + " Pass --allow-missing-tokens to summarise the subset anyway")
        logger.warning("SUBSET SCORED: %s", message)
    return len(expected)
