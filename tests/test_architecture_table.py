"""docs/architecture.md's "common changes" table names real places: every file it lists exists, every
``file:name`` occurs in that file, and every common change has a row. So the table cannot rot silently."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TITLE = "## Common changes: every place to edit, and the hidden couplings"
CHANGES = ("cameras", "image size", "loss weight or equation", "sampling steps", "new situation",
           "new planner in the study", "seed statistics", "new NAVSIM split", "new encoder family")
REFERENCE = re.compile(r"^((?:navsim_wajepa|agent_configs|tests|docs|scripts)/[\w./-]+\.(?:py|yaml|md))(?::(\w+))?$")


def _section() -> str:
    text = (ROOT / "docs" / "architecture.md").read_text()
    assert TITLE in text, "docs/architecture.md has no common-changes table"
    body = text.split(TITLE, 1)[1]
    return body.split("\n## ", 1)[0]


def _rows():
    lines = [line for line in _section().splitlines() if line.startswith("| ")]
    return [line for line in lines[1:] if not line.startswith("|---")]  # without the header


def _references(text: str):
    return [m.groups() for m in (REFERENCE.match(token) for token in re.findall(r"`([^`]+)`", text)) if m]


def test_every_common_change_has_a_row_that_names_places_to_edit():
    rows = _rows()
    firsts = [row.split("|")[1].strip() for row in rows]
    for change in CHANGES:
        matching = [row for row, first in zip(rows, firsts) if change in first]
        assert len(matching) == 1, f"no (or more than one) row for {change!r} in {firsts}"
        assert len(_references(matching[0])) >= 2, f"the {change!r} row names fewer than two places"


@pytest.mark.parametrize("path, name", sorted(set(_references(_section())), key=lambda r: (r[0], r[1] or "")))
def test_every_place_the_table_names_exists(path, name):
    file = ROOT / path
    assert file.is_file(), f"docs/architecture.md names {path}, which does not exist"
    if name:
        assert re.search(rf"\b{re.escape(name)}\b", file.read_text()), f"{name} does not occur in {path}"


def test_the_table_names_enough_places_to_mean_something():
    references = set(_references(_section()))
    assert len(references) >= 40 and sum(1 for _, name in references if name) >= 30
