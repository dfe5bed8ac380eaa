"""Statistics of a metric over seeds, and the table of them (the paper's seed-variability table).

The paper evaluates its stochastic flow sampler with ten fixed seeds, each a full and independent
NAVSIM evaluation, and reports mean, standard deviation (ddof=1), standard error, a 95%
t-interval, median and range over seeds (appendix "Additional Experimental Details", Table
``tab:seed_variability``). ``seed_statistics`` computes them for one metric; ``format_table``
lays them out as that table in Markdown, CSV or JSON. Reading NAVSIM's score CSVs is
``scoring/score_csv.py``'s job; the study and the demo use the statistics directly.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Dict, Optional, Sequence, Tuple

import numpy as np
from scipy import stats as scipy_stats


@dataclass(frozen=True)
class SeedStats:
    """Statistics of one metric over seeds. std uses ddof=1; se = std / sqrt(n)."""

    n: int
    mean: float
    std: float
    se: float
    ci95_low: float
    ci95_high: float
    median: float
    min: float
    max: float

    @property
    def ci95(self) -> Tuple[float, float]:
        return (self.ci95_low, self.ci95_high)


def t_confidence_interval(mean: float, se: float, n: int, level: float = 0.95) -> Tuple[float, float]:
    """Two-sided Student-t interval mean +- t_{(1+level)/2, n-1} * se (NaN for n < 2)."""
    if n < 2 or not math.isfinite(se):
        return (math.nan, math.nan)
    half_width = float(scipy_stats.t.ppf(0.5 + level / 2.0, df=n - 1)) * se
    return (mean - half_width, mean + half_width)


def seed_statistics(values: Sequence[float]) -> SeedStats:
    """Mean, std (ddof=1), standard error std/sqrt(n), 95% t-interval, median, min, max.

    With a single value the spread statistics are NaN (one seed says nothing about
    seed variability) rather than a misleading 0.
    """
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.size == 0:
        raise ValueError("seed_statistics: expected at least one value, got none")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"seed_statistics: expected finite values, got {array.tolist()}")
    n = int(array.size)
    mean = float(array.mean())
    std = float(array.std(ddof=1)) if n > 1 else math.nan
    se = std / math.sqrt(n) if n > 1 else math.nan
    low, high = t_confidence_interval(mean, se, n)
    return SeedStats(
        n=n,
        mean=mean,
        std=std,
        se=se,
        ci95_low=low,
        ci95_high=high,
        median=float(np.median(array)),
        min=float(array.min()),
        max=float(array.max()),
    )


# --------------------------------------------------------------------------------------
# The seed-variability table (NAVSIM CSVs are read by scoring/score_csv.py)


_MD_ROWS = (
    ("Number of seeds", lambda s, d: str(s.n)),
    ("Mean", lambda s, d: _fmt(s.mean, d)),
    ("Standard deviation", lambda s, d: _fmt(s.std, d)),
    ("Standard error", lambda s, d: _fmt(s.se, d)),
    ("95% t-confidence interval", lambda s, d: f"[{_fmt(s.ci95_low, d)}, {_fmt(s.ci95_high, d)}]"),
    ("Median", lambda s, d: _fmt(s.median, d)),
    ("Range", lambda s, d: f"[{_fmt(s.min, d)}, {_fmt(s.max, d)}]"),
)
_FLAT_FIELDS = tuple(f.name for f in fields(SeedStats))


def _fmt(value: float, decimals: int) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:.{decimals}f}"


def _json_number(value: float) -> Optional[float]:
    return value if math.isfinite(value) else None


def format_table(
    stats_by_metric: Dict[str, SeedStats],
    fmt: str = "md",
    decimals: int = 4,
    meta: Optional[Dict[str, Any]] = None,
) -> str:
    """Rows: statistics; columns: metrics (the layout of the paper's seed-variability table).

    ``md``: Markdown with the paper's row names; ``csv``: one numeric row per statistic
    (CI and range split into low/high); ``json``: ``{"metrics": {name: {...}}, "meta": meta}``.
    """
    names = list(stats_by_metric)
    if fmt == "md":
        lines = ["| Statistic | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for label, render in _MD_ROWS:
            lines.append(f"| {label} | " + " | ".join(render(stats_by_metric[n], decimals) for n in names) + " |")
        if meta:
            lines.append("")
            scored, total = meta.get("scored_tokens"), meta.get("split_tokens")
            tokens = "" if scored is None else f", {scored} scored tokens" + ("" if total is None else f" of the split's {total}")
            lines.append(
                f"{meta.get('score', 'score')} over seeds; protocol {meta.get('protocol')}, split {meta.get('split')}{tokens}, "
                f"values x{meta.get('scale', 1):g}."
            )
        return "\n".join(lines) + "\n"
    if fmt == "csv":
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(["statistic", *names])
        for name in _FLAT_FIELDS:
            cells = [getattr(stats_by_metric[n], name) for n in names]
            # NaN (spread of a single seed) is written as an empty cell, which pandas reads back as NaN
            if name == "n":
                writer.writerow([name, *(str(c) for c in cells)])
            else:
                writer.writerow([name, *(f"{c:.{decimals}f}" if math.isfinite(c) else "" for c in cells)])
        return buffer.getvalue()
    if fmt == "json":
        payload: Dict[str, Any] = {
            "metrics": {
                n: {k: (v if k == "n" else _json_number(v)) for k, v in asdict(stats_by_metric[n]).items()}
                for n in names
            }
        }
        if meta is not None:
            payload["meta"] = meta
        return json.dumps(payload, indent=2) + "\n"
    raise ValueError(f"format_table: fmt must be 'md', 'csv' or 'json', got {fmt!r}")
