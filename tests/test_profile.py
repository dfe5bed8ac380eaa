"""``wajepa profile`` and ``scripts/gpu_check.sh`` on the CPU-sized config: FLOPs are counted (attention
included on the CPU), memory and time are measured, and the projections follow their formula."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from navsim_wajepa.eval.counters import LiveTensorBytes, count_flops
from navsim_wajepa.eval.profile import NAVTRAIN_SAMPLES, profile_cli, projections

ROOT = Path(__file__).resolve().parents[1]


def test_flops_are_counted_for_linear_layers_and_for_cpu_attention():
    linear = torch.nn.Linear(4, 8, bias=False)
    x = torch.randn(2, 4)
    assert count_flops(lambda: linear(x))["total"] == 2 * 2 * 4 * 8
    q = k = v = torch.randn(1, 2, 16, 8)
    counted = count_flops(lambda: torch.nn.functional.scaled_dot_product_attention(q, k, v))
    assert counted["attention"] == counted["total"] == 4 * 1 * 2 * 16 * 16 * 8  # QK^T and AV, 2 FLOPs per MAC


@pytest.mark.parametrize("checkpointing", [False, True])
def test_backward_and_recomputed_flops_count_to_the_component_that_ran_them(make_agent_config, checkpointing):
    from navsim_wajepa.agent.agent import WAJEPAAgent
    from navsim_wajepa.devkit import TrajectorySampling
    from navsim_wajepa.eval.profile import components_of, random_inputs

    cfg = make_agent_config(activation_checkpointing=checkpointing)
    agent = WAJEPAAgent(TrajectorySampling(time_horizon=4, interval_length=0.5), cfg).train()
    data = random_inputs(cfg, 1, torch.device("cpu"), torch.Generator().manual_seed(0))
    components = components_of(agent.model)
    forward = count_flops(lambda: agent.compute_loss(data, data, agent.forward(data)), components)["by_component"]
    step = count_flops(lambda: agent.compute_loss(data, data, agent.forward(data)).backward(), components)
    by = step["by_component"]
    assert sum(by.values()) == pytest.approx(step["total"]) and by.get("other", 0.0) < 0.01 * step["total"]
    assert by["EMA target encoder"] == forward["EMA target encoder"]  # no gradient: forward only
    # backward is about twice the forward; recomputing the blocks adds about one forward more
    low = 3.0 if checkpointing else 2.0
    assert by["predictor"] > low * forward["predictor"] and by["online encoder"] > (low - 0.5) * forward["online encoder"]


def test_profile_tiny_measures_the_three_parts_and_projects_gpu_hours(tmp_path, capsys):
    out = tmp_path / "profile.json"
    assert profile_cli(["--tiny", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "stage2_train_step" in printed and "GPU-hours" in printed and "batch that fits" in printed
    result = json.loads(out.read_text())
    parts = {p["name"]: p for p in result["parts"]}
    assert set(parts) == {"stage2_train_step", "stage1_train_step", "sampling_10_seeds_one_scene"}
    for part in parts.values():
        assert part["flops"] > 0 and part["attention_flops"] > 0 and part["seconds"] > 0 and part["mfu"] is None
        assert "predictor" in part["flops_by_component"]
        assert sum(part["flops_by_component"].values()) == pytest.approx(part["flops"])
    stage2 = parts["stage2_train_step"]
    assert {"online encoder", "EMA target encoder"} <= set(stage2["flops_by_component"])
    assert set(result["parameters"]["optimiser_groups"]) == {"encoder", "scene_projector", "predictor"}
    projected = result["projections"]
    expected = NAVTRAIN_SAMPLES * stage2["flops"] / (989e12 * 0.4) / 3600
    assert projected["stage2_navtrain_epoch_gpu_hours"] == pytest.approx(expected)
    doubled = projections(result, mfu=0.2, peak_tflops=989.0, stage1_clips=1000, memory_gb=80)
    assert doubled["stage2_navtrain_epoch_gpu_hours"] == pytest.approx(2 * expected)


def test_profile_compares_the_stage2_step_with_activation_checkpointing_flipped(tmp_path, capsys):
    out = tmp_path / "profile.json"
    assert profile_cli(["--tiny", "--compare-checkpointing", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["activation_checkpointing"] is False  # the tiny preset's setting
    other = result["stage2_other_checkpointing"]
    assert other["activation_checkpointing"] is True and other["name"] == "stage2_train_step"
    stage2 = result["parts"][0]
    # recomputing the blocks in backward does the forward's work twice: more FLOPs, the same parameters
    assert other["flops"] > stage2["flops"]
    assert other["memory_breakdown"]["parameters"] == stage2["memory_breakdown"]["parameters"]
    assert isinstance(result["projections"]["stage2_batch_that_fits_other_checkpointing"], int)
    assert "with it on" in printed


def test_gpu_check_script_runs_on_the_cpu_with_the_tiny_config(tmp_path):
    out = tmp_path / "gpu_check"
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_check.sh"), str(out), "--tiny"], capture_output=True,
                          text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHON": sys.executable})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    report = json.loads((out / "gpu_check.json").read_text())
    assert set(report["profile"]) == {"1", "2", "4"} and report["seeds"]["seeds"] == 10
    assert report["jpeg"]["within_jpeg_tolerance"] is True
    assert set(report["checkpointing"]["settings"]) == {"off", "encoder", "predictor", "both"}
    assert "SDPA under bf16" in (out / "gpu_check.md").read_text()


def test_live_tensor_bytes_counts_allocations_once_not_views_and_forgets_what_is_freed():
    weight = torch.randn(64, 32, requires_grad=True)
    x = torch.randn(16, 64)
    with LiveTensorBytes() as tracked:
        y = x @ weight  # 16 x 32 float32 = 2048 bytes
        view = y.t()
        assert tracked.live == 16 * 32 * 4  # the view and the weight are not allocations
        del y, view
        assert tracked.live == 0
        loss = torch.tanh(x @ weight).sum()  # tanh keeps its output for the backward; the product is freed
        assert tracked.live == 16 * 32 * 4 + 4
        loss.backward()
    assert tracked.peak >= 16 * 32 * 4 + weight.numel() * 4  # the weight's gradient was allocated in the pass


def test_activation_checkpointing_cuts_the_activations_held_by_encoder_and_by_predictor(tmp_path):
    out = tmp_path / "checkpointing.json"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_checkpointing.py"), "--tiny", "--warmup", "0",
                           "--json", str(out)], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    held = {name: row["activation_bytes"] for name, row in json.loads(out.read_text())["settings"].items()}
    assert held["encoder"] < held["off"] and held["predictor"] < held["off"]
    assert held["both"] < min(held["encoder"], held["predictor"])
    # the two savings add up: the components hold their activations independently
    assert held["off"] - held["both"] == (held["off"] - held["encoder"]) + (held["off"] - held["predictor"])
    assert "| both |" in proc.stdout


def test_attention_of_a_training_step_gets_no_mask_and_unit_stride_heads(monkeypatch, make_agent_config):
    """The fused SDPA kernels (flash, memory-efficient) take neither an explicit mask nor heads whose last
    dimension is strided: every attention call of a Stage-2 step (encoder, EMA target, predictor) must
    qualify."""
    from navsim_wajepa.agent.agent import WAJEPAAgent
    from navsim_wajepa.devkit import TrajectorySampling
    from navsim_wajepa.eval.profile import random_inputs

    calls = []
    sdpa = torch.nn.functional.scaled_dot_product_attention

    def recording_sdpa(q, k, v, *args, **kwargs):
        calls.append({"mask": args[0] if args else kwargs.get("attn_mask"),
                      "strides": [t.stride(-1) for t in (q, k, v)], "dtypes": {t.dtype for t in (q, k, v)}})
        return sdpa(q, k, v, *args, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", recording_sdpa)
    cfg = make_agent_config()
    agent = WAJEPAAgent(TrajectorySampling(time_horizon=4, interval_length=0.5), cfg)
    data = random_inputs(cfg, 2, torch.device("cpu"), torch.Generator().manual_seed(0))
    agent.compute_loss(data, data, agent.forward(data)).backward()
    encoder_depth = len(agent.model.encoder.backbone.blocks)
    assert len(calls) >= cfg.predictor_depth + 2 * encoder_depth  # every layer of both encoders and the predictor
    assert all(call["mask"] is None for call in calls)
    assert all(call["strides"] == [1, 1, 1] and len(call["dtypes"]) == 1 for call in calls)
