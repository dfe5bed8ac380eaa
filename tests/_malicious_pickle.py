"""The tampered-file payload of the unpickling tests: an object whose unpickling runs ``touch <marker>``
through ``os.system``, and the name the restricted unpickler must refuse (``module.qualname``)."""

from __future__ import annotations

import os
from pathlib import Path

REFUSED = f"{os.system.__module__}.system"


class RunsACommand:
    """Unpickling this runs ``touch <marker>`` through ``os.system`` (what a tampered log does)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)
