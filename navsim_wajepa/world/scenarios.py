"""Scenario mixes of the synthetic world (``wajepa make-world --scenarios NAME``).

A mix sets how often the situations that decide the next seconds of driving occur, and how
visible their cues are. ``default`` is the world as it has always been written (a NAVSIM smoke
benchmark: junctions, lights, a lead car in half of the logs, curves). ``vision`` is the world of
``wajepa study``: in a large share of its scenes the next 4 s are set by something that the
history frames of the cameras show and the ego's own status does not:

- red lights that the ego brakes for late and firmly (it cruises until the stop is needed), on
  oversized signal heads (2.2 m lit panels) that stay visible at the study's 32 x 64 input resolution;
- a stationary work truck in the ego's lane (bright orange) that the ego stops behind, and that
  drives off a few seconds after the ego has stopped;
- groups of three to six pedestrians in high-visibility clothes crossing in front of the ego, at a
  zebra crossing between junctions or at the entry of a junction it passes on green;
- a lead vehicle that brakes hard now and then, with brake lights, followed by an ego with a
  human reaction time (so the ego's own status shows the braking only after the cameras do);
- more and sharper road curves.

Obstacles and crossing pedestrians are placed only in logs without a lead vehicle, so that one
vehicle never has to negotiate another's incident. Every random draw a mix adds comes from its
own generator, so the ``default`` mix writes byte-identical worlds to those written before mixes
existed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple


@dataclass(frozen=True)
class ScenarioMix:
    """Frequencies and cue sizes of one scenario mix (see the module docstring)."""

    name: str
    red_light_probability: float = 0.45  # per junction on the route: the ego's light is red when it comes
    lead_probability: float = 0.5  # per log: a lead vehicle ahead of the ego on its route
    lead_braking_events: Tuple[int, int] = (0, 0)  # inclusive range of hard-braking events of the lead
    lead_braking_decel: Tuple[float, float] = (2.0, 3.5)  # m/s^2
    obstacle_probability: float = 0.0  # per log without a lead: a stationary truck in the ego's lane
    pedestrian_probability: float = 0.0  # per junction passed on green, logs without a lead: a group crossing
    brake_onset: Tuple[float, float] = (0.4, 0.4)  # stops start when needed decel >= this x decel_comfort
    reaction_time: Tuple[float, float] = (0.0, 0.0)  # s: the ego perceives the vehicle ahead this late
    curve_counts: Tuple[int, ...] = (0, 1, 1, 2)  # curves per road, drawn uniformly from this tuple
    curve_angle_deg: Tuple[float, float] = (15.0, 70.0)
    curve_length_per_rad: Tuple[float, float] = (120.0, 220.0)  # m per radian: the curve's minimum radius is half
    signal_head_size: Tuple[float, float, float] = (0.45, 0.45, 1.1)  # depth, width, height [m]
    brake_lights: bool = False  # vehicles braking harder than BRAKE_LIGHT_DECEL show a red bar at the rear

    @property
    def has_incidents(self) -> bool:
        """Whether logs without a lead vehicle get obstacles or crossing pedestrians."""
        return self.obstacle_probability > 0 or self.pedestrian_probability > 0


BRAKE_LIGHT_DECEL = 0.8  # m/s^2

SCENARIO_MIXES: Dict[str, ScenarioMix] = {
    "default": ScenarioMix("default"),
    "vision": ScenarioMix(
        "vision",
        red_light_probability=0.5,
        lead_probability=0.45,
        lead_braking_events=(1, 2),
        obstacle_probability=0.5,
        pedestrian_probability=0.8,
        brake_onset=(0.8, 0.95),
        reaction_time=(0.5, 0.9),
        curve_counts=(1, 1, 2, 2),
        curve_angle_deg=(25.0, 80.0),
        curve_length_per_rad=(70.0, 140.0),
        signal_head_size=(0.4, 2.2, 2.2),
        brake_lights=True,
    ),
}


def scenario_mix(name: str) -> ScenarioMix:
    """The scenario mix called ``name`` (a clear error naming the choices otherwise)."""
    if name not in SCENARIO_MIXES:
        raise ValueError(f"unknown scenario mix {name!r}; choose one of {sorted(SCENARIO_MIXES)}")
    return SCENARIO_MIXES[name]
