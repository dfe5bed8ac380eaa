"""Checks of the per-scenario rows of a NAVSIM score CSV and of a set of CSVs given as seeds, so
that ``wajepa stats`` refuses (naming the file, the token and the column) what it would otherwise
average silently: a duplicated token, a ``valid=True`` row whose score is NaN, a value outside
[0, 1], the same file (by content) given as two seeds, two files of one ``seed_<k>/`` folder, or
one file in both the main and the ``--no-human-filter`` group."""

from __future__ import annotations

import os
import re
from typing import Dict, Sequence

import pandas as pd

from ..fileio import UsageError, file_sha256


class ScoreRowsError(UsageError):
    """Rows of a score CSV, or a set of CSVs, that contradict each other or are out of range."""


def _is_true(raw: object) -> bool:
    return str(raw).strip().lower() in ("true", "1", "1.0")


def check_scenario_rows(path: str, rows: pd.DataFrame, columns: Sequence[str]) -> None:
    """``rows``: the per-scenario rows of one CSV; ``columns``: its metric columns (score first)."""
    tokens = rows["token"].astype(str)
    duplicated = sorted(set(tokens[tokens.duplicated()]))
    if duplicated:
        raise ScoreRowsError(f"{path}: token(s) listed more than once: {', '.join(duplicated[:5])}"
                             + (f" and {len(duplicated) - 5} more" if len(duplicated) > 5 else "")
                             + "; a scenario is scored once per file")
    for column in columns:
        values = pd.to_numeric(rows[column], errors="coerce")
        raw = rows[column]
        text = raw[values.isna() & raw.notna()]
        if len(text):
            raise ScoreRowsError(f"{path}: column {column!r} of token {tokens[text.index[0]]!r} is not numeric: "
                                 f"{raw[text.index[0]]!r}")
        outside = values[(values < 0) | (values > 1)]
        if len(outside):
            first = outside.index[0]
            raise ScoreRowsError(f"{path}: column {column!r} of token {tokens[first]!r} is {values[first]!r}; NAVSIM's "
                                 f"scores and sub-metrics are in [0, 1] ({len(outside)} such value(s) in the file)")
    scores = pd.to_numeric(rows[columns[0]], errors="coerce")
    valid = rows["valid"].map(_is_true)
    contradicting = rows[valid & scores.isna()]
    if len(contradicting):
        raise ScoreRowsError(f"{path}: token {tokens[contradicting.index[0]]!r} says valid=True but its "
                             f"{columns[0]!r} is NaN ({len(contradicting)} such row(s)); a scored scenario has a score")
    unscored = rows[~valid & scores.notna()]
    if len(unscored):
        first = unscored.index[0]
        raise ScoreRowsError(f"{path}: token {tokens[first]!r} says valid=False but its {columns[0]!r} is {float(scores[first])!r} "
                             f"({len(unscored)} such row(s)); NAVSIM leaves the metrics of a failed scenario empty, so "
                             "the row contradicts itself (is it scored or failed?)")


SUMMARY_TOLERANCE = 1e-6


def check_summary_agrees(path: str, rows: pd.DataFrame, summary: Dict[str, float], summary_token: str,
                         summary_valid: object = None) -> None:
    """The summary row of a one-stage or v1 CSV is, in NAVSIM, the column mean of the per-scenario rows
    (NaN skipped), and its ``valid`` is whether every row is valid: a summary that disagrees with its
    own rows (an edited or merged file) is refused, naming the column and both values, rather than
    trusted while the rows are ignored."""
    if summary_valid is not None:
        all_valid = bool(rows["valid"].map(_is_true).all())
        if _is_true(summary_valid) != all_valid:
            failed = int((~rows["valid"].map(_is_true)).sum())
            raise ScoreRowsError(f"{path}: the {summary_token!r} row says valid={str(summary_valid).strip()}, but {failed} of its "
                                 f"{len(rows)} scenario rows are valid=False; NAVSIM writes valid=True there only when "
                                 "every row is valid, so the file contradicts itself")
    for column, value in summary.items():
        mean = float(pd.to_numeric(rows[column], errors="coerce").mean(skipna=True))
        if mean == mean and abs(mean - value) > SUMMARY_TOLERANCE:
            raise ScoreRowsError(f"{path}: the {summary_token!r} row says {column}={value!r}, but the mean of its "
                                 f"{len(rows)} scenario rows is {mean!r}; NAVSIM writes that mean there, so the file "
                                 "contradicts itself (edited, or rows added or dropped?)")


_SEED_DIR = re.compile(r"^seed_(\d+)$")


def check_distinct_files(groups: Dict[str, Sequence[str]]) -> None:
    """One seed is one file: refuse byte-identical files under different names (a copy counts a seed
    twice), two files in one ``seed_<k>/`` folder, and one file in two groups (``groups``: group name ->
    paths)."""
    by_digest: Dict[str, str] = {}
    by_seed_dir: Dict[str, str] = {}
    for group, paths in groups.items():
        for path in paths:
            digest = file_sha256(path)
            if digest in by_digest:
                raise ScoreRowsError(f"{path} ({group}) has the same content as {by_digest[digest]}: one run given "
                                     "twice would count as two seeds; give each seed's CSV once")
            by_digest[digest] = f"{path} ({group})"
            folder = os.path.dirname(os.path.realpath(path))
            match = _SEED_DIR.match(os.path.basename(folder))
            if match:
                key = f"{group}:{folder}"
                if key in by_seed_dir:
                    raise ScoreRowsError(f"{path} and {by_seed_dir[key]} are both in {folder}, the folder of seed "
                                         f"{match.group(1)}: give one CSV per seed (the newest of that folder)")
                by_seed_dir[key] = path


__all__ = ["ScoreRowsError", "check_scenario_rows", "check_summary_agrees", "check_distinct_files"]
