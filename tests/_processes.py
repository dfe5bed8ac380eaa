"""Process states for the tests that kill a parent and check that its child ends too (Linux ``/proc``)."""

from __future__ import annotations

from pathlib import Path


def process_ended(pid: int) -> bool:
    """True once ``pid`` has exited: no ``/proc`` entry, or a zombie that nobody reaped (an orphan's new parent
    need not reap it)."""
    try:
        return "\nState:\tZ" in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return True
