"""`wajepa demo --quick` end to end: world -> Stage 1 -> Stage 2 -> 10-seed evaluation -> plots."""

from __future__ import annotations

import json

from navsim_wajepa.cli import main


def test_demo_quick_runs_end_to_end_and_the_trained_agent_beats_constant_velocity(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "| WA-JEPA (mean of 10 seeds) |" in printed and "| constant velocity |" in printed
    assert "Delta_dir" in printed and "95% t-confidence interval" in printed
    for name in ("bev_trajectories.png", "pca_future_latents.png", "loss_curves.png", "results.json", "results.md"):
        path = out / name
        assert path.is_file() and path.stat().st_size > 500, name
    results = json.loads((out / "results.json").read_text())
    wajepa, cv = results["open_loop"]["wa_jepa_mean_over_seeds"], results["open_loop"]["constant_velocity"]
    assert wajepa["ade"] < cv["ade"], (wajepa, cv)
    assert results["wa_jepa_ade_seed_statistics"]["n"] == 10
    assert len(results["wa_jepa_per_seed"]["ade"]) == 10
    assert set(results["temporal_metrics"]) == {"flow", "regression"}
    stage2 = results["losses"]["stage2"]
    assert sum(stage2[-20:]) / 20 < 0.5 * sum(stage2[:5]) / 5
