"""The embedded synthetic driving world, written in the OpenScene on-disk format.

``write_world(out_dir, ...)`` procedurally builds, per log, a road network (curved two-way
roads with one or two lanes per direction, signalised four-way and T junctions, stub roads,
sidewalks, crosswalks, a car park), drives an ego vehicle along a route through it with an
IDM-style longitudinal controller (cruise, accelerate, brake behind a lead car, stop at red
lights, turn), adds other traffic (own routes, own speeds, obeying the lights), pedestrians
and parked cars, renders all 8 OpenScene pinhole cameras (``render.py``) and writes:

- ``OUT/navsim_logs/<split>/<log>.pkl``: the list of frame dicts NAVSIM reads (2 Hz, µs);
- ``OUT/sensor_blobs/<split>/<log>/CAM_*/<token>.jpg`` and ``MergedPointCloud/<token>.pcd``;
- ``OUT/synthetic_world/<split>/<log>.pkl``: the road network, the ego track and the
  drivable area (shapely WKB, global coordinates) - the ground truth of the world - and the
  situation tag of every scene (``situations.py``); ``situations.json`` beside them lists the
  tags of the whole split by scene token;
- ``OUT/maps/``: nuPlan GPKG maps of the same roads (``maps.py``), for all four locations;
- ``OUT/navsim_config/train_test_split/``: NAVSIM split and scene-filter configs;
- with ``two_stage``: second-stage synthetic scenes (``Scene.save_to_disk`` format).

Conventions (nuPlan / OpenScene): ego frame = rear axle, x forward, y left, z up; headings CCW;
quaternions (w, x, y, z); box yaw and position in the frame's ego coordinates. Right-hand
traffic everywhere (the ``sg-one-north`` map only gets a placeholder road, see ``maps.py``).
Everything is written under a temporary sibling directory and renamed into place at the end.
Every pickle goes through ``write_portable_pickle`` (``navsim_wajepa.fileio``): it names no
``numpy._core`` / ``numpy.core`` module, so a world made under numpy 2 loads in NAVSIM's
numpy-1 environment (as OpenScene does).

Scenario mixes (``scenarios.py``): ``default`` (the NAVSIM smoke benchmark) and ``vision`` (most
scenes set by what only the cameras show: red lights, a stationary truck in the lane, crossing
pedestrians, a braking lead vehicle, curves).

Modules: ``geometry`` (polyline, curve and box-clearance helpers), ``network`` (road network
records and procedural generation), ``traffic`` (lane paths, the IDM driver, traffic lights,
ego and traffic simulation), ``scenarios`` (the mixes), ``incidents`` (obstacles and crossing
pedestrians of the vision mix), ``situations`` (scene tags), ``render`` (camera rig, renderer, lidar), ``logs`` (one log's
world, its frame dicts, sensors and world record), ``two_stage`` (second-stage scenes),
``splits`` (NAVSIM configs, ``WorldInfo``), ``maps`` (nuPlan GPKG maps), ``locations`` (map
locations and their CRS) and ``write`` (``write_world``, ``make_world_cli``). The ego vehicle's
dimensions are ``navsim_wajepa.vehicle``'s.
"""

from __future__ import annotations

from navsim_wajepa.world.locations import LOCATION_CRS, NUPLAN_MAP_LOCATIONS
from navsim_wajepa.world.logs import load_world_geometry
from navsim_wajepa.world.render import OPENSCENE_CAMERA_NAMES
from navsim_wajepa.world.scenarios import SCENARIO_MIXES, ScenarioMix, scenario_mix
from navsim_wajepa.world.situations import (
    DECLARED,
    SITUATIONS,
    VISION_SITUATIONS,
    Situation,
    priority_order,
    situation_tags,
    vision_situations,
)
from navsim_wajepa.world.splits import WorldInfo
from navsim_wajepa.world.write import make_world_cli, write_world

__all__ = [
    "OPENSCENE_CAMERA_NAMES",
    "NUPLAN_MAP_LOCATIONS",
    "LOCATION_CRS",
    "WorldInfo",
    "write_world",
    "make_world_cli",
    "load_world_geometry",
    "SCENARIO_MIXES",
    "ScenarioMix",
    "scenario_mix",
    "SITUATIONS",
    "VISION_SITUATIONS",
    "DECLARED",
    "Situation",
    "situation_tags",
    "vision_situations",
    "priority_order",
]
