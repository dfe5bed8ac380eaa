"""A situation is declared once (``world.situations.DECLARED``) and everything reads that declaration:
a toy situation added in a few lines reaches the scene tags, the world's shares, the study's groups
and its report."""

from __future__ import annotations

import numpy as np
import pytest

from navsim_wajepa.world import situations
from navsim_wajepa.world.logs import build_log_world
from navsim_wajepa.world.scenarios import scenario_mix
from navsim_wajepa.world.situations import Situation

TOY = "toy_every_fifth_frame"


@pytest.fixture
def with_toy_situation(monkeypatch):
    """The few lines it takes: one more entry in the declaration (highest priority, a vision tag)."""
    toy = Situation(TOY, vision=True, priority=0, condition=lambda horizon: horizon.frame % 5 == 0)
    monkeypatch.setattr(situations, "DECLARED", situations.DECLARED + (toy,))


def test_the_tag_lists_are_read_from_the_one_declaration():
    declared = situations.DECLARED
    assert situations.situation_tags() == tuple(s.tag for s in declared)
    assert situations.vision_situations() == tuple(s.tag for s in declared if s.vision)
    ranked = sorted((s for s in declared if s.priority is not None), key=lambda s: s.priority)
    assert situations.priority_order() == tuple(s.tag for s in ranked)
    assert [s.tag for s in declared if s.priority is None] == [situations.FREE]
    assert {"red_light", "obstacle", "pedestrian", "lead_vehicle", "curve"} <= set(situations.vision_situations())
    assert (situations.SITUATIONS, situations.VISION_SITUATIONS, situations.PRIORITY) == (
        situations.situation_tags(), situations.vision_situations(), situations.priority_order())


def test_the_study_has_no_tag_list_of_its_own():
    """No module outside world/situations.py spells out the vision tags (study/run.py once did)."""
    from pathlib import Path

    import navsim_wajepa

    package = Path(navsim_wajepa.__file__).parent
    literal = '"red_light", "obstacle", "pedestrian"'
    offenders = [str(p.relative_to(package)) for p in package.rglob("*.py")
                 if p.name != "situations.py" and literal in p.read_text()]
    assert offenders == []


def test_a_toy_situation_reaches_the_tags_the_study_groups_and_the_report(with_toy_situation):
    from navsim_wajepa.study.metrics import group_masks, group_names, group_values, over_training_seeds
    from navsim_wajepa.study.report import results_table

    world = build_log_world("toy", 0, 3, 30, scenario_mix("default"))
    entries = situations.log_situations(world.net, world.ego, world.frame_tokens, world.tracks)
    tags = [e["tag"] for e in entries]
    assert tags.count(TOY) == len([e for e in entries if e["frame"] % 5 == 0]) > 0  # the tags
    assert situations.situation_shares(entries)[TOY] > 0  # the world's situations.json shares
    assert situations.situation_shares(entries)["vision"] >= situations.situation_shares(entries)[TOY]

    masks = group_masks(tags)  # the study's groups
    assert TOY in group_names() and masks[TOY].sum() == tags.count(TOY) and masks["vision"][masks[TOY]].all()

    scene_metrics = {m: np.random.default_rng(0).random((2, len(tags)))
                     for m in ("ade", "fde", "collision_rate", "drivable_area_violation_rate")}
    runs = [group_values(scene_metrics, masks)]
    results = {"settings": {"sampling_seeds": [0, 1], "training_seeds": [0]},
               "world": {"test_scenes": len(tags), "train_scenes": 0,
                         "test_scenes_per_group": {g: int(m.sum()) for g, m in masks.items()}},
               "planners": {"cv": {"label": "constant velocity", "runs": runs, "summary": over_training_seeds(runs)}},
               "goals": []}
    table = results_table(results)  # the report
    assert f"{TOY} (n={tags.count(TOY)})" in table


def test_a_situation_with_an_unknown_cause_is_refused_naming_the_causes():
    with pytest.raises(ValueError, match=r"situation 'cut_in': cause 'cut_in' is not one of traffic.CAUSES \['free'"):
        Situation("cut_in", vision=True, priority=3, cause="cut_in")
