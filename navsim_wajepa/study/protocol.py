"""What ``wajepa study`` trains and compares, fixed before any number is looked at.

The world: a ``vision`` scenario-mix world (``world.scenarios``) of training logs and held-out logs,
written as two splits with different world seeds (``study_train``, ``study_test``), so no held-out
road, light plan or incident was ever seen in training.

The planners (``PLANNERS``):

- ``cv``: constant velocity (NAVSIM's ``ConstantVelocityAgent``), deterministic;
- ``ego_mlp``: NAVSIM's ego-status MLP (velocity, acceleration, driving command -> 8 poses, L1);
- ``ego_history_mlp``: the same MLP given the history poses too: exactly WA-JEPA blind's information;
- ``wajepa``: the paper's recipe, Stage 1 (hybrid masks, flow) then Stage 2 (joint, flow, full joint
  attention), the default agent at CPU size;
- ``blind``: identical, with every camera image a constant grey at training and at test (Stage 1 too);
- ``no_stage1``: Stage 2 alone from random weights (no released V-JEPA 2 weights at this size);
- ``regression``: regression instead of flow for the future latents (Stage 1 and Stage 2);
- ``cascaded``: a separate future predictor (Stage 1's) feeding an action-only predictor;
- ``causal``: the causal context (speed variant) instead of full joint attention (Stage 1 and 2);
- ``regression_blind``: ``regression`` with ``blind``'s grey cameras: the twin that tells how much of
  regression's gain comes from the cameras (docs/study.md, "The cameras under regression").

Every trained planner is trained with each of the training seeds and sampled with the sampling seeds.
One CPU-sized configuration serves every variant; only the variant's switch differs.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Dict, Optional, Tuple

from ..agent.config import WAJEPAAgentConfig, agent_preset_overrides

PAPER_RECIPE: Dict[str, Any] = {}  # the agent's defaults are the paper's: joint, flow, full joint attention


@dataclass(frozen=True)
class Planner:
    """One row of the study: its table label, what kind of planner it is, and its switches."""

    key: str
    label: str
    kind: str  # constant_velocity | mlp | wajepa
    agent: Dict[str, Any] = field(default_factory=dict)  # WAJEPAAgentConfig overrides (the variant's switch)
    stage1: Optional[Dict[str, Any]] = None  # Stage-1 model overrides; None: no Stage 1
    mlp_inputs: str = ""  # mlp: "status" or "status+history"


PLANNERS: Tuple[Planner, ...] = (
    Planner("cv", "constant velocity", "constant_velocity"),
    Planner("ego_mlp", "ego-status MLP", "mlp", mlp_inputs="status"),
    Planner("ego_history_mlp", "ego-status + history MLP", "mlp", mlp_inputs="status+history"),
    Planner("wajepa", "WA-JEPA (Stage 1 + Stage 2)", "wajepa", agent=dict(PAPER_RECIPE), stage1={}),
    Planner("blind", "WA-JEPA blind", "wajepa", agent={"blind": True}, stage1={"blind": True}),
    Planner("no_stage1", "WA-JEPA without Stage 1", "wajepa"),
    Planner("regression", "regression instead of flow", "wajepa", agent={"future_objective": "regression"},
            stage1={"future_objective": "regression"}),
    Planner("cascaded", "cascaded instead of joint", "wajepa", agent={"stage2_design": "cascaded"}, stage1={}),
    Planner("causal", "causal context instead of full joint", "wajepa", agent={"causal_context": True},
            stage1={"causal_context": True}),
    Planner("regression_blind", "regression instead of flow, blind", "wajepa",
            agent={"blind": True, "future_objective": "regression"}, stage1={"blind": True, "future_objective": "regression"}),
)
PLANNER_KEYS = tuple(p.key for p in PLANNERS)


def planner(key: str) -> Planner:
    for p in PLANNERS:
        if p.key == key:
            return p
    raise ValueError(f"unknown planner {key!r}; choose from {PLANNER_KEYS}")


OPEN_LOOP_NOISE = ("shared", "per_scene")
# the tiny preset's keys the study sets from its own settings (``image_size``, ``stage2_steps``), so they are not
# part of its agent settings (older records carry them: ``cells.DROPPED_AGENT_KEYS``)
STUDY_SETS_ITSELF = ("image_size", "total_steps")
# where the tiny presets depart from the paper's recipe on the study's evidence (they regress the future latents:
# docs/study.md, "The cameras under regression"), the study does not follow them: its ``wajepa`` is the paper's recipe
# and every variant one switch of it. ``recipe_pins`` gives a variant's value of these keys.
PRESET_NOT_RECIPE = ("future_objective",)


def recipe_pins(switches: Dict[str, Any]) -> Dict[str, Any]:
    """The values of ``PRESET_NOT_RECIPE`` of a variant whose switches (``Planner.agent`` or ``Planner.stage1``)
    are ``switches``: its own where it sets one, the paper's recipe (the agent's defaults) otherwise. What a
    config built on the tiny presets sets, so that it trains and runs the planner, not the preset."""
    defaults = WAJEPAAgentConfig()
    return {key: switches.get(key, getattr(defaults, key)) for key in PRESET_NOT_RECIPE}


# The settings a kind of cell never reads. A done cell is kept by ``--resume``, or taken over from another
# study folder of the same world, when every *other* setting agrees: a blind cell does not depend on the
# MLPs' budget, nor an MLP cell on Stage 2's. Every setting not listed here is read (a new one is, until
# it is listed).
_MLP = ("mlp_steps", "mlp_batch_size", "mlp_curve")
_STAGE1 = ("stage1_steps", "stage1_optim", "stage1_curve", "stage1_curve_clips")
_STAGE2 = ("stage2_steps", "curve", "curve_seeds", "sampling_seeds", "open_loop_noise")
_PROBE = ("probe_steps",)
SETTINGS_NOT_READ: Dict[str, Tuple[str, ...]] = {
    "constant_velocity": _MLP + _STAGE1 + _STAGE2 + _PROBE + ("batch_size",),
    "mlp": _STAGE1 + _STAGE2 + _PROBE + ("batch_size",),
    "wajepa": _MLP + _PROBE,  # a WA-JEPA planner reads its Stage-1 cell's settings too
    "stage1": _MLP + _STAGE2 + _PROBE,
    "probe": _MLP + _STAGE2,
}


@dataclass(frozen=True)
class StudySettings:
    """The study's world, model size and budgets. ``full()`` is the study of ``docs/study.md``;
    ``quick()`` the same protocol on a small world with short training (a smoke run)."""

    train_logs: int = 36
    test_logs: int = 12
    frames: int = 60
    world_seed: int = 0
    render_size: Tuple[int, int] = (128, 72)  # (W, H) of the rendered cameras (the model sees 32 x 64 of them)
    image_size: Tuple[int, int] = (32, 64)  # (H, W) the model sees
    training_seeds: Tuple[int, ...] = (0, 1, 2)
    sampling_seeds: Tuple[int, ...] = tuple(range(10))
    batch_size: int = 16
    # Sized to the 60-minute budget on 2 CPU cores: 21 Stage-2 and 12 Stage-1 runs. A first full run at
    # 400 / 1200 steps took about 36 minutes per training seed (stopped after one seed, results unread).
    stage1_steps: int = 150
    stage2_steps: int = 500
    mlp_steps: int = 3000
    mlp_batch_size: int = 64
    # learning curves (``--curve``): held-out open-loop metrics at these Stage-2 optimiser steps and at these
    # MLP steps, sampled with ``curve_seeds`` (the final evaluation uses every sampling seed)
    curve: Tuple[int, ...] = ()
    mlp_curve: Tuple[int, ...] = ()
    curve_seeds: Tuple[int, ...] = (0,)
    # the noise of the open-loop evaluation (curve points and the final one): "shared", every held-out
    # scene of sampling seed k draws the same noise (what the agent does in NAVSIM with seed k), or
    # "per_scene", scene i of seed k draws its own (``scene_stream_seed(k, i)``). Both estimate the same
    # expected error; per-scene noise does so with far less variance per seed (docs/study.md)
    open_loop_noise: str = "shared"
    # the Stage-1 curve (``--stage1-curve``): the Stage-1 loss on held-out clips at these Stage-1 steps,
    # on at most ``stage1_curve_clips`` clips spread evenly over the held-out logs
    stage1_curve: Tuple[int, ...] = ()
    stage1_curve_clips: int = 256
    # the frozen-feature probe (``probe.py``): its optimiser steps; 0 turns it off
    probe_steps: int = 400
    planners: Tuple[str, ...] = PLANNER_KEYS
    # the CPU-sized WA-JEPA every variant shares: the tiny preset (a 2-block ViT of width 64, a 2-block
    # predictor of width 64) with learning rates for training from scratch on a CPU, not the paper's
    # fine-tuning ones (the preset now has the same: it follows the study, and the study states its own); the
    # image size and the step budget are the settings' own (image_size, stage2_steps), not the preset's
    agent: Dict[str, Any] = field(default_factory=lambda: dict(
        {k: v for k, v in agent_preset_overrides("wa_jepa_agent_tiny").items()
         if k not in STUDY_SETS_ITSELF + PRESET_NOT_RECIPE},
        lr_encoder=1e-3, lr_scene_projector=3e-3, lr_predictor=3e-3, warmup_steps=50))
    stage1_optim: Dict[str, Any] = field(default_factory=lambda: dict(
        lr_encoder=1e-3, lr_scene_projector=3e-3, lr_predictor=3e-3, warmup_steps=20))

    @classmethod
    def full(cls) -> StudySettings:
        return cls()

    @classmethod
    def quick(cls) -> StudySettings:
        # a smoke run: every cell and output of the protocol, each trained a few epochs (the steps were halved
        # from 30 / 60 / 300 / 100 to keep the test suite's largest item small; nothing reads its numbers)
        return cls(train_logs=6, test_logs=3, frames=40, training_seeds=(0, 1), sampling_seeds=(0, 1, 2),
                   stage1_steps=15, stage2_steps=30, mlp_steps=150, probe_steps=50)

    def with_overrides(self, **kwargs: Any) -> StudySettings:
        return replace(self, **kwargs)

    def __post_init__(self) -> None:
        if self.open_loop_noise not in OPEN_LOOP_NOISE:
            raise ValueError(f"--open-loop-noise (StudySettings.open_loop_noise): expected one of {OPEN_LOOP_NOISE}, "
                             f"got {self.open_loop_noise!r}")
        for name, least, expected in (("train_logs", 1, "a positive number of logs"),
                                      ("test_logs", 1, "a positive number of logs"),
                                      ("probe_steps", 0, "a number of optimiser steps >= 0 (0: no probe)")):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                option = "--" + name.replace("_", "-")
                raise ValueError(f"{option} (StudySettings.{name}): expected {expected}, got {value!r}")
        for name, steps, budget in (("curve", self.curve, self.stage2_steps), ("mlp_curve", self.mlp_curve, self.mlp_steps),
                                    ("stage1_curve", self.stage1_curve, self.stage1_steps)):
            beyond = [s for s in steps if s > budget]
            if beyond:
                option = "--" + name.replace("_", "-")
                raise ValueError(f"{option} (StudySettings.{name}): steps {beyond} lie beyond the budget of {budget} "
                                 "steps; raise the budget or drop those curve points")

    def to_dict(self) -> Dict[str, Any]:
        from dataclasses import asdict

        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}
