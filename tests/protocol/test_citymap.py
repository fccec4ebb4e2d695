"""City map: loading, continuity validation, station <-> pose geometry, zones."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import protocol
from protocol import citymap
from protocol.citymap import MapError, load_map, parse_map

MERGE = load_map("merge")
# (the package's directory, not citymap's: compiled, that one is in build/accel)
RAW = json.loads((Path(protocol.__file__).parent / "maps" / "merge.json").read_text())


def _station_error(road, a: float, b: float) -> float:
    d = abs(a - b)
    return min(d, road.length_m - d) if road.closed else d


@settings(max_examples=400)
@given(st.sampled_from(sorted(MERGE.roads)), st.floats(0.0, 1.0, exclude_max=True))
def test_that_projecting_the_point_at_a_station_returns_the_station(road_id, frac) -> None:
    road = MERGE.road(road_id)
    s = frac * road.length_m
    p = road.point_at(s)
    proj = road.project(p.x_m, p.y_m, p.heading_rad)
    assert _station_error(road, proj.station_m, s) < 1e-9
    assert abs(proj.lateral_m) < 1e-9
    assert abs(proj.heading_error_rad) < 1e-9


def test_every_segment_type_is_exercised_by_the_property() -> None:
    kinds = {(seg.kind, math.copysign(1, seg.curvature_1pm)) for r in MERGE.roads.values() for seg in r.segments}
    assert ("line", 1.0) in kinds and ("arc", 1.0) in kinds and ("arc", -1.0) in kinds


@given(st.sampled_from(sorted(MERGE.roads)), st.floats(0.0, 1.0, exclude_max=True), st.floats(-0.06, 0.06))
def test_that_a_lateral_offset_is_measured_left_positive(road_id, frac, offset) -> None:
    road = MERGE.road(road_id)
    p = road.point_at(frac * road.length_m)
    x = p.x_m - offset * math.sin(p.heading_rad)
    y = p.y_m + offset * math.cos(p.heading_rad)
    proj = road.project(x, y, p.heading_rad + 0.2)
    assert proj.lateral_m == pytest.approx(offset, abs=1e-9)
    assert proj.heading_error_rad == pytest.approx(0.2, abs=1e-9)


def test_the_merge_map_matches_the_seed_experiment() -> None:
    (zone,) = MERGE.merging_zones
    assert zone.length_m == 0.4 and zone.control_length_m == 1.0
    main, sec = MERGE.road("main"), MERGE.road("secondary")
    assert main.closed and sec.closed
    # the roads touch at the middle of both merging zones (the merge point), with the same heading
    a = main.point_at(zone.entry_for("main").merge_start_m + zone.length_m / 2)
    b = sec.point_at(zone.entry_for("secondary").merge_start_m + zone.length_m / 2)
    assert math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) < 1e-9
    assert abs(citymap.wrap_angle(a.heading_rad - b.heading_rad)) < 1e-9
    # the stations the scenario and the tests rely on: main zone at 1.5 m, secondary control zone at 3.3375 m
    assert zone.entry_for("main").merge_start_m == 1.5
    assert sec.length_m == pytest.approx(4.3375, abs=1e-9)
    assert MERGE.zone_passes(MERGE.road_route("secondary"))[0].control_start_m % sec.length_m == pytest.approx(
        3.3375, abs=1e-9)


def test_the_generator_is_the_one_source_of_merge_json() -> None:
    from protocol.maps import make_merge_map

    assert json.loads(json.dumps(make_merge_map.build())) == RAW


def _distance_to(road, x: float, y: float) -> float:
    q = road.point_at(road.project(x, y).station_m)
    return math.hypot(x - q.x_m, y - q.y_m)


def test_outside_the_merging_zone_the_merge_roads_are_a_car_width_apart_with_margin() -> None:
    # the loader's own check at 0.115 m (0.105 + 1 cm) accepts the bundled map ...
    parse_map({**RAW, "car_width_m": 0.115})
    # ... and the closest approach outside the zones, sampled independently every 5 mm, agrees
    zone = MERGE.merging_zones[0]
    for here, there in (("main", "secondary"), ("secondary", "main")):
        road, other = MERGE.road(here), MERGE.road(there)
        start = zone.entry_for(here).merge_start_m
        gaps = []
        for i in range(int(road.length_m / 0.005)):
            s = i * 0.005
            if road.advance(road.normalize(start), s) <= zone.length_m:
                continue
            p = road.point_at(s)
            gaps.append(_distance_to(other, p.x_m, p.y_m))
        assert min(gaps) >= 0.115
    # and somewhere inside the zone they are closer than a car width (the zone is needed)
    mid = MERGE.road("main").point_at(zone.entry_for("main").merge_start_m + 0.2)
    assert _distance_to(MERGE.road("secondary"), mid.x_m, mid.y_m) < 1e-6


def test_stop_lines_lie_outside_the_conflict() -> None:
    zone = MERGE.merging_zones[0]
    for here, there in (("main", "secondary"), ("secondary", "main")):
        entry = zone.entry_for(here)
        assert 0.05 <= entry.stop_line_m < zone.control_length_m
        # a car waiting at the stop line, or anywhere before it in the control zone, is clear of the
        # other road by a car width + 2 cm; the optimal controller's hold point (0.2 m) too
        for back in (entry.stop_line_m, 0.2, 0.5, 1.0):
            p = MERGE.road(here).point_at(entry.merge_start_m - back)
            assert _distance_to(MERGE.road(there), p.x_m, p.y_m) >= 0.105 + 0.02


def _line(x: float, y: float, heading_deg: float, length_m: float) -> dict:
    return {"type": "line", "start": [x, y], "heading_deg": heading_deg, "length_m": length_m}


def _two_parallel_roads(gap_m: float, zone_start_m: float | None = None, **top) -> dict:
    """Two straight 2 m roads along x, gap_m apart, optionally with a merging zone."""
    data = {
        "schema": "udssc.map/1", "name": "parallel", **top,
        "roads": [
            {"id": "north", "segments": [_line(0.0, gap_m, 0.0, 2.0)]},
            {"id": "south", "segments": [_line(0.0, 0.0, 0.0, 2.0)]},
        ],
        "merging_zones": [],
    }
    if zone_start_m is not None:
        data["merging_zones"].append({"id": "z", "length_m": 0.4, "control_length_m": 1.0, "entries": [
            {"road": "north", "merge_start_m": zone_start_m}, {"road": "south", "merge_start_m": zone_start_m}]})
    return data


def test_two_roads_closer_than_a_car_width_are_rejected_naming_roads_and_stations() -> None:
    with pytest.raises(MapError, match=r"roads 'north' and 'south' come 0\.1000 m apart .* 'north' station 0\.0000 m, "
                                       r"'south' station 0\.0000 m"):
        parse_map(_two_parallel_roads(0.10))
    assert set(parse_map(_two_parallel_roads(0.106)).roads) == {"north", "south"}
    # car_width_m is the map's: narrower cars may drive closer lanes
    assert parse_map(_two_parallel_roads(0.10, car_width_m=0.09)).name == "parallel"
    with pytest.raises(MapError, match="car_width_m"):
        parse_map(_two_parallel_roads(0.5, car_width_m=-0.1))
    with pytest.raises(MapError, match="car_width_m"):
        parse_map(_two_parallel_roads(0.5, car_width_m="wide"))


def _crossing_roads(zone_start_m: float) -> dict:
    """South runs along x, north along y, crossing at station 1.2 of south and 1.201 of north."""
    return {
        "schema": "udssc.map/1", "name": "crossing",
        "roads": [
            {"id": "north", "segments": [_line(1.2, -1.201, 90.0, 2.4)]},
            {"id": "south", "segments": [_line(0.0, 0.0, 0.0, 2.4)]},
        ],
        "merging_zones": [{"id": "z", "length_m": 0.4, "control_length_m": 1.0, "entries": [
            {"road": "north", "merge_start_m": zone_start_m}, {"road": "south", "merge_start_m": zone_start_m}]}],
    }


def test_closeness_inside_a_merging_zone_is_allowed_and_only_there() -> None:
    # within 0.105 m of the crossing (north 1.096 .. 1.306) the roads are closer than a car width
    assert parse_map(_crossing_roads(1.0)).name == "crossing"  # zone [1.0, 1.4] covers it
    with pytest.raises(MapError, match=r"'north' station 1\.0975 m, 'south' station 1\.2000 m"):
        parse_map(_crossing_roads(1.1))  # zone [1.1, 1.5] leaves north 1.096 .. 1.1 uncovered
    # a zone only counts for the roads that take part in it
    data = _crossing_roads(1.0)
    data["merging_zones"][0]["entries"].pop()
    with pytest.raises(MapError, match="roads 'north' and 'south'"):
        parse_map(data)


def test_lane_offsets_count_in_the_clearance() -> None:
    data = _two_parallel_roads(0.2)
    assert parse_map(data).name == "parallel"
    data["roads"][0]["lane_offsets_m"] = [0.0, -0.1]  # a second lane 0.1 m towards the other road
    with pytest.raises(MapError, match="plus lane offsets"):
        parse_map(data)


def _project_by_definition(road, x: float, y: float, heading: float, near_s: float, window_m: float):
    """The windowed projection spelled out: every segment within the window (station_distance),
    the closest point wins, the first on a tie (what Road.project computes with its shortcuts)."""
    best = None
    for i, (seg, s0) in enumerate(zip(road.segments, road._starts(), strict=True)):
        if road.station_distance(near_s, s0, s0 + seg.length_m) > window_m:
            continue
        ds, lat, dist = seg.closest(x, y)
        if best is None or dist < best[4] - 1e-12:
            best = (s0 + ds, lat, seg.point_at(ds).heading_rad, i, dist)
    if best is None:
        return road.project(x, y, heading)
    s, lat, h, i, _ = best
    return citymap.Projection(road.normalize(s), lat, citymap.wrap_angle(heading - h), i)


@settings(max_examples=400)
@given(st.sampled_from(sorted(MERGE.roads)), st.floats(-1.0, 4.0), st.floats(-2.0, 3.0), st.floats(-4.0, 4.0),
       st.floats(-1.0, 10.0), st.sampled_from([0.0, 0.05, 0.3, 0.5, 2.2, 5.0]))
def test_that_the_windowed_projection_is_exactly_its_definition(road_id, x, y, heading, near_s, window_m) -> None:
    road = MERGE.road(road_id)
    assert road.project(x, y, heading, near_s=near_s, window_m=window_m) == _project_by_definition(
        road, x, y, heading, near_s, window_m)


def test_a_roads_own_route_places_the_control_and_merge_regions() -> None:
    entry = MERGE.merging_zones[0].entry_for("main").merge_start_m
    main = MERGE.road_route("main")
    assert [z.region for z in MERGE.route_zones(main, entry - 1.5)] == ["approach"]
    (pos,) = MERGE.route_zones(main, entry - 0.25)
    assert pos.region == "control" and pos.p_m == pytest.approx(0.75)
    (pos,) = MERGE.route_zones(main, entry + 0.1)
    assert pos.region == "merge" and pos.p_m == pytest.approx(1.1)
    (pos,) = MERGE.route_zones(main, entry + 0.4 + 1e-6)
    assert pos.region == "exit"
    # the secondary road's merging zone begins at its station 0 = its length (wrapping)
    (pos,) = MERGE.route_zones("secondary", 0.2)
    assert pos.region == "merge" and pos.p_m == pytest.approx(1.2)


def test_a_roads_id_names_its_own_route_and_a_route_may_not_take_a_roads_id() -> None:
    route = MERGE.route("main")
    assert route is MERGE.road_route("main") and route.closed and route.length_m == MERGE.road("main").length_m
    assert MERGE.has_route("main") and not MERGE.has_route("nowhere")
    with pytest.raises(citymap.RouteError, match="no route 'nowhere'"):
        MERGE.route("nowhere")
    with pytest.raises(citymap.RouteError, match="no lane 1"):
        MERGE.road_route("main", 1)
    data = json.loads(json.dumps(RAW))
    data["routes"] = [{"id": "main", "legs": [{"road": "main"}]}]
    with pytest.raises(citymap.RouteError, match="has the id of a road"):
        citymap.parse_map(data)


def test_a_gap_between_segments_is_rejected_naming_the_segment() -> None:
    data = copy.deepcopy(RAW)
    data["roads"][0]["segments"][2]["start"][0] += 0.002
    with pytest.raises(MapError, match=r"road 'main' segment 2: starts 2\.00 mm"):
        parse_map(data)


def test_a_heading_jump_is_rejected_naming_the_segment() -> None:
    data = copy.deepcopy(RAW)
    data["roads"][1]["segments"][3]["heading_deg"] += 0.2
    with pytest.raises(MapError, match=r"road 'secondary' segment 3: heading jumps"):
        parse_map(data)


def test_small_numerical_noise_within_tolerance_is_accepted() -> None:
    data = copy.deepcopy(RAW)
    # 0.5 mm and 0.05° on the flare arc of the secondary road: its end moves < 0.8 mm, < 0.1°
    data["roads"][1]["segments"][1]["start"][1] += 0.0005
    data["roads"][1]["segments"][1]["heading_deg"] += 0.05
    assert parse_map(data).road("secondary").length_m == pytest.approx(MERGE.road("secondary").length_m)


def test_malformed_maps_raise_map_errors() -> None:
    with pytest.raises(MapError, match="schema"):
        parse_map({"schema": "udssc.map/0"})
    data = copy.deepcopy(RAW)
    data["roads"][0]["segments"][0]["type"] = "spline"
    with pytest.raises(MapError, match="segment 0: type must be"):
        parse_map(data)
    data = copy.deepcopy(RAW)
    data["merging_zones"][0]["length_m"] = 2.0
    with pytest.raises(MapError, match="S < L"):
        parse_map(data)
