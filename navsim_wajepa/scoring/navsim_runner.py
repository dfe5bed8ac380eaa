"""NAVSIM's side of ``wajepa score``: its hydra configs (composed in-process by name), the
overrides of one scoring run, its scoring mains (run as subprocesses), the installed commit and
the metric cache. Nothing here imports ``navsim``: types come through ``navsim_wajepa.devkit``.
"""

from __future__ import annotations

import json
import logging
import re
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence

from .. import devkit
from ..fileio import atomic_write_text
from .errors import ScoringError
from .plan import SPLIT_TOKENS_FILE
from .score_csv import ALL_SUMMARY_TOKENS

logger = logging.getLogger(__name__)

# NAVSIM @ 359c7f7: the scoring config both scoring mains use, and the mains themselves.
NAVSIM_SCORING_CONFIG_MODULE = "navsim.planning.script.config.pdm_scoring"
NAVSIM_SCORING_CONFIG_NAME = "default_run_pdm_score"
NAVSIM_MAIN_MODULES: Dict[str, str] = {
    "one-stage": "navsim.planning.script.run_pdm_score_one_stage",
    "two-stage": "navsim.planning.script.run_pdm_score",
    # NAVSIM v1.1 (another environment): the same file name computes v1 PDMS with the same config name
    "v1": "navsim.planning.script.run_pdm_score",
}
PROTOCOLS = tuple(NAVSIM_MAIN_MODULES)
EPDMS_FIX_COMMIT = "359c7f7"  # "Fix human filter bug (Issue #151)": EPDMS from here on, EPDMS* before
REPLAY_AGENT_TARGET = "navsim_wajepa.scoring.replay.PrecomputedTrajectoryAgent"


_OVERRIDE_KEY = re.compile(r"^[~+]{0,2}([A-Za-z_][\w./@-]*)")


def override_key(override: str) -> str:
    """The config key of a hydra override (``+agent.x=1`` -> ``agent.x``; ``~agent`` -> ``agent``)."""
    match = _OVERRIDE_KEY.match(override)
    if not match:
        raise ValueError(f"not a hydra override: {override!r} (expected key=value)")
    return match.group(1)


def is_agent_override(override: str) -> bool:
    key = override_key(override)
    return key == "agent" or key.startswith("agent.") or key.startswith("agent@")


def _quoted(value: str) -> str:
    if "'" in value or "\\" in value:
        raise ScoringError(f"path {value!r} contains a quote or backslash, which hydra overrides cannot carry")
    return f"'{value}'"


def scoring_overrides(
    user_overrides: Sequence[str],
    submission_path: Path,
    output_dir: Path,
    filter_off: bool = False,
) -> List[str]:
    """The overrides of one NAVSIM scoring run: the user's NAVSIM overrides (split, metric
    cache, worker, traffic agents, scorer, paths, ...) without the ``agent`` ones, then the
    precomputed-trajectory agent (on top of NAVSIM's own ``constant_velocity_agent`` entry, whose
    ``trajectory_sampling`` it keeps) and the seed's output folder."""
    replaced = {"output_dir"} | ({"scorer.config.human_penalty_filter"} if filter_off else set())
    kept = [o for o in user_overrides if not is_agent_override(o) and override_key(o) not in replaced]
    keys = {override_key(o) for o in kept}
    extra = [
        "agent=constant_velocity_agent",
        f"agent._target_={REPLAY_AGENT_TARGET}",
        f"+agent.submission_path={_quoted(str(Path(submission_path).resolve()))}",
        f"output_dir={_quoted(str(Path(output_dir).resolve()))}",
    ]
    if "experiment_name" not in keys:
        extra.append("experiment_name=wajepa_multiseed")
    if filter_off:
        extra.append("scorer.config.human_penalty_filter=false")
    return kept + extra


SCORED_SPLIT_PREFIX = "wajepa_scored_"


def without_failed_tokens_overrides(cfg: Any, user_overrides: Sequence[str], out_dir: Path,
                                    failed: Iterable[str]) -> List[str]:
    """Overrides that make NAVSIM score the split without the tokens whose inputs failed to load.

    NAVSIM's one-stage main (359c7f7) cannot record a failing token: the NaN row it makes breaks its
    final ``np.stack`` of the weighted metrics and the whole run dies. So the failed tokens are left
    out of NAVSIM's run (a copy of the split's config with an explicit token list, written to
    ``out_dir/navsim_config``) and added back as ``valid=False`` rows by ``append_failed_rows``."""
    from omegaconf import OmegaConf

    split_cfg = OmegaConf.to_container(cfg.train_test_split, resolve=True)
    record = json.loads((Path(out_dir) / SPLIT_TOKENS_FILE).read_text())
    failed = set(failed)
    split_cfg["scene_filter"]["tokens"] = [t for t in record["stage_one"] if t not in failed]
    name = SCORED_SPLIT_PREFIX + re.sub(r"[^\w-]", "_", str(record["split"]))
    config_root = Path(out_dir) / "navsim_config"
    atomic_write_text(config_root / "train_test_split" / f"{name}.yaml", OmegaConf.to_yaml(OmegaConf.create(split_cfg)))
    kept, searchpath = [], []
    for override in user_overrides:
        key = override_key(override)
        if key == "hydra.searchpath":
            searchpath = [p.strip() for p in override.split("=", 1)[1].strip().strip("[]").split(",") if p.strip()]
        elif key != "train_test_split":
            kept.append(override)
    searchpath = searchpath or ["pkg://navsim.planning.script.config.common"]
    return kept + [f"hydra.searchpath=[{','.join(searchpath + [f'file://{config_root.resolve()}'])}]",
                   f"train_test_split={name}"]


def append_failed_rows(csv_path: Path, failed: Sequence[str]) -> int:
    """Add a ``valid=False`` row (metrics empty) for each failed token that NAVSIM's CSV lacks,
    before its summary row, and mark the summary row invalid, as NAVSIM does for a failing agent.
    Written atomically; returns how many rows were added."""
    import pandas as pd

    frame = pd.read_csv(csv_path, dtype={"token": str}, index_col=0)
    missing = [t for t in failed if t not in set(frame["token"])]
    if not missing:
        return 0
    is_summary = frame["token"].isin(ALL_SUMMARY_TOKENS)
    rows = pd.DataFrame({"token": missing, "valid": False})
    combined = pd.concat([frame[~is_summary], rows, frame[is_summary].assign(valid=False)], ignore_index=True)
    atomic_write_text(csv_path, combined.to_csv())
    return len(missing)


def die_with_parent() -> None:
    """In the child, before exec: on Linux, ask the kernel to send SIGTERM when the parent dies, so
    that a kill -9 of ``wajepa score`` does not leave NAVSIM running on its own (elsewhere a no-op)."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)


def run_navsim_main(module: str, overrides: Sequence[str], log_path: Path, echo: bool = True) -> None:
    """``python -m <module> <overrides>`` in this interpreter; output to ``log_path`` (and stdout)."""
    command = [sys.executable, "-m", module, *overrides]
    log_path.parent.mkdir(parents=True, exist_ok=True)
    logger.info("running %s", " ".join(shlex.quote(c) for c in command))
    tail: List[str] = []
    with open(log_path, "w") as log:
        log.write("$ " + " ".join(shlex.quote(c) for c in command) + "\n")
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                   preexec_fn=die_with_parent if sys.platform.startswith("linux") else None)
        assert process.stdout is not None
        try:
            for line in process.stdout:
                log.write(line)
                tail = (tail + [line])[-40:]
                if echo:
                    sys.stdout.write(line)
            code = process.wait()
        except BaseException:  # Ctrl-C or an error here: NAVSIM goes with us
            process.terminate()
            process.wait(timeout=30)
            raise
    if code != 0:
        raise ScoringError(
            f"NAVSIM's {module} exited with status {code}; full log: {log_path}\n--- last lines ---\n" + "".join(tail)
        )


def navsim_source_root() -> Optional[Path]:
    """The folder of the installed NAVSIM checkout (the parent of the ``navsim`` package), found
    without importing it."""
    import importlib.util

    spec = importlib.util.find_spec("navsim")
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0]).parent


def navsim_commit(root: Optional[Path]) -> Optional[str]:
    if root is None:
        return None
    try:
        result = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    except OSError:
        return None
    if result.returncode != 0:
        return None
    return result.stdout.strip() or None


def detect_epdms_variant(root: Optional[Path]) -> Optional[str]:
    """"EPDMS" if the installed evaluator has the human-filter fix of 359c7f7, "EPDMS*" if not,
    None if unknown. Git ancestry when the devkit is a git checkout; otherwise the fix's mark in
    ``navsim/evaluate/pdm_score.py`` (the fix added the ``WeightedMetricIndex`` import used to
    recompute the weighted metrics after the filter)."""
    if root is None:
        return None
    try:
        result = subprocess.run(
            ["git", "-C", str(root), "merge-base", "--is-ancestor", EPDMS_FIX_COMMIT, "HEAD"],
            capture_output=True, text=True,
        )
        if result.returncode in (0, 1):
            return "EPDMS" if result.returncode == 0 else "EPDMS*"
    except OSError:
        pass
    source = root / "navsim" / "evaluate" / "pdm_score.py"
    if source.is_file():
        return "EPDMS" if "WeightedMetricIndex" in source.read_text() else "EPDMS*"
    return None




def compose_navsim_config(overrides: Sequence[str]) -> Any:
    """NAVSIM's ``default_run_pdm_score`` config with the user's overrides (the config both
    scoring mains use; the ``hydra_plugins`` search-path plugin makes ``agent=wa_jepa_agent``
    resolvable)."""
    from hydra import compose, initialize_config_module

    with initialize_config_module(config_module=NAVSIM_SCORING_CONFIG_MODULE, version_base=None):
        return compose(config_name=NAVSIM_SCORING_CONFIG_NAME, overrides=list(overrides), return_hydra_config=True)


def split_name(cfg: Any) -> str:
    from omegaconf import OmegaConf

    return str(OmegaConf.select(cfg, "hydra.runtime.choices.train_test_split", default="unknown"))


def detect_protocol(cfg: Any) -> str:
    """v1 (PDMS) under NAVSIM v1.x; otherwise two-stage when the split has stage-two reactive synthetic
    scenes (navhard_two_stage, warmup_two_stage, private_test_hard_two_stage), else one-stage (navtest, ...)."""
    from omegaconf import OmegaConf

    if str(devkit.NAVSIM_VERSION or "").startswith("1"):
        return "v1"
    reactive = OmegaConf.select(cfg, "train_test_split.scene_filter.reactive_synthetic_initial_tokens", default=None)
    return "two-stage" if reactive is not None else "one-stage"


def resolved_config_value(cfg: Any, key: str) -> str:
    from omegaconf import OmegaConf
    from omegaconf.errors import InterpolationResolutionError

    try:
        value = OmegaConf.select(cfg, key, throw_on_missing=True)
    except InterpolationResolutionError as error:
        raise ScoringError(
            f"NAVSIM config {key!r} cannot be resolved ({error}); set OPENSCENE_DATA_ROOT / NUPLAN_MAPS_ROOT / "
            f"NAVSIM_EXP_ROOT or pass {key}=..."
        ) from None
    if value is None:
        raise ScoringError(f"NAVSIM config {key!r} is not set; pass {key}=...")
    return str(value)


def scene_loader_class() -> Any:
    """NAVSIM's ``SceneLoader``, re-exported by ``navsim_wajepa.devkit``."""
    loader = getattr(devkit, "SceneLoader", None)
    if loader is None:
        raise ScoringError(
            "navsim_wajepa.devkit does not re-export NAVSIM's SceneLoader (navsim.common.dataloader.SceneLoader), "
            "which wajepa score needs to list and load the split's scenes"
        )
    return loader


def metric_cache_files(path: str) -> List[str]:
    """The scene files a NAVSIM metric cache lists in its ``metadata/*.csv`` (its ``file_name`` column, one
    ``.../<log>/<scenario type>/<token>/metric_cache.pkl`` per scene), as NAVSIM will open them."""
    import csv

    files: List[str] = []
    for listing in sorted((Path(path) / "metadata").glob("*.csv")):
        with open(listing, newline="") as handle:
            files += [(row.get("file_name") or "").strip() for row in csv.DictReader(handle)]
    return files


def listed_tokens(files: Sequence[str]) -> set:
    """The scene tokens a metric cache's ``metadata/*.csv`` listing names (``.../<token>/metric_cache.pkl``)."""
    return {Path(f).parts[-2] for f in files if len(Path(f).parts) >= 2 and f.endswith(".pkl")}


def metric_cache_tokens(path: str) -> set:
    """The tokens of the NAVSIM metric cache at ``path``, from its ``metadata/*.csv`` listing."""
    return listed_tokens(metric_cache_files(path))


def check_metric_cache_files(path: str) -> List[str]:
    """Every scene file that the metadata CSV of the metric cache at ``path`` lists opens from this folder, where
    NAVSIM opens it. NAVSIM lists each file by the path its caching run was given, so a cache built with a relative
    ``metric_cache_path`` lists its files relative to the folder it was built from, and NAVSIM scoring from anywhere
    else fails every scene (and then stops with ``KeyError: 'frame_type'``). Returns the listing."""
    listed = metric_cache_files(path)
    missing = [f for f in listed if not Path(f).is_file()]
    if missing:
        raise ScoringError(
            f"metric cache {path}: {len(missing)} of the {len(listed)} scene files its metadata CSV lists cannot be opened from "
            f"{Path.cwd()} (the first: {missing[0]!r}). A cache built with a relative metric_cache_path lists its files "
            "relative to the folder it was built from: run from that folder, or delete the cache and build it again "
            "with an absolute path")
    return listed


def check_metric_cache(path: str, split: Optional[str] = None, split_tokens: Optional[Sequence[str]] = None) -> None:
    metadata = Path(path) / "metadata"
    if not metadata.is_dir() or not any(metadata.glob("*.csv")):
        raise ScoringError(
            f"no NAVSIM metric cache at {path} (expected {metadata}/*.csv). Build it first with "
            "`python $NAVSIM_DEVKIT_ROOT/navsim/planning/script/run_metric_caching.py train_test_split=<split> "
            f"metric_cache_path={path}` (same split as scoring)"
        )
    listed = check_metric_cache_files(path)
    if split_tokens:
        cached = listed_tokens(listed)
        if cached and not cached & set(split_tokens):
            raise ScoringError(
                f"the metric cache at {path} holds {len(cached)} tokens, none of them among split {split}'s "
                f"{len(split_tokens)}: it was built for another split. Rebuild it with run_metric_caching.py "
                f"train_test_split={split} metric_cache_path=<a new folder>")
