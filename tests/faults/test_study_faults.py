"""Fault table of ``wajepa study``'s options for cells, resume, budgets and curves: each bad input exits
with code 2, names the option or the file, and changes nothing on disk. (Interruption: a study killed
mid-cell and resumed is ``tests/test_study_cells.py``'s
``test_results_json_of_a_resumed_study_equals_an_uninterrupted_one_apart_from_timings``.)"""

from __future__ import annotations

import json

import pytest

from navsim_wajepa.cli import main
from navsim_wajepa.study.cells import CellStore, fingerprint_digest, settings_fingerprint
from navsim_wajepa.study.protocol import StudySettings


def _run(argv, capsys):
    """``wajepa study ARGV`` as the command line runs it: (exit code, stderr)."""
    try:
        code = main(["study", *[str(a) for a in argv]])
    except SystemExit as exit_:
        code = exit_.code
    return code, capsys.readouterr().err


def _files(root):
    return {str(p): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()} if root.exists() else {}


def _done_cell(out, settings, name="cv/seed_0"):
    store = CellStore(out / "runs", settings_fingerprint(settings.to_dict()))
    store.start(name)
    store.finish(name, {"kind": "planner", "groups": {}})


ROWS = [
    # (argv after --quick --out OUT, what the error must name)
    (["--curve", "500,250"], "--curve"),
    (["--curve", "ten"], "--curve"),
    (["--curve", "30,600"], "beyond the budget"),
    (["--mlp-curve", "0,10"], "--curve"),
    (["--jobs", "0"], "--jobs"),
    (["--threads", "-1"], "--threads"),
    (["--stage2-steps", "-5"], "--stage2-steps"),
    (["--planners", "wa-jepa"], "unknown planner"),
    (["--stage1-curve", "20,10"], "--stage1-curve"),
    (["--stage1-curve", "10,31"], "beyond the budget"),  # --quick's Stage-1 budget is 15 steps
    (["--stage1-only", "--planners", "cv,ego_mlp"], "--stage1-only"),  # nothing with a Stage 1 to run
    (["--stage1-only", "--planners", "wajepa", "--pdms"], "--stage1-only"),  # no planner to score
    (["--set", "agent.no_such_field=1"], "agent.no_such_field is not a setting"),
    (["--set", "model.depth=2"], "got group 'model'"),
    (["--set", "agent.image_size=[16,32]"], "not settable here"),
    (["--set", "agent.lr_encoder=fast"], "is a number"),
    (["--set", "agent.lr_encoder"], "expected agent.KEY=VALUE"),
    (["--set", "agent.encoder_overrides.patch_size=5"], "patch_size must be a positive integer dividing"),
    (["--set", "agent.future_objective=diffusion"], "future_objective must be one of"),
    (["--set", "stage1_optim.lr_encoder=[1"], "is not YAML"),
    (["--train-logs", "0"], "--train-logs"),
    (["--train-logs", "many"], "--train-logs"),
    (["--open-loop-noise", "fresh"], "--open-loop-noise"),
    (["--probe-steps", "-1"], "--probe-steps"),
    (["--probe-steps", "few"], "--probe-steps"),
]


@pytest.mark.parametrize("argv, named", ROWS, ids=[" ".join(r[0]) for r in ROWS])
def test_bad_study_options_exit_2_naming_the_option_and_touch_nothing(tmp_path, capsys, argv, named):
    out = tmp_path / "study"
    code, err = _run(["--quick", "--out", out, "--no-progress", *argv], capsys)
    assert code == 2 and named in err and "Traceback" not in err
    assert not out.exists()


def test_set_changes_the_shared_toy_configuration_and_stage1_builds_the_same_encoder(tmp_path):
    from navsim_wajepa.study.main import apply_setting
    from navsim_wajepa.study.stage1 import stage1_config

    settings = apply_setting(StudySettings.quick(), "agent.encoder_overrides.patch_size=8")
    settings = apply_setting(settings, "stage1_optim.lr_encoder=3e-3")
    assert settings.agent["encoder_overrides"] == {"patch_size": 8} and settings.stage1_optim["lr_encoder"] == 0.003
    assert StudySettings.quick().agent.get("encoder_overrides") in (None, {})  # the default is untouched
    cfg = stage1_config(tmp_path / "world", tmp_path / "out", settings, {}, seed=0)
    assert dict(cfg.model.encoder_overrides) == {"patch_size": 8} and cfg.optim.lr_encoder == 0.003


def test_an_out_path_that_is_a_file_is_refused_and_the_file_kept(tmp_path, capsys):
    target = tmp_path / "results.json"
    target.write_text('{"mine": true}\n')
    code, err = _run(["--quick", "--out", target, "--no-progress"], capsys)
    assert code == 2 and str(target) in err and "is a file" in err and "Traceback" not in err
    assert target.read_text() == '{"mine": true}\n'


def test_a_folder_with_done_cells_needs_resume(tmp_path, capsys):
    out = tmp_path / "study"
    _done_cell(out, StudySettings.quick())
    before = _files(out)
    code, err = _run(["--quick", "--out", out, "--no-progress"], capsys)
    assert code == 2 and "--resume" in err and str(out) in err
    assert _files(out) == before


def test_a_second_study_in_a_folder_another_study_is_writing_is_refused_and_changes_nothing(tmp_path, capsys):
    import os

    from navsim_wajepa.fileio import folder_lock
    from navsim_wajepa.study.main import STUDY_LOCK

    out = tmp_path / "study"
    _done_cell(out, StudySettings.quick(), "no_stage1/seed_0")
    with folder_lock(out, "wajepa study", out / STUDY_LOCK):  # the study that is running
        before = _files(out)
        code, err = _run(["--quick", "--out", out, "--no-progress", "--resume"], capsys)
        assert code == 2 and "another wajepa study is writing this folder" in err and str(out) in err
        assert f"pid {os.getpid()}" in err and "Traceback" not in err
        assert _files(out) == before


def test_resume_with_other_settings_names_every_difference_and_touches_nothing(tmp_path, capsys):
    out = tmp_path / "study"
    _done_cell(out, StudySettings.quick().with_overrides(stage2_steps=70), "no_stage1/seed_0")
    before = _files(out)
    code, err = _run(["--quick", "--out", out, "--no-progress", "--resume", "--stage2-steps", "80"], capsys)
    assert code == 2 and "stage2_steps: 70 -> 80" in err and "cell.json" in err
    assert _files(out) == before
    record = json.loads((out / "runs" / "no_stage1" / "seed_0" / "cell.json").read_text())
    assert record["fingerprint"]["stage2_steps"] == 70


def test_resume_with_more_training_logs_or_other_noise_is_refused_naming_them(tmp_path, capsys):
    out = tmp_path / "study"
    _done_cell(out, StudySettings.quick(), "no_stage1/seed_0")
    before = _files(out)
    code, err = _run(["--quick", "--out", out, "--no-progress", "--resume", "--train-logs", "7",
                      "--open-loop-noise", "per_scene"], capsys)
    assert code == 2 and "train_logs: 6 -> 7" in err and "open_loop_noise: None -> 'per_scene'" in err
    assert _files(out) == before


def test_resume_with_other_probe_steps_is_refused_for_a_done_probe_cell_alone(tmp_path, capsys):
    probed = tmp_path / "probed"
    _done_cell(probed, StudySettings.quick(), "probe_stage1/seed_0")
    before = _files(probed)
    code, err = _run(["--quick", "--out", probed, "--no-progress", "--resume", "--probe-steps", "0"], capsys)
    assert code == 2 and f"probe_steps: {StudySettings.quick().probe_steps} -> 0" in err and _files(probed) == before
    from navsim_wajepa.study.schedule import settings_not_read

    assert "probe_steps" in settings_not_read("ego_mlp/seed_0") and "probe_steps" in settings_not_read("stage1_paper/seed_0")
    assert "probe_steps" not in settings_not_read("probe_stage1/seed_0")

def test_a_setting_added_later_leaves_older_folders_resumable_at_the_value_they_computed_with():
    shared = settings_fingerprint(StudySettings.quick().to_dict())
    assert "open_loop_noise" not in shared  # what a folder written before the setting existed recorded
    per_scene = settings_fingerprint(StudySettings.quick().with_overrides(open_loop_noise="per_scene").to_dict())
    assert per_scene["open_loop_noise"] == "per_scene" and fingerprint_digest(per_scene) != fingerprint_digest(shared)


@pytest.mark.parametrize("argv, named", [(["--training-seeds", "0,a"], "--training-seeds"),
                                         (["--training-seeds", "1,1"], "--training-seeds"),
                                         (["--curve-seeds", "0,-1"], "--curve-seeds"),
                                         (["--threads", "0"], "--threads")])
def test_bad_seed_lists_and_thread_counts_exit_2(tmp_path, capsys, argv, named):
    code, err = _run(["--quick", "--out", tmp_path / "study", "--no-progress", *argv], capsys)
    assert code == 2 and named in err and "Traceback" not in err


@pytest.mark.parametrize("argv, named", [(["--threads", "0"], "--threads"), (["--repeat", "-1"], "--repeat"),
                                         (["--reference", "no-such-commit"], "--reference no-such-commit")])
def test_the_study_step_benchmark_refuses_bad_arguments_before_it_builds_anything(argv, named):
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "scripts" / "bench_study_step.py"
    before = _bench_worktrees(script.parents[1])
    run = subprocess.run([sys.executable, str(script), *argv], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and named in run.stderr and "Traceback" not in run.stderr
    assert _bench_worktrees(script.parents[1]) == before  # no reference worktree left behind


def _bench_worktrees(repo) -> set:
    """The benchmark's reference worktrees of ``repo`` (other worktrees, e.g. a developer's, may come and go)."""
    import subprocess

    listing = subprocess.run(["git", "-C", str(repo), "worktree", "list", "--porcelain"], capture_output=True, text=True).stdout
    return {line.split(" ", 1)[1] for line in listing.splitlines()
            if line.startswith("worktree ") and "bench_study_step_" in line}


def test_a_study_step_benchmark_stopped_by_sigterm_removes_its_reference_worktree(tmp_path):
    """Interruption row of the benchmark: killed (SIGTERM) while it builds its world, it leaves no git
    worktree of the reference commit behind."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]

    before = _bench_worktrees(repo)
    bench = subprocess.Popen([sys.executable, str(repo / "scripts" / "bench_study_step.py"), "--repeat", "1"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not _bench_worktrees(repo) - before and bench.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    assert _bench_worktrees(repo) - before, "the benchmark never created its reference worktree"
    bench.send_signal(signal.SIGTERM)
    assert bench.wait(timeout=60) == 128 + signal.SIGTERM
    assert _bench_worktrees(repo) == before


def test_the_study_pdms_reader_refuses_a_csv_that_wajepa_stats_refuses(tmp_path):
    """The study reads NAVSIM's per-token rows itself (``per_token_rows``); a file that contradicts itself
    (here a token scored twice with two scores, whose mean would be averaged in) is named there too."""
    from test_stats import write_one_stage_csv

    from navsim_wajepa.scoring.score_csv import ScoreCSVError
    from navsim_wajepa.study.pdms import per_token_rows

    csv = write_one_stage_csv(tmp_path / "seed0.csv", 0.5, tokens=["a" * 16, "b" * 16, "a" * 16])
    with pytest.raises(ScoreCSVError) as error:
        per_token_rows(csv)
    assert str(csv) in str(error.value) and "more than once" in str(error.value)


def test_an_interrupted_metric_caching_run_is_cached_again_not_scored(tmp_path, monkeypatch):
    """A metric cache without NAVSIM's metadata CSV is a caching run that was stopped: NAVSIM would score the
    scenes it reached and leave the others out, so the study removes its own partial cache and caches again."""
    import shutil
    from types import SimpleNamespace

    from navsim_wajepa.study import pdms

    root, out = tmp_path / "world", tmp_path / "study"
    (root / "maps").mkdir(parents=True)
    partial = out / "pdms" / "metric_cache"
    (partial / "log_0001").mkdir(parents=True)
    (partial / "log_0001" / "metric_cache.pkl").write_bytes(b"one scene of 564")
    assert not pdms.metric_cache_complete(partial)
    calls = []

    def caching(module, overrides, log, echo):  # what NAVSIM's caching writes last
        calls.append(module)
        assert not (partial / "log_0001").exists()  # the partial cache was removed first
        (partial / "metadata").mkdir(parents=True)
        (partial / "metadata" / "metric_cache_metadata_node_0.csv").write_text("file_name\n")

    monkeypatch.setattr(pdms, "run_navsim_main", caching)
    monkeypatch.setattr(pdms, "_environment", lambda root: None)
    runner = SimpleNamespace(root=root, out=out, predictions={}, data=SimpleNamespace(test_tokens=[], test_tags=[]))
    pdms.score_planners(runner, seeds=[0])
    assert calls == [pdms.METRIC_CACHING_MODULE] and pdms.metric_cache_complete(partial)
    pdms.score_planners(runner, seeds=[0])
    assert len(calls) == 1  # a complete cache is kept

    monkeypatch.setattr(pdms, "run_navsim_main", lambda *a, **k: None)  # a caching run that wrote nothing
    shutil.rmtree(partial)
    with pytest.raises(RuntimeError, match="metadata"):
        pdms.score_planners(runner, seeds=[0])


def test_a_metric_cache_whose_listed_files_cannot_be_opened_from_here_is_named_before_navsim_scores_it(tmp_path, monkeypatch):
    """NAVSIM opens each scene's metric file by the path its metadata CSV lists; one written relative to another
    folder would fail every scene (and NAVSIM then with a KeyError), so the study names the cache and the file."""
    from types import SimpleNamespace

    from navsim_wajepa.study import pdms

    root, out = tmp_path / "world", tmp_path / "study"
    (root / "maps").mkdir(parents=True)
    cache = out / "pdms" / "metric_cache"
    (cache / "metadata").mkdir(parents=True)
    (cache / "log_0001" / "a").mkdir(parents=True)
    (cache / "log_0001" / "a" / "metric_cache.pkl").write_bytes(b"scene")
    listed = ["study/pdms/metric_cache/log_0001/a/metric_cache.pkl"]  # relative to tmp_path, where it was written
    (cache / "metadata" / "metric_cache_metadata_node_0.csv").write_text("file_name\n" + "\n".join(listed) + "\n")
    monkeypatch.setattr(pdms, "run_navsim_main", lambda *a, **k: pytest.fail("NAVSIM must not run"))
    monkeypatch.setattr(pdms, "_environment", lambda root: None)
    runner = SimpleNamespace(root=root, out=out, predictions={}, data=SimpleNamespace(test_tokens=[], test_tags=[]))
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    from navsim_wajepa.scoring.errors import ScoringError

    with pytest.raises(ScoringError, match=r"1 of the 1 scene files.*log_0001/a/metric_cache.pkl.*delete the cache"):
        pdms.score_planners(runner, seeds=[0])
    monkeypatch.chdir(tmp_path)  # from the folder it was written from, the cache is whole
    pdms.score_planners(runner, seeds=[0])

def _edit_record(out, edit):
    path = out / "runs" / "cv" / "seed_0" / "cell.json"
    record = json.loads(path.read_text())
    edit(record)
    path.write_text(json.dumps(record))
    return path


RECORD_ROWS = {  # an edit of a done cell's record, and what the refusal names
    "a digest edited to the new settings, its fingerprint left": (  # accepted as done with them before
        lambda r: r.update(fingerprint_digest=fingerprint_digest(settings_fingerprint(
            StudySettings.quick().with_overrides(stage2_steps=80).to_dict()))), "'fingerprint_digest' is"),
    "a fingerprint edited to the new settings, its digest left": (
        lambda r: r["fingerprint"].update(stage2_steps=80), "'fingerprint_digest' is"),
    "a record of another cell": (lambda r: r.update(cell="cv/seed_1"), "'cell' is 'cv/seed_1'"),
}


@pytest.mark.parametrize("case", sorted(RECORD_ROWS))
def test_resume_refuses_a_cell_record_that_contradicts_itself(case, tmp_path, capsys):
    """A done cell's record carries its settings twice (the fingerprint and its digest) and its name: an
    edited record whose fingerprint now matches the new settings would otherwise pass as done with them."""
    out = tmp_path / "study"
    _done_cell(out, StudySettings.quick().with_overrides(stage2_steps=70))
    edit, named = RECORD_ROWS[case]
    path = _edit_record(out, edit)
    before = _files(out)
    code, err = _run(["--quick", "--out", out, "--no-progress", "--resume", "--stage2-steps", "80"], capsys)
    assert code == 2 and named in err and str(path) in err and "Traceback" not in err, err
    assert _files(out) == before
