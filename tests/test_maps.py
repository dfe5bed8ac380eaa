"""nuPlan GPKG maps of the synthetic world: layout, schema, and agreement with the logs."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

pytest.importorskip("geopandas")
pytest.importorskip("pyogrio")

from shapely.geometry import Point, Polygon  # noqa: E402
from shapely.ops import unary_union  # noqa: E402

from navsim_wajepa.vehicle import EGO_FRONT_OVERHANG, EGO_REAR_OVERHANG, EGO_WIDTH  # noqa: E402
from navsim_wajepa.world import (  # noqa: E402
    LOCATION_CRS,
    NUPLAN_MAP_LOCATIONS,
    load_world_geometry,
    maps,
    write_world,
)
from navsim_wajepa.world.logs import CELL_SIZE_M, build_log_world  # noqa: E402

# layer -> columns nuPlan's map API reads (nuplan-devkit v1.2)
REQUIRED_COLUMNS = {
    "lanes_polygons": ["lane_fid", "lane_index", "lane_group_fid", "speed_limit_mps", "left_boundary_fid", "right_boundary_fid"],
    "lane_connectors": ["exit_lane_fid", "entry_lane_fid", "lane_group_connector_fid", "speed_limit_mps", "traffic_light_stop_line_fids"],
    "gen_lane_connectors_scaled_width_polygons": ["lane_connector_fid", "left_boundary_fid", "right_boundary_fid"],
    "lane_groups_polygons": [],
    "lane_group_connectors": ["from_lane_group_fid", "to_lane_group_fid"],
    "baseline_paths": ["lane_fid", "lane_connector_fid"],
    "boundaries": [],
    "stop_polygons": ["stop_polygon_type_fid"],
    "intersections": [],
    "crosswalks": [],
    "walkways": [],
    "carpark_areas": [],
    "road_segments": [],
    "generic_drivable_areas": [],
}
INTEGER_COLUMNS = {"lane_fid", "lane_index", "lane_group_fid", "left_boundary_fid", "right_boundary_fid", "exit_lane_fid",
                   "entry_lane_fid", "lane_group_connector_fid", "lane_connector_fid", "from_lane_group_fid", "to_lane_group_fid",
                   "stop_polygon_type_fid"}
NULLABLE_INTEGER = {("baseline_paths", "lane_fid"), ("baseline_paths", "lane_connector_fid")}
LINE_LAYERS = {"baseline_paths", "boundaries", "lane_connectors"}


@pytest.fixture(scope="module")
def mapped_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("maps") / "openscene"
    info = write_world(out, split="mini", num_logs=3, num_frames=20, seed=1, image_size=(32, 18), maps=True, write_lidar=False)
    logs = {name: pickle.load(open(info.logs_dir / f"{name}.pkl", "rb")) for name in info.log_names}
    layers = {}
    for location in NUPLAN_MAP_LOCATIONS:
        layers[location] = {name: maps.load_map_layer(info.maps_root, location, name) for name in maps.GPKG_LAYERS}
    return info, logs, layers


def test_version_file_and_a_geopackage_for_each_of_the_four_locations(mapped_world):
    info, _, _ = mapped_world
    version = json.loads((info.maps_root / "nuplan-maps-v1.0.json").read_text())
    assert set(version) == set(NUPLAN_MAP_LOCATIONS)
    for location, entry in version.items():
        assert set(entry) == {"version", "layers"}
        assert (info.maps_root / location / entry["version"] / "map.gpkg").is_file()


def test_geopackage_has_every_layer_and_column_nuplan_reads_with_the_right_types(mapped_world):
    import geopandas as gpd
    import pyogrio

    info, _, layers = mapped_world
    for location in NUPLAN_MAP_LOCATIONS:
        path = maps.gpkg_path(info.maps_root, location)
        listed = {name for name, _ in pyogrio.list_layers(path)}
        assert set(REQUIRED_COLUMNS) | {"meta"} <= listed
        meta = gpd.read_file(path, layer="meta", engine="pyogrio")
        crs = meta[meta["key"] == "projectedCoordSystem"]["value"].iloc[0]
        assert crs == LOCATION_CRS[location][0]
        for name, columns in REQUIRED_COLUMNS.items():
            frame = layers[location][name]
            assert len(frame) > 0, f"{location}/{name} is empty"
            assert frame.crs.to_string() == crs
            geom_types = set(frame.geometry.geom_type)
            assert geom_types == ({"LineString"} if name in LINE_LAYERS else {"Polygon"}), (name, geom_types)
            assert list(frame.index) == list(frame["fid"]) and all(isinstance(i, str) for i in frame.index)
            for col in columns:
                assert col in frame.columns, f"{name}.{col}"
                kind = frame[col].dtype.kind
                if (name, col) in NULLABLE_INTEGER:
                    values = frame[col].dropna()
                    assert len(values) > 0 and np.all(values == np.round(values)) and frame[col].isna().any()
                elif col in INTEGER_COLUMNS:
                    assert kind == "i", f"{name}.{col} has dtype {frame[col].dtype}"
                elif col == "speed_limit_mps":
                    assert kind == "f" and (frame[col] > 0).all()
                elif col == "traffic_light_stop_line_fids":
                    assert all(isinstance(v, str) for v in frame[col])
            assert frame.geometry.is_valid.all(), name


def test_map_ids_are_unique_across_roadblocks_roadblock_connectors_and_other_objects(mapped_world):
    _, _, layers = mapped_world
    for location, lay in layers.items():
        keyed = ["lanes_polygons", "lane_connectors", "lane_groups_polygons", "lane_group_connectors", "boundaries",
                 "stop_polygons", "intersections", "crosswalks", "walkways", "carpark_areas", "road_segments", "generic_drivable_areas"]
        ids = [i for name in keyed for i in lay[name].index]
        assert len(ids) == len(set(ids)), location
        assert (lay["lanes_polygons"]["lane_fid"].astype(str) == lay["lanes_polygons"].index).all()


def test_baseline_paths_lie_inside_their_lane_polygons(mapped_world):
    _, _, layers = mapped_world
    for lay in layers.values():
        lanes, connectors = lay["lanes_polygons"], lay["gen_lane_connectors_scaled_width_polygons"]
        connector_poly = {int(r.lane_connector_fid): r.geometry for r in connectors.itertuples()}
        paths = lay["baseline_paths"]
        for row in paths.itertuples():
            if row.lane_fid == row.lane_fid:  # not NaN: a lane's baseline
                polygon = lanes.loc[str(int(row.lane_fid))].geometry
            else:
                polygon = connector_poly[int(row.lane_connector_fid)]
            assert polygon.buffer(1e-3).contains(row.geometry)
            assert row.geometry.length > 1.0
        lane_ids = set(lanes.index)
        assert {str(int(v)) for v in paths["lane_fid"].dropna()} == lane_ids  # one baseline per lane
        for row in lanes.itertuples():  # lanes reference existing boundaries
            assert str(row.left_boundary_fid) in lay["boundaries"].index and str(row.right_boundary_fid) in lay["boundaries"].index


def test_connectors_link_consecutive_lanes_and_their_roadblocks(mapped_world):
    _, _, layers = mapped_world
    for lay in layers.values():
        lanes = lay["lanes_polygons"]
        paths = lay["baseline_paths"]
        lane_path = {str(int(r.lane_fid)): r.geometry for r in paths.itertuples() if r.lane_fid == r.lane_fid}
        conn_path = {str(int(r.lane_connector_fid)): r.geometry for r in paths.itertuples() if r.lane_connector_fid == r.lane_connector_fid}
        groups = lay["lane_group_connectors"]
        stops = lay["stop_polygons"]
        for row in lay["lane_connectors"].itertuples():
            exit_lane, entry_lane = str(row.exit_lane_fid), str(row.entry_lane_fid)
            path = conn_path[row.Index]
            assert Point(path.coords[0]).distance(Point(lane_path[exit_lane].coords[-1])) < 1e-3
            assert Point(path.coords[-1]).distance(Point(lane_path[entry_lane].coords[0])) < 1e-3
            group = groups.loc[str(row.lane_group_connector_fid)]
            assert group.from_lane_group_fid == lanes.loc[exit_lane].lane_group_fid
            assert group.to_lane_group_fid == lanes.loc[entry_lane].lane_group_fid
            stop_ids = [s for s in row.traffic_light_stop_line_fids.split(",") if s]
            assert stop_ids and all(stops.loc[s].stop_polygon_type_fid == 2 for s in stop_ids)


def test_every_roadblock_id_of_every_frame_exists_and_the_route_is_connected(mapped_world):
    _, logs, layers = mapped_world
    for frames in logs.values():
        lay = layers[frames[0]["map_location"]]
        roadblocks, connectors = lay["lane_groups_polygons"], lay["lane_group_connectors"]
        for f in frames:
            route = f["roadblock_ids"]
            assert all(r in roadblocks.index or r in connectors.index for r in route)
            for a, b in zip(route[:-1], route[1:]):
                if a in roadblocks.index:
                    assert b in connectors.index and str(connectors.loc[b].from_lane_group_fid) == a
                else:
                    assert b in roadblocks.index and str(connectors.loc[a].to_lane_group_fid) == b
            # the first route element contains the ego (rear axle)
            first = roadblocks.loc[route[0]] if route[0] in roadblocks.index else connectors.loc[route[0]]
            assert first.geometry.buffer(0.05).contains(Point(*f["ego2global_translation"][:2]))


def _ego_footprint(f) -> Polygon:
    x, y = f["ego2global_translation"][:2]
    w, xq, yq, z = f["ego2global_rotation"]
    yaw = np.arctan2(2 * (w * z + xq * yq), 1 - 2 * (yq * yq + z * z))
    front, rear, half = EGO_FRONT_OVERHANG, EGO_REAR_OVERHANG, EGO_WIDTH / 2
    corners = np.array([[front, half], [front, -half], [-rear, -half], [-rear, half]])
    c, s = np.cos(yaw), np.sin(yaw)
    return Polygon(corners @ np.array([[c, s], [-s, c]]) + (x, y))


def test_ego_stays_inside_the_drivable_area_and_inside_its_lanes(mapped_world):
    _, logs, layers = mapped_world
    for frames in logs.values():
        lay = layers[frames[0]["map_location"]]
        drivable = unary_union([g for name in ("road_segments", "intersections", "generic_drivable_areas", "carpark_areas") for g in lay[name].geometry])
        lanes = unary_union(list(lay["lanes_polygons"].geometry) + list(lay["gen_lane_connectors_scaled_width_polygons"].geometry))
        for f in frames:
            footprint = _ego_footprint(f)
            assert drivable.buffer(0.05).contains(footprint)
            assert lanes.buffer(0.05).contains(Point(*f["ego2global_translation"][:2]))


def test_map_matches_the_world_record_drivable_area_and_poses_sit_at_the_location(mapped_world):
    info, logs, layers = mapped_world
    for name, frames in logs.items():
        location = frames[0]["map_location"]
        record = load_world_geometry(info.out_dir, info.split, name)
        assert record["map_location"] == location and record["crs"] == LOCATION_CRS[location][0]
        lay = layers[location]
        segments = unary_union([g for layer in ("road_segments", "intersections") for g in lay[layer].geometry])
        area = record["drivable_area"]
        assert area.difference(unary_union([segments] + list(lay["generic_drivable_areas"].geometry) + list(lay["carpark_areas"].geometry))).area < 1.0
        base_e, base_n = LOCATION_CRS[location][1:]
        x, y = frames[0]["ego2global_translation"][:2]
        half = CELL_SIZE_M / 2
        assert -half <= x - base_e < 700_000 and -half <= y - base_n < 700_000


def test_traffic_lights_refer_to_lane_connectors_with_stop_lines(mapped_world):
    _, logs, layers = mapped_world
    seen = 0
    for frames in logs.values():
        connectors = layers[frames[0]["map_location"]]["lane_connectors"]
        for f in frames:
            for lane_connector_id, is_red in f["traffic_lights"]:
                assert str(lane_connector_id) in connectors.index and isinstance(is_red, bool)
                seen += 1
    assert seen > 0


def test_curved_roads_are_mapped_with_their_curvature(mapped_world):
    _, _, layers = mapped_world
    turning = 0
    for lay in layers.values():
        for geom in lay["baseline_paths"].geometry:
            xy = np.asarray(geom.coords)
            heading = np.unwrap(np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0])))
            turning += abs(heading[-1] - heading[0]) > np.deg2rad(10)
    assert turning > 10


def test_write_maps_rejects_overlapping_ids(tmp_path):
    world = build_log_world("mini", 0, 0, 14)
    from dataclasses import asdict

    record = {"network": asdict(world.net), "origin": world.origin, "map_location": world.location}
    with pytest.raises(ValueError, match="duplicate ids"):
        maps.write_maps(tmp_path / "maps", [record, record], locations=[world.location])
