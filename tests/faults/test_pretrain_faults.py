"""``wajepa pretrain``: bad overrides, a used output folder, bad ``--resume`` checkpoints, a diverged
run and data without training batches; each a named error and a non-zero exit, never a checkpoint
path printed as if the run had succeeded."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from _openscene_fixture import write_openscene_tree

from navsim_wajepa.model.wajepa import WAJEPA

BASE = {"data.image_size": "[32,64]", "data.batch_size": 2, "data.val_fraction": 0.34,
        "trainer.enable_progress_bar": "false", "trainer.log_every_n_steps": 1, "trainer.max_steps": 1,
        "trainer.check_val_every_n_epoch": 1000, "trainer.enable_model_summary": "false",
        "model.predictor_width": 32, "model.predictor_depth": 2, "model.predictor_heads": 4}


def _args(root, out, **extra):
    values = {**BASE, "data.root": str(root), "output_dir": str(out), **extra}
    return ["--config-name", "pretrain_tiny", *(f"{k}={v}" for k, v in values.items())]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("stage1_faults")
    write_openscene_tree(root, num_frames={"log_a": 16, "log_b": 14, "log_c": 14})
    return root


@pytest.fixture(scope="module")
def trained_run(data_root, tmp_path_factory):
    """One finished one-step run: (output folder, its last.ckpt)."""
    from navsim_wajepa.cli import main

    out = tmp_path_factory.mktemp("trained") / "run"
    assert main(["pretrain", *_args(data_root, out)]) == 0
    return out, out / "checkpoints" / "last.ckpt"


CONFIG_ROWS = {
    "optim.lr_predictor=-1": "optim.lr_predictor=-1",
    "trainer.max_steps=abc": "trainer.max_steps='abc'",
    "data.image_size=[64]": "data.image_size=[64]",
    "data.batch_size=0": "data.batch_size=0",
}


@pytest.mark.parametrize("override", sorted(CONFIG_ROWS))
def test_a_bad_override_is_named_before_anything_is_written(override, tmp_path, run_wajepa):
    key, value = override.split("=", 1)
    code, out, err = run_wajepa("pretrain", *_args("/nonexistent", tmp_path / "run", **{key: value}))
    assert code == 2 and CONFIG_ROWS[override] in err and "Traceback" not in err, err
    assert not (tmp_path / "run").exists()


def test_resume_of_an_empty_file_is_a_named_error(tmp_path, run_wajepa):
    empty = tmp_path / "empty.ckpt"
    empty.write_bytes(b"")
    code, _, err = run_wajepa("pretrain", "--resume", empty, *_args("/nonexistent", tmp_path / "run"))
    assert code == 2 and str(empty) in err and "Traceback" not in err


def test_a_used_output_dir_is_refused_unless_resume_or_overwrite(trained_run, data_root, run_wajepa):
    out, last = trained_run
    before = last.read_bytes()
    code, _, err = run_wajepa("pretrain", *_args(data_root, out))
    assert code == 2 and "holds an earlier run" in err and str(out) in err
    assert last.read_bytes() == before and not (out / "checkpoints" / "last-v1.ckpt").exists()


def test_overwrite_makes_last_ckpt_the_new_runs(trained_run, data_root, tmp_path, run_wajepa):
    out = tmp_path / "copy"
    shutil.copytree(trained_run[0], out)
    code, stdout, err = run_wajepa("pretrain", "--overwrite", *_args(data_root, out, seed=5))
    assert code == 0, err
    assert f"Stage-1 checkpoint: {out / 'checkpoints' / 'last.ckpt'}" in stdout
    assert not (out / "checkpoints" / "last-v1.ckpt").exists()
    assert "seed: 5" in (out / "config.yaml").read_text()


def test_resume_from_nan_weights_is_refused_naming_the_tensors(trained_run, data_root, tmp_path, run_wajepa):
    ckpt = torch.load(trained_run[1], map_location="cpu", weights_only=False)
    name = next(k for k, v in ckpt["state_dict"].items() if v.is_floating_point())
    ckpt["state_dict"][name] = torch.full_like(ckpt["state_dict"][name], float("nan"))
    bad = tmp_path / "nan.ckpt"
    torch.save(ckpt, bad)
    code, _, err = run_wajepa("pretrain", "--resume", bad, *_args(data_root, tmp_path / "run", **{"trainer.max_steps": 2}))
    assert code == 2 and "non-finite" in err and name in err and str(bad) in err
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_resume_with_another_model_config_names_the_difference(trained_run, data_root, tmp_path, run_wajepa):
    code, _, err = run_wajepa("pretrain", "--resume", trained_run[1],
                              *_args(data_root, tmp_path / "run", **{"model.masking.strategy": "full"}))
    assert code == 2 and "masking" in err and "--allow-config-change" in err


def test_a_nan_loss_stops_the_run_with_a_named_error(data_root, tmp_path, run_wajepa, monkeypatch):
    original = WAJEPA.stage1_loss

    def diverged(self, *args, **kwargs):
        loss, logs = original(self, *args, **kwargs)
        return loss * float("nan"), {**logs, "L_future": loss * float("nan")}

    monkeypatch.setattr(WAJEPA, "stage1_loss", diverged)
    code, out, err = run_wajepa("pretrain", *_args(data_root, tmp_path / "run"))
    assert code == 1 and "Stage-1 training step 0: the loss is nan" in err and "L_future" in err
    assert "Stage-1 checkpoint" not in out


def test_no_training_batches_is_an_error_not_an_empty_checkpoint_path(tmp_path, run_wajepa):
    root = tmp_path / "data"
    write_openscene_tree(root, num_frames={"log_a": 12, "log_b": 12})  # one training window, batch of 2
    code, out, err = run_wajepa("pretrain", *_args(root, tmp_path / "run"))
    assert code == 1 and "no training batches" in err and "Stage-1 checkpoint" not in out


def test_skipped_clip_windows_above_the_threshold_are_an_error(tmp_path, run_wajepa):
    root = tmp_path / "data"
    write_openscene_tree(root, num_frames={"log_a": 16, "log_b": 14, "log_c": 14})
    jpeg = sorted((root / "sensor_blobs").rglob("*.jpg"))[5]
    jpeg.unlink()
    code, out, err = run_wajepa("pretrain", *_args(root, tmp_path / "run"))
    assert code == 1 and "skipped clip windows" in err and "missing image" in err and "max_skipped_fraction" in err
    code, out, err = run_wajepa("pretrain", *_args(root, tmp_path / "run", **{"data.max_skipped_fraction": 1.0}))
    assert code == 0 and "skipped clip windows:" in out and "%" in out


def _logged_steps(out: Path):
    """Every scalar ``_logger`` wrote under ``out`` (all TensorBoard versions of the folder, or the CSV
    logger's ``metrics.csv`` without tensorboard): {tag: [(step, value), ...]} in step order."""
    found = {}
    try:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ModuleNotFoundError:  # _logger falls back to CSVLogger
        import csv

        for table in sorted(out.glob("csv/version_*/metrics.csv")):
            with table.open(newline="") as f:
                for row in csv.DictReader(f):
                    for tag, value in row.items():
                        if tag != "step" and value != "":
                            found.setdefault(tag, []).append((int(row["step"]), float(value)))
    else:
        for version in sorted(out.glob("tensorboard/version_*")):
            events = EventAccumulator(str(version))
            events.Reload()
            for tag in events.Tags()["scalars"]:
                found.setdefault(tag, []).extend((e.step, e.value) for e in events.Scalars(tag))
    return {tag: sorted(rows, key=lambda r: r[0]) for tag, rows in found.items()}


EPOCH = 4  # training batches per epoch in data_root (asserted below on the uninterrupted run)


@pytest.fixture(scope="module")
def uninterrupted_logs(data_root, tmp_path_factory):
    """The scalars of uninterrupted 2*EPOCH-step runs, by trainer.check_val_every_n_epoch (run once each)."""
    from navsim_wajepa.cli import main

    runs = {}

    def logs(val_every: int):
        if val_every not in runs:
            out = tmp_path_factory.mktemp("uninterrupted") / "run"
            extra = {"trainer.max_steps": 2 * EPOCH, "trainer.check_val_every_n_epoch": val_every}
            assert main(["pretrain", *_args(data_root, out, **extra)]) == 0
            runs[val_every] = _logged_steps(out)
            ends = [step for step, _ in runs[val_every]["train/loss_epoch"]]
            assert ends == [EPOCH - 1, 2 * EPOCH - 1]  # the data's epoch length
        return runs[val_every]

    return logs


# (steps before the interruption, trainer.check_val_every_n_epoch): last.ckpt written by on_train_end
# inside an epoch and after one; and written in an epoch's end hooks, as with pretrain.yaml's validation
# every epoch (each failed before the fix: the epoch counter one ahead, a phantom one-batch epoch, a gap)
RESUMES = {"mid_epoch": (EPOCH - 1, 1000), "at_an_epoch_end": (EPOCH, 1000),
           "at_an_epoch_end_validating_every_epoch": (EPOCH, 1)}


@pytest.mark.parametrize("case", sorted(RESUMES))
def test_resume_logs_continue_at_the_next_step(case, data_root, uninterrupted_logs, tmp_path, run_wajepa):
    """A run of ``first`` steps resumed from its last.ckpt to 2*EPOCH steps, into the same output_dir as
    the README's --resume, logs train/loss at exactly the steps 0..2*EPOCH-1, each once, as the uninterrupted
    run does; and from the resume on, every scalar (the epoch counter, the epoch-mean loss, val/*) at the
    steps, and the epoch counter with the values, of the uninterrupted run."""
    first, val_every = RESUMES[case]
    out = tmp_path / "run"
    extra = {"trainer.check_val_every_n_epoch": val_every}
    code, _, err = run_wajepa("pretrain", *_args(data_root, out, **extra, **{"trainer.max_steps": first}))
    assert code == 0, err
    code, _, err = run_wajepa("pretrain", "--resume", out / "checkpoints" / "last.ckpt",
                              *_args(data_root, out, **extra, **{"trainer.max_steps": 2 * EPOCH}))
    assert code == 0, err
    resumed, uninterrupted = _logged_steps(out), uninterrupted_logs(val_every)
    steps = [step for step, _ in resumed["train/loss_step"]]
    assert steps == list(range(2 * EPOCH)) == [step for step, _ in uninterrupted["train/loss_step"]]
    assert set(resumed) == set(uninterrupted)
    for tag, rows in uninterrupted.items():
        after = [(s, round(v, 4) if tag == "epoch" else None) for s, v in resumed[tag] if s >= first]
        expected = [(s, round(v, 4) if tag == "epoch" else None) for s, v in rows if s >= first]
        assert after == expected, f"{tag} after resuming at step {first}"
