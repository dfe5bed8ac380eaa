"""The study's cells and when they run: ``study_cells`` lists them (a Stage-1 run, or one planner at one training
seed), ``schedule_cells`` starts each once the Stage-1 cell it needs is done, at most ``--jobs`` at a time, and
``report_failure`` says at once when one fails. ``exit_when_orphaned`` ends a worker process whose study died."""

from __future__ import annotations

import os
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence

from .protocol import PLANNER_KEYS, SETTINGS_NOT_READ, StudySettings, planner
from .stage1 import stage1_name


@dataclass(frozen=True)
class Cell:
    """One unit of the study: a Stage-1 run (``kind="stage1"``) or one planner at one training seed."""

    name: str  # its folder under runs/, e.g. "stage1_paper/seed_0" or "wajepa/seed_0"
    kind: str  # stage1 | planner | probe
    planner: str  # the planner key (stage1: the first planner that needs it; probe: the feature source)
    seed: int
    stage1: Optional[str] = None  # planner cells: the Stage-1 cell whose checkpoint initialises them


def study_cells(settings: StudySettings) -> List[Cell]:
    """Every cell of ``settings``, Stage-1 cells first (the planner cells that use them come later)."""
    stage1: List[Cell] = []
    planners: List[Cell] = []
    for seed in settings.training_seeds:
        for p in (planner(k) for k in settings.planners):
            if p.kind == "constant_velocity":
                if seed == settings.training_seeds[0]:  # deterministic: one cell, seed 0's, whichever seeds run, so
                    planners.append(Cell(f"{p.key}/seed_0", "planner", p.key, 0))  # a run of other seeds reuses it
                continue
            needs = None
            if p.stage1 is not None:
                needs = f"stage1_{stage1_name(p.stage1)}/seed_{seed}"
                if all(c.name != needs for c in stage1):
                    stage1.append(Cell(needs, "stage1", p.key, seed))
            planners.append(Cell(f"{p.key}/seed_{seed}", "planner", p.key, seed, needs))
    probes: List[Cell] = []
    if settings.probe_steps > 0:
        for seed in settings.training_seeds:
            for source, stage1_cell in (("stage1", f"stage1_paper/seed_{seed}"), ("random_init", None),
                                        ("blind", f"stage1_blind-True/seed_{seed}")):
                if stage1_cell is None or any(c.name == stage1_cell for c in stage1):
                    probes.append(Cell(f"probe_{source}/seed_{seed}", "probe", source, seed, stage1_cell))
        if not any(c.planner == "stage1" for c in probes):
            probes = []  # without a Stage-1 encoder to compare, there is no probe question
    return stage1 + planners + probes


def settings_not_read(name: str):
    """The settings cell ``name`` (``stage1_paper/seed_0``, ``probe_blind/seed_1``, ``ego_mlp/seed_2``) never reads."""
    head = name.split("/")[0]
    if head.startswith("stage1_"):
        return SETTINGS_NOT_READ["stage1"]
    if head.startswith("probe_"):
        return SETTINGS_NOT_READ["probe"]
    return SETTINGS_NOT_READ[planner(head).kind] if head in PLANNER_KEYS else ()


def schedule_cells(todo: Sequence[Cell], jobs: int, submit: Callable[[Cell], Future],
                   on_done: Callable[[Cell], None] = lambda cell: None,
                   on_failure: Callable[[Cell, BaseException, List[Cell]], None] = lambda cell, error, running: None
                   ) -> None:
    """Run ``todo`` with at most ``jobs`` cells at a time, each started by ``submit`` (which returns its future) as
    soon as the Stage-1 cell it starts from is no longer among ``todo``'s unfinished cells: Stage-1 cells first, the
    others in ``todo``'s order. A planner or probe cell whose Stage-1 cell was done before, or that needs none (the
    MLPs), takes a free worker while another Stage-1 cell still trains. A failed cell stops the schedule with its
    error (its record is never written), after ``on_failure(cell, error, cells still running)``: no other cell
    starts, and the cells already running are the caller's to wait for."""
    if jobs < 1:
        raise ValueError(f"jobs must be positive, got {jobs}")
    waiting = sorted(todo, key=lambda c: c.kind != "stage1")  # stable: todo's order within each kind
    unfinished = {c.name for c in todo}
    running: Dict[Future, Cell] = {}
    while waiting or running:
        # a Stage-1 cell needs none, so while cells wait, one is always ready or running
        for cell in [c for c in waiting if c.stage1 not in unfinished][:jobs - len(running)]:
            waiting.remove(cell)
            running[submit(cell)] = cell
        finished, _ = wait(running, return_when=FIRST_COMPLETED)
        for future in finished:
            cell = running.pop(future)
            error = future.exception()
            if error is not None:
                on_failure(cell, error, [c for f, c in running.items() if f not in finished])
                raise error
            unfinished.discard(cell.name)
            on_done(cell)


def report_failure(cell: Cell, error: BaseException, running: List[Cell]) -> None:
    """Say at once that ``cell`` failed, not only when the cells still running (hours, at full size) are done."""
    text = " ".join(f"{type(error).__name__}: {error}".split())
    waits = (f"; the study stops when the {len(running)} cell(s) still running end ({', '.join(c.name for c in running)}): "
             "Ctrl-C stops them now, and --resume goes on from their last resume points" if running else "")
    print(f"\nwajepa study: cell {cell.name} failed ({text}){waits}", file=sys.stderr, flush=True)


ORPHAN_POLL_S = 2.0


def exit_when_orphaned(poll_s: float = ORPHAN_POLL_S) -> None:
    """End this worker process within ``poll_s`` seconds of its parent's death. A study's main process killed on its
    own (``kill -9`` of one pid; a scheduler kills the whole group and needs none of this) would otherwise leave its
    workers training their cells for hours with the folder's lock already free, so that a second study could start
    beside them. The worker ends as a killed one does: its cell goes on from its last resume point with ``--resume``."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)  # the cell's files are written atomically: at most a hidden temporary file stays behind

    threading.Thread(target=watch, name="exit-when-orphaned", daemon=True).start()


__all__ = ["Cell", "study_cells", "settings_not_read", "schedule_cells", "report_failure", "exit_when_orphaned", "ORPHAN_POLL_S"]
