"""nuPlan GPKG maps of the synthetic world (what nuPlan's ``GPKGMapsDB`` / ``NuPlanMap`` read).

Layout under the maps root (``NUPLAN_MAPS_ROOT``)::

    nuplan-maps-v1.0.json                      {location: {"version": ..., "layers": {}}}
    <location>/<version>/map.gpkg              for all four nuPlan locations

Each GeoPackage has the vector layers of ``GPKG_LAYERS`` (the columns nuPlan reads plus a
few informative ones) in the location's projected CRS, and the non-spatial ``meta`` table
with the ``projectedCoordSystem`` row. Map-object ids are the GeoPackage FIDs; every id
comes from one counter per log, so ids are unique across all layers (nuPlan needs this
between ``lane_groups_polygons`` and ``lane_group_connectors``). A location without logs
gets a small placeholder network so every layer of every map has rows.

Input: the world records ``write_world`` writes (``network`` = ``asdict(RoadNetwork)`` in
local coordinates, ``origin`` = global offset, ``map_location``).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Dict, List, Mapping, Sequence, Tuple

import numpy as np
import shapely
from shapely.affinity import translate
from shapely.geometry import LineString

from navsim_wajepa.fileio import atomic_path, atomic_write_text
from navsim_wajepa.world.locations import LOCATION_CRS, NUPLAN_MAP_LOCATIONS
from navsim_wajepa.world.network import generate_network

MAP_VERSION_FILE = "nuplan-maps-v1.0.json"
SYNTHETIC_MAP_VERSION = "synthetic-1.0"
CREATOR_ID = "navsim-wajepa"
TURN_TYPE_FID = {"straight": 1, "left": 2, "right": 3}
GRID_M = 1e-4  # coordinate precision of the written geometries

# layer -> (geometry type, {column: dtype}); dtype "Int64" = nullable integer
GPKG_LAYERS: Dict[str, Tuple[str, Dict[str, str]]] = {
    "lanes_polygons": ("Polygon", {
        "lane_fid": "int64", "lane_index": "int64", "lane_group_fid": "int64", "speed_limit_mps": "float64",
        "left_boundary_fid": "int64", "right_boundary_fid": "int64", "creator_id": "str",
    }),
    "lane_connectors": ("LineString", {
        "exit_lane_fid": "int64", "entry_lane_fid": "int64", "exit_lane_group_fid": "int64",
        "entry_lane_group_fid": "int64", "lane_group_connector_fid": "int64", "intersection_fid": "int64",
        "turn_type_fid": "int64", "speed_limit_mps": "float64", "traffic_light_stop_line_fids": "str", "creator_id": "str",
    }),
    "gen_lane_connectors_scaled_width_polygons": ("Polygon", {
        "lane_connector_fid": "int64", "left_boundary_fid": "int64", "right_boundary_fid": "int64",
    }),
    "lane_groups_polygons": ("Polygon", {"creator_id": "str"}),
    "lane_group_connectors": ("Polygon", {
        "from_lane_group_fid": "int64", "to_lane_group_fid": "int64", "intersection_fid": "int64", "creator_id": "str",
    }),
    "baseline_paths": ("LineString", {"lane_fid": "Int64", "lane_connector_fid": "Int64", "path_type_fid": "int64"}),
    "boundaries": ("LineString", {"boundary_type_fid": "int64"}),
    "stop_polygons": ("Polygon", {"stop_polygon_type_fid": "int64", "intersection_fid": "int64"}),
    "intersections": ("Polygon", {"intersection_type_fid": "int64"}),
    "crosswalks": ("Polygon", {"creator_id": "str"}),
    "walkways": ("Polygon", {"creator_id": "str"}),
    "carpark_areas": ("Polygon", {"creator_id": "str"}),
    "road_segments": ("Polygon", {"creator_id": "str"}),
    "generic_drivable_areas": ("Polygon", {"creator_id": "str"}),
}


def map_version(location: str) -> str:
    return SYNTHETIC_MAP_VERSION


def gpkg_path(maps_root, location: str) -> Path:
    return Path(maps_root) / location / map_version(location) / "map.gpkg"


def _rows_of_network(net: Mapping, dx: float, dy: float) -> Dict[str, List[dict]]:
    """Rows (dicts with 'fid', 'geometry' and the columns) per layer, in global coordinates."""
    def move(geom):
        # snap to a 0.1 mm grid in global coordinates: keeps polygons valid (translation
        # round-off would otherwise turn near-collinear union vertices into self-intersections)
        moved = shapely.set_precision(translate(geom, dx, dy), GRID_M)
        if moved.geom_type != "Polygon":
            moved = max(getattr(moved, "geoms", [moved]), key=lambda g: g.area)
        return moved

    def line(coords) -> LineString:
        return shapely.set_precision(LineString(np.asarray(coords) + (dx, dy)), GRID_M)

    rows: Dict[str, List[dict]] = {name: [] for name in GPKG_LAYERS}
    lanes, groups = net["lanes"], net["groups"]
    for fid, lane in lanes.items():
        if not lane["is_connector"]:
            rows["lanes_polygons"].append({
                "fid": int(fid), "geometry": move(lane["polygon"]), "lane_fid": int(fid), "lane_index": int(lane["index"]),
                "lane_group_fid": int(lane["group_fid"]), "speed_limit_mps": float(lane["speed_limit"]),
                "left_boundary_fid": int(lane["left_boundary_fid"]), "right_boundary_fid": int(lane["right_boundary_fid"]),
                "creator_id": CREATOR_ID,
            })
            rows["baseline_paths"].append({"geometry": line(lane["centre"]), "lane_fid": int(fid), "lane_connector_fid": None, "path_type_fid": 1})
        else:
            group = groups[lane["group_fid"]]
            rows["lane_connectors"].append({
                "fid": int(fid), "geometry": line(lane["centre"]), "exit_lane_fid": int(lane["from_lane"]),
                "entry_lane_fid": int(lane["to_lane"]), "exit_lane_group_fid": int(group["from_group"]),
                "entry_lane_group_fid": int(group["to_group"]), "lane_group_connector_fid": int(lane["group_fid"]),
                "intersection_fid": int(lane["junction_fid"]), "turn_type_fid": TURN_TYPE_FID.get(lane["maneuver"], 1),
                "speed_limit_mps": float(lane["speed_limit"]),
                "traffic_light_stop_line_fids": ",".join(str(int(s)) for s in lane["stop_line_fids"]),
                "creator_id": CREATOR_ID,
            })
            rows["gen_lane_connectors_scaled_width_polygons"].append({
                "geometry": move(lane["polygon"]), "lane_connector_fid": int(fid),
                "left_boundary_fid": int(lane["left_boundary_fid"]), "right_boundary_fid": int(lane["right_boundary_fid"]),
            })
            rows["baseline_paths"].append({"geometry": line(lane["centre"]), "lane_fid": None, "lane_connector_fid": int(fid), "path_type_fid": 2})
    for fid, group in groups.items():
        if group["is_connector"]:
            rows["lane_group_connectors"].append({
                "fid": int(fid), "geometry": move(group["polygon"]), "from_lane_group_fid": int(group["from_group"]),
                "to_lane_group_fid": int(group["to_group"]), "intersection_fid": int(group["intersection_fid"]), "creator_id": CREATOR_ID,
            })
        else:
            rows["lane_groups_polygons"].append({"fid": int(fid), "geometry": move(group["polygon"]), "creator_id": CREATOR_ID})
    for fid, coords in net["boundaries"].items():
        rows["boundaries"].append({"fid": int(fid), "geometry": line(coords), "boundary_type_fid": 1})
    stop_junction = {}
    for jfid, junction in net["junctions"].items():
        rows["intersections"].append({"fid": int(jfid), "geometry": move(junction["polygon"]), "intersection_type_fid": 1})
        for arm in junction["arms"].values():
            stop_junction[int(arm["stop_line_fid"])] = int(jfid)
    for fid, poly in net["stop_lines"].items():
        rows["stop_polygons"].append({"fid": int(fid), "geometry": move(poly), "stop_polygon_type_fid": 2, "intersection_fid": stop_junction.get(int(fid), -1)})
    for layer, key in (("crosswalks", "crosswalks"), ("walkways", "walkways"), ("carpark_areas", "carparks"), ("generic_drivable_areas", "generic_areas")):
        for fid, poly in net[key].items():
            rows[layer].append({"fid": int(fid), "geometry": move(poly), "creator_id": CREATOR_ID})
    for fid, road in net["roads"].items():
        rows["road_segments"].append({"fid": int(fid), "geometry": move(road["polygon"]), "creator_id": CREATOR_ID})
    return rows


def _placeholder_record(location: str) -> dict:
    """A small network for a map location that has no logs (all layers need rows)."""
    rng = np.random.default_rng(12345)
    net, _ = generate_network(rng, id_base=1, route_length=250.0)  # >= one junction
    _, base_e, base_n = LOCATION_CRS[location]
    return {"network": asdict(net), "origin": np.array([base_e - 20_000.0, base_n - 20_000.0]), "map_location": location, "log_name": "<placeholder>"}


def write_maps(maps_root, worlds: Sequence[Mapping], locations: Sequence[str] = None) -> Dict[str, Path]:
    """Write the version json and one GeoPackage per nuPlan location covering ``worlds``."""
    import pyogrio

    locations = list(locations or NUPLAN_MAP_LOCATIONS)
    maps_root = Path(maps_root)
    maps_root.mkdir(parents=True, exist_ok=True)
    # no fsync per SQLite transaction (20x faster); each file is completed under a temporary
    # name and renamed into place, so an interruption never leaves a partial map.gpkg
    previous_sync = pyogrio.get_gdal_config_option("OGR_SQLITE_SYNCHRONOUS")
    pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": "OFF"})
    try:
        written = _write_location_maps(maps_root, worlds, locations)
    finally:
        pyogrio.set_gdal_config_options({"OGR_SQLITE_SYNCHRONOUS": previous_sync})
    version = {loc: {"version": map_version(loc), "layers": {}} for loc in locations}
    atomic_write_text(maps_root / MAP_VERSION_FILE, json.dumps(version, indent=2))
    return written


def _write_location_maps(maps_root: Path, worlds: Sequence[Mapping], locations: Sequence[str]) -> Dict[str, Path]:
    import geopandas as gpd
    import pandas as pd
    import pyogrio

    written = {}
    for location in locations:
        records = [w for w in worlds if w["map_location"] == location] or [_placeholder_record(location)]
        layers: Dict[str, List[dict]] = {name: [] for name in GPKG_LAYERS}
        for record in records:
            origin = np.asarray(record["origin"], dtype=float)
            for name, rows in _rows_of_network(record["network"], float(origin[0]), float(origin[1])).items():
                layers[name].extend(rows)
        crs = LOCATION_CRS[location][0]
        path = gpkg_path(maps_root, location)
        with atomic_path(path, suffix=".gpkg") as tmp:
            tmp.unlink()  # GDAL creates the GeoPackage itself, not onto mkstemp's empty file
            for name, (geom_type, columns) in GPKG_LAYERS.items():
                rows = layers[name]
                if "fid" not in (rows[0] if rows else {"fid": 0}):
                    for k, row in enumerate(rows, start=1):
                        row["fid"] = k
                fids = [r["fid"] for r in rows]
                if len(set(fids)) != len(fids):
                    raise ValueError(f"duplicate ids in layer {name} of {location}: two synthetic worlds overlap (split-name hash collision?)")
                data = {"fid": pd.array(fids, dtype="int64")}
                for col, dtype in columns.items():
                    values = [r[col] for r in rows]
                    data[col] = pd.array(values, dtype=dtype) if dtype != "str" else pd.array([str(v) for v in values], dtype=object)
                frame = gpd.GeoDataFrame(data, geometry=gpd.GeoSeries([r["geometry"] for r in rows], crs=crs), crs=crs)
                pyogrio.write_dataframe(frame, tmp, layer=name, driver="GPKG", geometry_type=geom_type)
            meta = pd.DataFrame({"key": ["projectedCoordSystem", "version", "creator"], "value": [crs, map_version(location), CREATOR_ID]})
            pyogrio.write_dataframe(meta, tmp, layer="meta", driver="GPKG")
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        written[location] = path
    return written


def load_map_layer(maps_root, location: str, layer: str):
    """A layer read the way nuPlan's ``GPKGMapsDB.load_vector_layer`` reads it: FIDs as a string
    index mirrored in a ``fid`` column, reprojected to the ``meta`` table's projected CRS."""
    import geopandas as gpd
    import pyogrio

    path = gpkg_path(maps_root, location)
    if not path.is_file():
        raise FileNotFoundError(f"no map for {location!r} at {path}")
    meta = gpd.read_file(path, layer="meta", engine="pyogrio")
    crs = meta[meta["key"] == "projectedCoordSystem"]["value"].iloc[0]
    frame = pyogrio.read_dataframe(path, layer=layer, fid_as_index=True).to_crs(crs)
    frame.index = frame.index.map(str)
    frame["fid"] = frame.index
    return frame
