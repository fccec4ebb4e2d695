"""City map: loading, continuity validation, station <-> pose geometry, zones."""

from __future__ import annotations

import copy
import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import citymap
from protocol.citymap import MapError, load_map, parse_map

MERGE = load_map("merge")
RAW = json.loads((citymap.Path(citymap.__file__).parent / "maps" / "merge.json").read_text())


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
    # both roads reach the same merging-zone entry point with the same heading
    a = main.point_at(zone.entry_for("main").merge_start_m)
    b = sec.point_at(zone.entry_for("secondary").merge_start_m)
    assert math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) < 1e-9
    assert abs(citymap.wrap_angle(a.heading_rad - b.heading_rad)) < 1e-9


def test_zone_position_reports_control_and_merge_regions() -> None:
    entry = MERGE.merging_zones[0].entry_for("main").merge_start_m
    assert MERGE.zone_position("main", entry - 1.5) is None
    _, region, p = MERGE.zone_position("main", entry - 0.25)
    assert region == "control" and p == pytest.approx(0.75)
    _, region, p = MERGE.zone_position("main", entry + 0.1)
    assert region == "merge" and p == pytest.approx(1.1)
    assert MERGE.zone_position("main", entry + 0.4 + 1e-6) is None
    # the secondary road's merging zone begins at its station 0 = its length (wrapping)
    _, region, p = MERGE.zone_position("secondary", 0.2)
    assert region == "merge" and p == pytest.approx(1.2)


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
    # 0.5 mm and 0.05° on the 45° arc of the secondary road: its end moves < 0.8 mm, < 0.1°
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
