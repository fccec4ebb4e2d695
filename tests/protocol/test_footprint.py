"""Footprints: the vectorised separation against the reference one, known cases, the merge map."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.citymap import load_map
from protocol.footprint import separation_m, separations_m
from sim_harness.vehicle_model import load_vehicle_model

MODEL = load_vehicle_model()
LEN, WID = MODEL.body_length_m, MODEL.body_width_m

coord = st.floats(-0.3, 0.3, allow_nan=False)
yaw = st.floats(-10.0, 10.0, allow_nan=False)
pose = st.tuples(coord, coord, yaw)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(pose, pose), min_size=1, max_size=20), st.floats(0.02, 0.3), st.floats(0.02, 0.3))
def test_that_the_vectorised_separation_equals_the_reference(pairs, length, width) -> None:
    a = np.array([p for p, _ in pairs])
    b = np.array([q for _, q in pairs])
    got = separations_m(a, b, length, width)
    want = [separation_m(p, q, length, width) for p, q in pairs]
    assert got.shape == (len(pairs),)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(pose, st.floats(0.0, 2 * math.pi), st.floats(0.0, 0.1))
def test_that_separation_does_not_depend_on_the_order_or_the_frame(p, turn, shift) -> None:
    q = (p[0] + 0.1, p[1] - shift, p[2] + 0.7)
    ab = separations_m(np.array([p]), np.array([q]), LEN, WID)[0]
    ba = separations_m(np.array([q]), np.array([p]), LEN, WID)[0]
    c, s = math.cos(turn), math.sin(turn)

    def rot(x: tuple[float, float, float]) -> tuple[float, float, float]:
        return (c * x[0] - s * x[1] + 1.0, s * x[0] + c * x[1] - 2.0, x[2] + turn)

    moved = separations_m(np.array([rot(p)]), np.array([rot(q)]), LEN, WID)[0]
    assert ab == pytest.approx(ba, abs=1e-12)
    assert moved == pytest.approx(ab, abs=1e-12)


def test_known_separations() -> None:
    a = np.array([[0.0, 0.0, 0.0]] * 5)
    b = np.array([
        [0.0, WID + 0.01, 0.0],  # side by side, 1 cm apart
        [LEN - 0.02, 0.0, 0.0],  # nose to tail, overlapping by 2 cm (centres 0.11 m apart)
        [LEN / 2 + WID / 2 + 0.03, 0.0, math.pi / 2],  # T: b's side 3 cm ahead of a's nose
        [LEN + 0.03, WID + 0.04, 0.0],  # diagonal: corner to corner
        [0.0, 0.0, 1.0],  # the same place
    ])
    got = separations_m(a, b, LEN, WID)
    assert got[0] == pytest.approx(0.01, abs=1e-12)
    assert got[1] == pytest.approx(-0.02, abs=1e-12)
    assert got[2] == pytest.approx(0.03, abs=1e-12)
    assert got[3] == pytest.approx(0.05, abs=1e-12)
    assert got[4] < -WID / 2
    assert separations_m(np.zeros((0, 3)), np.zeros((0, 3)), LEN, WID).shape == (0,)


def _poses(road, stations: np.ndarray) -> np.ndarray:
    pts = [road.point_at(float(s)) for s in stations]
    return np.array([(p.x_m, p.y_m, p.heading_rad) for p in pts])


def test_on_the_merge_map_footprints_of_the_two_roads_touch_only_inside_the_merging_zone() -> None:
    city = load_map("merge")
    zone = city.merging_zones[0]
    for here, there in (("main", "secondary"), ("secondary", "main")):
        road, other = city.road(here), city.road(there)
        start = zone.entry_for(here).merge_start_m
        mine = np.arange(0.0, road.length_m, 0.005)
        theirs = _poses(other, np.arange(0.0, other.length_m, 0.005))  # anywhere, zone included
        outside = np.array([road.advance(road.normalize(start), s) > zone.length_m for s in mine])
        worst_out, worst_in = math.inf, math.inf
        for out, p in zip(outside, _poses(road, mine), strict=True):
            near = theirs[np.hypot(theirs[:, 0] - p[0], theirs[:, 1] - p[1]) < 0.3]
            if len(near) == 0:
                continue
            gap = float(separations_m(np.repeat(p[None], len(near), 0), near, LEN, WID).min())
            if out:
                worst_out = min(worst_out, gap)
            else:
                worst_in = min(worst_in, gap)
        assert worst_out > 0.0, f"{here}: a car outside the merging zone touches a car on {there}"
        assert worst_in < 0.0  # at the merge point they overlap: the zone is needed
