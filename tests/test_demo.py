"""`wajepa demo --quick` end to end: vision world -> Stage 1 -> Stage 2 (WA-JEPA and its blind twin)
-> 10-seed evaluation against constant velocity and the ego-status MLP -> plots."""

from __future__ import annotations

import json

from navsim_wajepa.cli import main


def test_demo_quick_runs_end_to_end_and_prints_wajepa_blind_mlp_and_constant_velocity(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    for row in ("| WA-JEPA (Stage 1 + Stage 2) |", "| WA-JEPA blind |", "| ego-status MLP |", "| constant velocity |"):
        assert row in printed, row
    assert "ADE vision [m]" in printed and "Delta_dir" in printed and "95% t-confidence interval" in printed
    for name in ("bev_vision_scenes.png", "situation_ade.png", "pca_future_latents.png", "loss_curves.png",
                 "results.json", "results.md"):
        path = out / name
        assert path.is_file() and path.stat().st_size > 500, name
    results = json.loads((out / "results.json").read_text())
    planners = results["planners"]
    assert set(planners) == {"cv", "ego_mlp", "wajepa", "blind"}
    wajepa, cv = planners["wajepa"]["summary"]["all"]["ade"]["mean"], planners["cv"]["summary"]["all"]["ade"]["mean"]
    assert wajepa < cv, (wajepa, cv)
    assert results["world"]["test_scenes_per_group"]["vision"] > 0
    assert results["wa_jepa_ade_seed_statistics"]["n"] == 10 and len(results["wa_jepa_per_seed_ade"]) == 10
    assert set(results["temporal_metrics"]) == {"flow", "regression"}
    stage2 = results["stage2_losses"]["wajepa/seed_0"]
    assert sum(stage2[-20:]) / 20 < 0.5 * sum(stage2[:5]) / 5
