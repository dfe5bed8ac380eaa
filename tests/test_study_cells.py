"""The study's cells and learning curves: a done cell is never recomputed, a stopped study resumes, and a
curve point is what a separate evaluation of that step's checkpoint gives."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch
from _processes import process_ended

from navsim_wajepa.eval.baselines import train_ego_mlp
from navsim_wajepa.study.cells import ARRAYS, RECORD, RESUME, CellStore, StudyStateError, settings_fingerprint
from navsim_wajepa.study.curves import (
    budget_step,
    converged,
    curve_steps,
    curve_summary,
    heldout_stage1_loss,
    measure_without_side_effects,
)
from navsim_wajepa.study.protocol import StudySettings
from navsim_wajepa.study.schedule import Cell, schedule_cells, study_cells


def test_a_cell_is_done_only_once_its_record_is_written_after_its_arrays(tmp_path):
    store = CellStore(tmp_path / "runs", {"stage2_steps": 10})
    folder = store.start("wajepa/seed_0")
    assert store.was_started("wajepa/seed_0") and not store.is_done("wajepa/seed_0")
    (folder / "partial.ckpt").write_bytes(b"half")
    store = CellStore(tmp_path / "runs", {"stage2_steps": 10})  # a new process after a kill
    folder = store.start("wajepa/seed_0")  # an interrupted cell starts again from a clean folder
    assert not (folder / "partial.ckpt").exists()
    store.finish("wajepa/seed_0", {"groups": {"all": {"ade": 1.5}}}, {"predictions": np.ones((2, 3, 8, 3))})
    assert store.is_done("wajepa/seed_0") and not store.was_started("wajepa/seed_0")
    assert store.read("wajepa/seed_0")["groups"]["all"]["ade"] == 1.5
    assert store.arrays("wajepa/seed_0")["predictions"].shape == (2, 3, 8, 3)
    assert (folder / ARRAYS).stat().st_mtime_ns <= (folder / RECORD).stat().st_mtime_ns
    with pytest.raises(StudyStateError, match="never recomputed"):
        store.start("wajepa/seed_0")


def test_an_interrupted_cell_goes_on_from_its_resume_point_only_under_the_settings_it_ran_with(tmp_path):
    store = CellStore(tmp_path / "runs", {"stage2_steps": 10})
    folder = store.start("wajepa/seed_0")
    assert store.resume_point("wajepa/seed_0") is None  # started, no resume point yet
    (folder / RESUME).write_bytes(b"state")
    (folder / "curve.txt").write_text("kept")
    assert store.resume_point("wajepa/seed_0") == folder / RESUME
    other = CellStore(tmp_path / "runs", {"stage2_steps": 20})
    assert other.resume_point("wajepa/seed_0") is None  # another protocol's point is never gone on from
    with pytest.raises(StudyStateError, match="no resume point of these settings"):
        other.start("wajepa/seed_0", resume=True)
    assert store.start("wajepa/seed_0", resume=True) == folder and (folder / "curve.txt").read_text() == "kept"
    store.finish("wajepa/seed_0", {"groups": {}})
    assert not (folder / RESUME).exists() and store.resume_point("wajepa/seed_0") is None
    (tmp_path / "runs" / "old" / "seed_0").mkdir(parents=True)  # a marker written before resume points existed
    (tmp_path / "runs" / "old" / "seed_0" / "cell.started").write_text('{"cell": "old/seed_0"}')
    (tmp_path / "runs" / "old" / "seed_0" / RESUME).write_bytes(b"state")
    assert store.resume_point("old/seed_0") is None


def test_cells_of_other_settings_are_refused_with_the_differences_named(tmp_path):
    old = CellStore(tmp_path / "runs", settings_fingerprint(StudySettings.quick().to_dict()))
    old.start("cv/seed_0")
    old.finish("cv/seed_0", {"groups": {}})
    same = CellStore(tmp_path / "runs", settings_fingerprint(StudySettings.quick().with_overrides(planners=("cv",)).to_dict()))
    same.check_compatible()  # which planners run does not change what a cell computes
    other = CellStore(tmp_path / "runs", settings_fingerprint(StudySettings.quick().with_overrides(stage2_steps=61).to_dict()))
    with pytest.raises(StudyStateError, match=rf"stage2_steps: {StudySettings.quick().stage2_steps} -> 61"):
        other.check_compatible()


def test_a_done_cell_is_kept_when_only_settings_it_never_reads_differ(tmp_path):
    from navsim_wajepa.study.schedule import settings_not_read

    ran = StudySettings.quick().with_overrides(stage2_steps=70, mlp_steps=300)
    for name in ("ego_mlp/seed_0", "blind/seed_0", "stage1_blind-True/seed_0"):
        store = CellStore(tmp_path / "runs", settings_fingerprint(ran.to_dict()), settings_not_read)
        store.start(name)
        store.finish(name, {"kind": "planner", "groups": {}})

    def check(**changed):
        CellStore(tmp_path / "runs", settings_fingerprint(ran.with_overrides(**changed).to_dict()),
                  settings_not_read).check_compatible()

    check(planners=("cv",))  # nothing any cell reads
    with pytest.raises(StudyStateError, match=r"blind/seed_0.*stage2_steps: 70 -> 80"):
        check(stage2_steps=80)  # the MLP and Stage-1 cells do not read it, blind does
    with pytest.raises(StudyStateError, match=r"ego_mlp/seed_0.*mlp_steps: 300 -> 400"):
        check(mlp_steps=400)  # only the MLP reads it
    with pytest.raises(StudyStateError, match="train_logs: 6 -> 7"):
        check(train_logs=7)  # every cell reads its world
    store = CellStore(tmp_path / "runs", settings_fingerprint(ran.with_overrides(stage2_steps=80).to_dict()),
                      lambda name: settings_not_read(name) if name != "blind/seed_0" else ("stage2_steps",))
    store.check_compatible()  # with blind's Stage-2 budget declared unread, every cell is kept
    assert settings_not_read("no_such_planner/seed_0") == ()  # an unknown cell reads everything


def test_records_and_resume_points_of_the_older_agent_settings_form_are_these_settings(tmp_path):
    """Older records' agent settings carried the preset's image size and cosine horizon, which the study never read
    (it sets both itself); a record or resume point of that form is kept, one with other values in them is not."""
    from navsim_wajepa.study.cells import DROPPED_AGENT_KEYS, fingerprint_digest, legacy_form
    from navsim_wajepa.study.protocol import STUDY_SETS_ITSELF

    now = settings_fingerprint(StudySettings.quick().to_dict())
    assert not set(now["agent"]) & set(STUDY_SETS_ITSELF) and set(DROPPED_AGENT_KEYS) == set(STUDY_SETS_ITSELF)
    older = legacy_form(now)
    assert older["agent"]["image_size"] == [64, 128] and fingerprint_digest(older) != fingerprint_digest(now)
    CellStore(tmp_path / "runs", older).start("cv/seed_0")
    CellStore(tmp_path / "runs", older).finish("cv/seed_0", {"groups": {}})
    folder = CellStore(tmp_path / "runs", older).start("wajepa/seed_0")
    (folder / RESUME).write_bytes(b"state")
    store = CellStore(tmp_path / "runs", now)
    store.check_compatible()
    assert store.resume_point("wajepa/seed_0") == folder / RESUME
    # a record of that form with another value in a dropped key is another protocol, named as such
    changed = {**older, "agent": {**older["agent"], "total_steps": 999}}
    CellStore(tmp_path / "runs", changed).start("cv/seed_1")
    CellStore(tmp_path / "runs", changed).finish("cv/seed_1", {"groups": {}})
    with pytest.raises(StudyStateError, match="cv/seed_1.*agent"):
        store.check_compatible()


def test_a_recorded_checkpoint_is_found_in_a_moved_study_folder(tmp_path):
    store = CellStore(tmp_path / "moved" / "runs", {})
    here = store.folder("stage1_paper/seed_0") / "checkpoints" / "last.ckpt"
    recorded = "/gone/study/runs/stage1_paper/seed_0/checkpoints/last.ckpt"
    assert store.resolve("stage1_paper/seed_0", recorded) == here  # not there either: this folder's path
    here.parent.mkdir(parents=True)
    here.write_bytes(b"ckpt")
    assert store.resolve("stage1_paper/seed_0", recorded) == here
    elsewhere = tmp_path / "mine.ckpt"
    elsewhere.write_bytes(b"ckpt")
    assert store.resolve("stage1_paper/seed_0", str(elsewhere)) == elsewhere  # outside any cell folder: as recorded


def test_stage1_cells_come_first_and_are_shared_by_the_planners_that_start_from_them():
    settings = StudySettings.quick().with_overrides(training_seeds=(0, 1))
    cells = study_cells(settings)
    kinds = [c.kind for c in cells]
    assert kinds == sorted(kinds, key=lambda k: k != "stage1")  # every Stage-1 cell before every planner cell
    names = [c.name for c in cells]
    assert len(names) == len(set(names))
    by_name = {c.name: c for c in cells}
    assert by_name["wajepa/seed_1"].stage1 == by_name["cascaded/seed_1"].stage1 == "stage1_paper/seed_1"
    assert by_name["blind/seed_0"].stage1 == "stage1_blind-True/seed_0"
    assert by_name["no_stage1/seed_0"].stage1 is None
    assert [n for n in names if n.startswith("cv/")] == ["cv/seed_0"]  # deterministic: evaluated once


def test_constant_velocity_is_one_cell_whichever_training_seeds_run_so_a_run_of_later_seeds_reuses_it():
    later = study_cells(StudySettings.quick().with_overrides(training_seeds=(2, 1)))
    assert [c.name for c in later if c.planner == "cv"] == ["cv/seed_0"]
    assert {c.seed for c in later if c.planner != "cv"} == {1, 2}


def _assert_running_at_most(events, jobs):
    running = 0
    for what, name in events:
        running += 1 if what == "start" else -1
        assert running <= jobs, f"{running} cells ran at once after {what} of {name}"


def test_a_planner_cell_whose_stage1_cell_is_done_takes_a_free_worker_while_another_stage1_cell_trains():
    todo = [Cell("wajepa/seed_1", "planner", "wajepa", 1, "stage1_paper/seed_1"),
            Cell("stage1_paper/seed_1", "stage1", "wajepa", 1),
            Cell("wajepa/seed_0", "planner", "wajepa", 0, "stage1_paper/seed_0"),  # its Stage-1 cell was done before
            Cell("ego_mlp/seed_0", "planner", "ego_mlp", 0)]
    events, lock = [], threading.Lock()
    other_cell_ran = threading.Event()

    def work(cell):
        with lock:
            events.append(("start", cell.name))
        if cell.kind == "stage1":  # the Stage-1 cell trains until the cell that does not need it has run beside it
            assert other_cell_ran.wait(20), "no planner cell ran while the Stage-1 cell trained"
        with lock:
            events.append(("end", cell.name))
        if cell.name == "wajepa/seed_0":
            other_cell_ran.set()

    done = []
    with ThreadPoolExecutor(2) as pool:
        schedule_cells(todo, 2, lambda cell: pool.submit(work, cell), done.append)
    assert sorted(c.name for c in done) == sorted(c.name for c in todo)
    assert events[0] == ("start", "stage1_paper/seed_1")  # Stage-1 cells first
    assert events.index(("start", "wajepa/seed_0")) < events.index(("end", "stage1_paper/seed_1"))
    assert events.index(("start", "wajepa/seed_1")) > events.index(("end", "stage1_paper/seed_1"))
    _assert_running_at_most(events, 2)


_ORPHANED_WORKER = """
import multiprocessing, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from navsim_wajepa.study.schedule import exit_when_orphaned

def train_for_hours(pid_file):
    with open(pid_file + ".tmp", "w") as f:
        f.write(str(os.getpid()))
    os.replace(pid_file + ".tmp", pid_file)
    time.sleep(600)

if __name__ == "__main__":
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=context, initializer=exit_when_orphaned, initargs=(0.1,)) as pool:
        pool.submit(train_for_hours, sys.argv[1]).result()
"""


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads process states from /proc")
def test_a_worker_whose_study_was_killed_alone_ends_instead_of_training_on(tmp_path):
    """``kill -9`` of the study's main process alone (not its group) ends its spawned workers too: they do not train
    on for hours beside a folder whose lock is free again."""
    script, pid_file = tmp_path / "study.py", tmp_path / "worker.pid"
    script.write_text(_ORPHANED_WORKER)
    study = subprocess.Popen([sys.executable, str(script), str(pid_file)], start_new_session=True)
    try:
        deadline = time.time() + 120
        while not pid_file.exists() and study.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert pid_file.exists(), "the worker never started"
        worker = int(pid_file.read_text())
        assert not process_ended(worker)
        study.send_signal(signal.SIGKILL)  # the main process alone
        study.wait()
        deadline = time.time() + 30
        while not process_ended(worker) and time.time() < deadline:
            time.sleep(0.05)
        assert process_ended(worker), "the orphaned worker trains on"
    finally:
        try:
            os.killpg(study.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_a_failed_stage1_cell_stops_the_schedule_with_its_error_before_the_cells_that_need_it_start():
    todo = [Cell("stage1_paper/seed_0", "stage1", "wajepa", 0),
            Cell("wajepa/seed_0", "planner", "wajepa", 0, "stage1_paper/seed_0")]
    started = []

    def work(cell):
        started.append(cell.name)
        raise FloatingPointError(f"{cell.name}: the loss is not finite")

    with ThreadPoolExecutor(2) as pool:
        with pytest.raises(FloatingPointError, match="stage1_paper/seed_0: the loss is not finite"):
            schedule_cells(todo, 2, lambda cell: pool.submit(work, cell))
    assert started == ["stage1_paper/seed_0"]


def test_a_failed_cell_is_reported_at_once_naming_the_cells_still_running_and_no_other_cell_starts():
    todo = [Cell("ego_mlp/seed_0", "planner", "ego_mlp", 0), Cell("cv/seed_0", "planner", "cv", 0),
            Cell("ego_mlp/seed_1", "planner", "ego_mlp", 1)]
    reported, started = threading.Event(), []
    calls = []

    def work(cell):
        started.append(cell.name)
        if cell.name == "cv/seed_0":
            raise FloatingPointError("cv/seed_0: the loss is not finite")
        assert reported.wait(20), "the failure was not reported while this cell still ran"

    def on_failure(cell, error, running):
        calls.append((cell.name, str(error), [c.name for c in running]))
        reported.set()

    with ThreadPoolExecutor(2) as pool:
        with pytest.raises(FloatingPointError, match="cv/seed_0: the loss is not finite"):
            schedule_cells(todo, 2, lambda cell: pool.submit(work, cell), on_failure=on_failure)
    assert calls == [("cv/seed_0", "cv/seed_0: the loss is not finite", ["ego_mlp/seed_0"])]
    assert sorted(started) == ["cv/seed_0", "ego_mlp/seed_0"]  # ego_mlp/seed_1 never started


def test_the_failure_report_names_the_cell_the_error_and_how_to_stop_the_running_cells(capsys):
    from navsim_wajepa.study.schedule import report_failure

    report_failure(Cell("stage1_paper/seed_1", "stage1", "wajepa", 1), FloatingPointError("loss is\nnan"),
                    [Cell("wajepa/seed_0", "planner", "wajepa", 0, "stage1_paper/seed_0")])
    err = capsys.readouterr().err
    assert "cell stage1_paper/seed_1 failed (FloatingPointError: loss is nan)" in err
    assert "the 1 cell(s) still running end (wajepa/seed_0)" in err and "--resume" in err


def test_a_schedule_of_no_workers_is_refused():
    with pytest.raises(ValueError, match="jobs must be positive, got 0"):
        schedule_cells([Cell("ego_mlp/seed_0", "planner", "ego_mlp", 0)], 0, lambda cell: None)


def test_curve_steps_and_the_convergence_rule():
    assert curve_steps("250, 500,1000") == (250, 500, 1000)
    for bad in ("", "500,250", "0,10", "ten", "10,10"):
        with pytest.raises(ValueError, match="--curve"):
            curve_steps(bad)

    def points(*ades):
        return [{"step": 100 * (i + 1), "groups": {"all": {"ade": a}}} for i, a in enumerate(ades)]

    assert converged(points(2.0, 1.0, 0.99)) is True  # 1% change
    assert converged(points(2.0, 1.0, 0.95)) is False  # 5% change
    assert converged(points(1.0)) is None
    summary = curve_summary([points(2.0, 1.0), points(3.0, 1.2)], samples_per_step=16, groups=("all",))
    assert summary["samples"] == [1600, 3200]
    assert summary["groups"]["all"][1]["mean"] == pytest.approx(1.1) and summary["groups"]["all"][1]["n"] == 2
    with pytest.raises(ValueError, match="beyond the budget"):
        StudySettings.quick().with_overrides(curve=(30, 600))


def test_the_budget_is_the_first_curve_step_at_which_every_training_seed_has_converged():
    def points(*values):
        return [{"step": 250 * 2 ** i, "v": v} for i, v in enumerate(values)]

    value = lambda p: p["v"]  # noqa: E731
    # seed 0 converges at 1000 (1% change), seed 1 only at 2000: the budget waits for the slower seed
    assert budget_step([points(3.0, 2.0, 1.98, 1.97), points(3.0, 2.0, 1.5, 1.49)], value) == 2000
    # a step where one seed moves by more than 2% again does not count, even after an earlier plateau
    assert budget_step([points(2.0, 1.99, 1.5, 1.49), points(2.0, 1.99, 1.98, 1.97)], value) == 2000
    assert budget_step([points(3.0, 2.0, 1.5), points(3.0, 2.9, 2.8)], value) is None  # never: no budget
    assert budget_step([points(3.0, 2.0, 1.999)], value, tolerance=0.0) is None  # the tolerance is the rule's
    with pytest.raises(ValueError, match="--stage1-curve"):
        StudySettings.quick().with_overrides(stage1_curve=(10, 31))


def test_the_stage1_curve_is_the_heldout_loss_of_that_steps_weights_and_leaves_training_unchanged(quick_world, tmp_path):
    from navsim_wajepa.study.stage1 import heldout_clips, run_stage1, stage1_config
    from navsim_wajepa.train.pretrain import Stage1Module

    plain = StudySettings.quick().with_overrides(stage1_steps=8, stage1_curve_clips=12)
    curved = plain.with_overrides(stage1_curve=(4, 8))
    a = run_stage1(quick_world, tmp_path / "plain", plain, {}, seed=1)
    b = run_stage1(quick_world, tmp_path / "curved", curved, {}, seed=1)
    assert a["losses"] == b["losses"] and len(b["losses"]) == 8  # measuring does not move training
    assert a["curve"] == [] and [p["step"] for p in b["curve"]] == [4, 8]
    clips = heldout_clips(quick_world, stage1_config(quick_world, tmp_path / "x", curved, {}, 1), 12)
    assert clips.dtype == torch.uint8 and clips.shape[0] == 12
    again = heldout_stage1_loss(Stage1Module.load_model(b["checkpoint"]), clips, seed=1)
    assert again == pytest.approx(b["curve"][-1]["loss"], rel=1e-5)  # the last point is the saved weights' loss
    assert b["curve"][0]["loss"] != b["curve"][1]["loss"]


def test_curve_points_do_not_change_what_the_mlp_learns():
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(200, 8, generator=g), torch.randn(200, 8, 3, generator=g)
    seen = []
    plain = train_ego_mlp(x, y, steps=30, hidden=32, seed=3)
    curved = train_ego_mlp(x, y, steps=30, hidden=32, seed=3, at_steps=(10, 20, 30),
                           on_step=lambda step, m: seen.append((step, float(m(x).abs().mean()))))
    assert [s for s, _ in seen] == [10, 20, 30]
    for a, b in zip(plain.parameters(), curved.parameters()):
        assert torch.equal(a, b)


def test_a_curve_measurement_restores_the_training_mode_and_the_global_rng():
    model = torch.nn.Dropout(0.5).train()
    before = torch.get_rng_state()
    out = measure_without_side_effects(lambda m: {"training": m.training, "draw": float(torch.rand(1))}, model)
    assert out["training"] is False and model.training is True
    assert torch.equal(torch.get_rng_state(), before)


def test_mlp_training_with_a_non_finite_loss_is_an_error_naming_the_step():
    x, y = torch.randn(10, 8), torch.full((10, 8, 3), float("nan"))
    with pytest.raises(FloatingPointError, match="non-finite L1 loss .* step 1"):
        train_ego_mlp(x, y, steps=5, hidden=8)


def test_results_json_of_a_resumed_study_equals_an_uninterrupted_one_apart_from_timings(quick_world, tmp_path):
    """A ``--quick`` study killed (SIGKILL) in the middle of a WA-JEPA cell, after its first resume point, and
    resumed with ``--resume`` goes on with that cell alone from that point and writes the same results.json as a
    study that ran through (the RNG comes back with the training state); its curve points are what a separate
    evaluation of the checkpoint saved at that step gives."""
    import shutil

    args = ["--quick", "--planners", "cv,ego_mlp,no_stage1", "--training-seeds", "0", "--stage2-steps", "40",
            "--mlp-steps", "60", "--curve", "20,40", "--keep-curve-checkpoints", "--no-progress", "--threads", "1"]
    cmd = [sys.executable, "-m", "navsim_wajepa.cli", "study"]
    through, killed = tmp_path / "through", tmp_path / "killed"
    for out in (through, killed):
        shutil.copytree(quick_world, out / "world")  # the same world (its stamp matches): not rewritten
    subprocess.run(cmd + args + ["--out", str(through)], check=True, capture_output=True, timeout=600)

    process = subprocess.Popen(cmd + args + ["--out", str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    point = killed / "runs" / "no_stage1" / "seed_0" / RESUME  # written at the end of the cell's first epoch
    deadline = time.time() + 300
    while not point.exists() and process.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert point.exists(), "the study never reached the cell it was meant to be killed in"
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    assert not (killed / "runs" / "no_stage1" / "seed_0" / RECORD).exists()
    done_before = {p: p.read_bytes() for p in (killed / "runs").rglob(RECORD)}
    assert len(done_before) == 2  # cv and the MLP were done
    state = torch.load(point, weights_only=True)  # data, not code: tensors, lists and numbers
    assert state["global_step"] > 0 and any("ResumePoint" in key for key in state["callbacks"])

    again = subprocess.run(cmd + args + ["--out", str(killed)], capture_output=True, text=True, timeout=600)
    assert again.returncode == 2 and "--resume" in again.stderr  # a used folder is not silently extended
    resumed = subprocess.run(cmd + args + ["--out", str(killed), "--resume"], capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert "going on with 1 interrupted cell(s) from their last resume point: no_stage1/seed_0" in resumed.stdout
    record = json.loads((killed / "runs" / "no_stage1" / "seed_0" / RECORD).read_text())
    assert 0 < record["resumed_from_step"] < 40 and not point.exists()  # a done cell keeps its final checkpoint alone
    for path, content in done_before.items():
        assert path.read_bytes() == content, f"{path} was recomputed"

    def comparable(out):
        results = json.loads((out / "results.json").read_text())
        for key in ("timings_s", "table", "plots"):
            results.pop(key)
        results["world"].pop("root")
        return results

    assert comparable(killed) == comparable(through)

    # the curve point at step 20 equals a separate evaluation of the checkpoint saved at step 20
    from navsim_wajepa.agent.agent import WAJEPAAgent
    from navsim_wajepa.study.protocol import planner
    from navsim_wajepa.study.run import SAMPLING, StudyRunner, agent_config, sample_test

    record = json.loads((through / "runs" / "no_stage1" / "seed_0" / RECORD).read_text())
    point = next(p for p in record["curve"] if p["step"] == 20)
    runner = StudyRunner(through, StudySettings.quick().with_overrides(
        planners=("cv", "ego_mlp", "no_stage1"), training_seeds=(0,), stage2_steps=40, mlp_steps=60, curve=(20, 40),
        mlp_curve=(20, 40)), progress=False, resume=True)
    runner.prepare()
    checkpoint = through / "runs" / "no_stage1" / "seed_0" / "curve_checkpoints" / "step_20.ckpt"
    agent = WAJEPAAgent(SAMPLING, agent_config(runner.settings, planner("no_stage1"), runner.stats, None),
                        checkpoint_path=str(checkpoint))
    agent.initialize()
    again = runner._groups_of(sample_test(agent, runner.data, runner.settings.curve_seeds))
    for group in ("all", "vision", "free"):
        for metric, value in point["groups"][group].items():
            if value is not None:
                # float32 sums may differ in their last bits with the thread count of this process
                assert again[group][metric] == pytest.approx(value, rel=1e-6, abs=1e-9), (group, metric)
    assert record["curve"][-1]["groups"] != point["groups"]  # the curve moved between its two points

    # --open-loop-noise per_scene: held-out scene i of seed k draws its own noise, whatever the batching
    shared = sample_test(agent, runner.data, (0, 1))
    own = sample_test(agent, runner.data, (0, 1), noise="per_scene")
    assert own.shape == shared.shape and not np.allclose(own, shared)
    scene = 17  # in the second batch of 16
    features, _ = runner.data.test_set[scene]
    alone = agent.sample_trajectories({k: v.unsqueeze(0) for k, v in features.items()}, [1], scene_seeds=[scene])
    np.testing.assert_allclose(alone[0, 0].numpy(), own[1, scene], rtol=1e-5, atol=1e-6)


def test_the_foreach_adamw_of_both_stages_takes_the_same_steps_as_the_per_parameter_loop(make_agent_config):
    """The optimiser's speed lever (multi-tensor kernels) keeps the maths: after three steps on the same
    batches, every weight equals that of torch's per-parameter AdamW with the same groups."""
    from navsim_wajepa.model.wajepa import WAJEPA
    from navsim_wajepa.train.optim import build_optimizer

    def trained(foreach: bool):
        torch.manual_seed(0)
        model = WAJEPA(make_agent_config().model_config())
        opt = build_optimizer(model, 1e-3, 3e-3, 3e-3, 0.04, 2, 10, 0.01)["optimizer"]
        assert all(g.get("foreach") for g in opt.param_groups)
        if not foreach:
            opt = torch.optim.AdamW(opt.param_groups, betas=(0.9, 0.999), eps=1e-8, foreach=False)
        g = torch.Generator().manual_seed(1)
        for _ in range(3):
            history = torch.randint(0, 255, (2, 4, 4, 3, 32, 64), dtype=torch.uint8, generator=g)
            future = torch.randint(0, 255, (2, 4, 8, 3, 32, 64), dtype=torch.uint8, generator=g)
            loss, _ = model.stage2_loss(model.encode_context(history), future, torch.randn(2, 8, 3, generator=g),
                                        torch.randn(2, 4, 3, generator=g), torch.randn(2, 8, generator=g),
                                        generator=torch.Generator().manual_seed(2))
            opt.zero_grad()
            loss.backward()
            opt.step()
        return [p.detach().clone() for p in model.parameters()]

    for a, b in zip(trained(True), trained(False)):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_the_pdms_sub_score_table_is_read_from_navsim_csv_columns_not_recomputed(tmp_path):
    """The study's PDMS breakdown averages NAVSIM's own columns: its PDMS is the mean of the ``score`` column
    even where that is not the product of the sub-scores' PDMS formula (here random), and every sub-score is
    the mean of its column over the group's tokens, then over sampling seeds."""
    from test_stats import TOKENS, write_one_stage_csv

    from navsim_wajepa.study.metrics import group_masks
    from navsim_wajepa.study.pdms import per_token_rows, sub_score_summary, sub_score_table, sub_scores

    csvs = [write_one_stage_csv(tmp_path / f"seed{i}.csv", 0.5, seed=i) for i in range(2)]
    rows = [per_token_rows(c) for c in csvs]
    assert list(rows[0].index) == list(TOKENS)  # the summary row is not a token
    assert "average_all_frames" not in rows[0].index
    tags = ["red_light" if i % 2 else "free" for i in range(len(TOKENS))]
    masks = group_masks(tags)
    per_run = sub_scores(rows, list(TOKENS), masks)
    for column in ("score", "no_at_fault_collisions", "ego_progress", "two_frame_extended_comfort"):
        expected_all = np.mean([r[column].mean() for r in rows])
        expected_vision = np.mean([r[column].iloc[1::2].mean() for r in rows])
        assert per_run["all"][column] == pytest.approx(expected_all)
        assert per_run["vision"][column] == pytest.approx(expected_vision)
    summary = sub_score_summary([per_run, per_run])
    table = sub_score_table({"wajepa": {"sub_scores": summary}})
    assert table.splitlines()[0] == "| planner | NC | DAC | DDC | TLC | EP | TTC | LK | HC | EC | PDMS |"
    assert f"{per_run['all']['score']:.3f}" in table.splitlines()[2]


def test_the_pdms_goal_is_wajepa_above_each_baseline_in_the_mean_with_the_intervals_reported_beside_it():
    from navsim_wajepa.study.pdms import pdms_goals

    def planner(mean, low, high):
        return {"summary": {"all": {"mean": mean, "ci95_low": low, "ci95_high": high, "n": 3}}}

    planners = {"wajepa": planner(0.82, 0.76, 0.88), "blind": planner(0.80, 0.77, 0.82),
                "ego_mlp": planner(0.79, 0.78, 0.80), "cv": {"summary": {"all": {"mean": 0.58, "ci95_low": None,
                                                                                  "ci95_high": None, "n": 1}}}}
    checks = {c["goal"].split()[-1]: c for c in pdms_goals(planners)}
    assert set(checks) == {"blind's", "ego_mlp's", "cv's"} and all(c["met"] for c in checks.values())
    assert not checks["blind's"]["numbers"]["intervals_apart"] and checks["cv's"]["numbers"]["intervals_apart"]
    planners["ego_mlp"] = planner(0.83, 0.82, 0.84)  # higher is better: an MLP above WA-JEPA fails the goal
    assert [c["met"] for c in pdms_goals(planners)] == [True, False, True]
    assert pdms_goals({"blind": planners["blind"]}) == []  # no WA-JEPA scored: no goal to judge
    twin = pdms_goals({"regression": planner(0.85, 0.84, 0.86), "regression_blind": planner(0.84, 0.80, 0.88)})
    assert [c["goal"] for c in twin] == ["PDMS (NAVSIM, all held-out scenes): regression above regression_blind's"]
    assert twin[0]["met"] and not twin[0]["numbers"]["intervals_apart"]  # above in the mean, intervals overlapping


def test_the_papers_ablation_claims_are_judged_in_pdms_for_every_ablation_scored_higher_is_better():
    from navsim_wajepa.study.pdms import PDMS_PLANNERS, pdms_goals
    from navsim_wajepa.study.protocol import PLANNER_KEYS

    assert set(PDMS_PLANNERS) == set(PLANNER_KEYS)  # the ablations are scored too

    def planner(mean, low, high):
        return {"summary": {"all": {"mean": mean, "ci95_low": low, "ci95_high": high, "n": 3}}}

    planners = {"wajepa": planner(0.82, 0.80, 0.84), "no_stage1": planner(0.70, 0.66, 0.74),
                "cascaded": planner(0.83, 0.81, 0.85)}
    checks = {c["goal"]: c for c in pdms_goals(planners)}
    assert set(checks) == {"paper's claim Stage 1 > no Stage 1 (PDMS, NAVSIM, all held-out scenes)",
                           "paper's claim joint > cascaded (PDMS, NAVSIM, all held-out scenes)"}  # regression: not scored
    stage1 = checks["paper's claim Stage 1 > no Stage 1 (PDMS, NAVSIM, all held-out scenes)"]
    assert stage1["met"] and stage1["numbers"]["intervals_apart"]
    joint = checks["paper's claim joint > cascaded (PDMS, NAVSIM, all held-out scenes)"]
    assert not joint["met"] and not joint["numbers"]["intervals_apart"]


def test_the_attentive_probe_reads_a_tag_that_is_in_the_features_and_stays_at_chance_when_none_is():
    """The probe's instrument check: a tag written into one token of the features is learned (balanced
    accuracy near 1 on held-out scenes); constant features (the blind encoder's case) give chance."""
    from navsim_wajepa.study.probe import chance_level, probe_scores, tag_labels, train_probe
    from navsim_wajepa.world import SITUATIONS

    g = torch.Generator().manual_seed(0)
    tags = [SITUATIONS[i % 3] for i in range(240)]
    labels = tag_labels(tags)
    features = torch.randn(240, 6, 16, generator=g) * 0.1
    features[torch.arange(240), 2, labels] += 2.0  # token 2 carries the tag
    probe = train_probe(features[:160], labels[:160], steps=200, seed=0)
    assert probe_scores(probe, features[160:], labels[160:])["balanced_accuracy"] > 0.9
    constant = torch.ones(240, 6, 16)
    probe = train_probe(constant[:160], labels[:160], steps=100, seed=0)
    scores = probe_scores(probe, constant[160:], labels[160:])
    assert scores["balanced_accuracy"] == pytest.approx(chance_level(tags[160:]))
    assert scores["recall_pedestrian"] is None  # a tag absent from the held-out scenes has no recall
    with pytest.raises(ValueError, match="cut_in"):
        tag_labels(["free", "cut_in"])


def test_a_stage1_only_report_shows_the_stage1_curve_and_the_budget_the_rule_reads_from_it():
    from navsim_wajepa.study.curves import stage1_curve_summary
    from navsim_wajepa.study.report import results_table

    runs = [[{"step": 100, "loss": 0.30}, {"step": 200, "loss": 0.20}, {"step": 400, "loss": 0.199}],
            [{"step": 100, "loss": 0.32}, {"step": 200, "loss": 0.21}, {"step": 400, "loss": 0.209}]]
    curve = stage1_curve_summary(runs, samples_per_step=16)
    assert curve["budget_step"] == 400 and curve["samples"] == [1600, 3200, 6400]
    results = {"settings": {"stage1_curve_clips": 256}, "world": {}, "planners": {}, "goals": [],
               "stage1_curves": {"paper": curve}, "budget_rule": {"stage1_steps": curve["budget_step"]}}
    table = results_table(results)
    assert "Stage 1 `paper`" in table and "400 steps (6400 samples)" in table
    assert "**400 steps**" in table and "ADE [m]" not in table and "Goals" not in table
    results["budget_rule"] = {"stage2_steps": None}
    assert "**not found**" in results_table(results)


def test_the_curve_table_names_sampling_seeds_only_when_a_sampled_planner_has_a_curve():
    from navsim_wajepa.study.report import curves_table

    curve = {"steps": [100, 200], "samples": [1600, 3200], "converged": [True],
             "groups": {"all": [{"mean": 1.0, "low": 0.9, "high": 1.1, "n": 1}] * 2}}
    results = {"settings": {"curve_seeds": [0, 1, 2]}, "planners": {"ego_mlp": {"label": "ego-status MLP"},
                                                                   "blind": {"label": "WA-JEPA blind"}},
               "curves": {"ego_mlp": curve}}
    header = curves_table(results)[0]
    assert "deterministic planners, no sampling" in header and "[0, 1, 2]" not in header
    results["curves"]["blind"] = curve
    header = curves_table(results)[0]
    assert "WA-JEPA's sampling seeds [0, 1, 2]" in header


def test_a_stage1_cell_stopped_part_way_goes_on_from_its_resume_point_to_the_same_losses_and_curve(quick_world, tmp_path,
                                                                                                    monkeypatch):
    """A Stage-1 cell writes a resume point every eighth of its budget (its epochs are longer than its budget);
    stopped after one and resumed, it reaches the losses and held-out curve of a cell that ran through."""
    import dataclasses

    import pytorch_lightning as pl

    import navsim_wajepa.study.stage1 as stage1
    from navsim_wajepa.study.stage1 import run_stage1, stage1_resume_every

    settings = dataclasses.replace(StudySettings.quick(), stage1_steps=12, stage1_curve=(4, 12), stage1_curve_clips=16,
                                   batch_size=4)
    assert stage1_resume_every(2000) == 250 and stage1_resume_every(settings.stage1_steps) == 1
    through = run_stage1(quick_world, tmp_path / "through", settings, {}, 0)

    class Stop(Exception):
        pass

    class StopAt7(pl.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            if trainer.global_step == 7:
                raise Stop()  # as a kill would: after the resume point of step 6, before step 7's

    real = stage1.run_pretrain
    monkeypatch.setattr(stage1, "run_pretrain", lambda cfg, extra_callbacks=(): real(cfg, [StopAt7(), *extra_callbacks]))
    with pytest.raises(Stop):
        run_stage1(quick_world, tmp_path / "stopped", settings, {}, 0)
    monkeypatch.setattr(stage1, "run_pretrain", real)
    point = tmp_path / "stopped" / RESUME
    assert torch.load(point, weights_only=True)["global_step"] == 6
    resumed = run_stage1(quick_world, tmp_path / "stopped", settings, {}, 0, resume_from=point)
    assert resumed["resumed"]["resumed_from_step"] == 6
    assert len(resumed["losses"]) == 12
    np.testing.assert_allclose(resumed["losses"], through["losses"], rtol=0, atol=1e-6)
    assert [p["step"] for p in resumed["curve"]] == [4, 12]
    np.testing.assert_allclose([p["loss"] for p in resumed["curve"]], [p["loss"] for p in through["curve"]], atol=1e-6)
