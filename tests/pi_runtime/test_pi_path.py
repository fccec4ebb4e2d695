"""pi_runtime.path and the route pieces of merging: where other cars are along a route, which zone
pass a car deals with, where it waits, when a car has left the table."""

from __future__ import annotations

from dataclasses import replace

from hypothesis import given, settings
from hypothesis import strategies as st

from pi_runtime.config import config_from_dict
from pi_runtime.merging import MergeController, merge_params
from pi_runtime.path import LEAVE_M, Path, active_pass, has_left
from protocol.citymap import load_map
from protocol.zenoh_v1 import InfoSet

CITY = load_map("city")


def y(car: str, route: str = "", d: float = 0.0, road: str = "", v: float = 0.0, lane: int = 0) -> InfoSet:
    return InfoSet(car, 1.0, road or CITY.route_station(route, d)[0], lane, "", "approach", 0.0, v, 0, 0,
                   0.0, 0.0, 0.0, route=route, d_m=d)


def test_that_a_car_on_the_next_road_of_our_route_is_ahead_by_the_distance_along_it() -> None:
    path = Path(CITY, CITY.route("west_to_east"))
    # another route that shares the roads after the intersection: south_to_east_x joins on st_e
    other_d = CITY.route_distance("south_to_east_x", "st_e", 0.5)
    ours_at = CITY.route_distance("west_to_east", "st_e", 0.5)
    ahead = path.gap_m(ours_at - 0.8, y("o", "south_to_east_x", other_d))
    assert ahead is not None and abs(ahead - 0.8) < 1e-9
    # a car on a road we never drive is nowhere on our path
    assert path.gap_m(1.0, y("p", road="x_s_out", d=0.3)) is None
    # a forged route name: ignored, and counted
    assert path.gap_m(1.0, replace(y("f", road="st_e"), route="no-such-route")) is None
    assert path.unknown_places == 1


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 3.77), st.floats(-1.5, 1.5))
def test_that_on_a_closed_route_the_gap_is_the_nearest_way_round(d_own: float, off: float) -> None:
    path = Path(CITY, CITY.route("ring_loop"))
    n = path.length_m
    other = (d_own + off) % n
    g = path.gap_m(d_own, y("o", road="ring", d=other))
    assert g is not None and abs(g - off) < 1e-6


def test_that_a_car_at_the_end_of_its_open_route_has_left_and_one_on_a_loop_never_does() -> None:
    end = CITY.route("west_to_south").length_m
    assert has_left(CITY, y("a", "west_to_south", end - LEAVE_M + 1e-6))
    assert not has_left(CITY, y("a", "west_to_south", end - LEAVE_M - 0.1))
    # a Y a second old of a car still driving at 0.2 m/s: by now it is there
    assert has_left(CITY, y("a", "west_to_south", end - LEAVE_M - 0.1, v=0.2), age_s=1.0)
    assert not has_left(CITY, y("r", "ring_loop", 3.7))
    assert not has_left(CITY, y("x", road="ring", d=3.7))  # a road car: no route end


def test_that_the_pass_dealt_with_is_inside_then_nearest_merging_zone_then_ahead_skipping_diverges() -> None:
    r = CITY.route("hw_to_east")
    passes = {p.zone.id: p for p in CITY.zone_passes(r)}

    def lateral(z) -> bool:
        return z.zone.kind != "diverge"

    # just past o_w_in's merging zone, in the control zones of the o_s_out diverge and of o_s_in: the
    # merge is dealt with, not the diverge (whose merging zone comes first)
    d = passes["o_w_in"].end_m + 0.02
    places = CITY.route_zones(r, d)
    assert {p.zone.id for p in places} >= {"o_s_out", "o_s_in"}
    assert active_pass(places, lateral).zone.id == "o_s_in"
    # inside the hw_off diverge with the intersection ahead: the intersection (its approach) is at hand
    d = passes["hw_off"].start_m + 0.1
    assert active_pass(CITY.route_zones(r, d), lateral).zone.id == "x"
    # with no zone of crossing or merging paths at hand, the diverge is the one
    only_diverge = tuple(p for p in CITY.route_zones(r, d) if p.zone.id == "hw_off")
    assert active_pass(only_diverge, lateral).zone.id == "hw_off"
    assert active_pass((), lateral) is None


def test_that_a_car_waits_for_a_roundabout_entry_outside_the_exit_just_before_it() -> None:
    cfg = config_from_dict({"id": "r1", "map": {"name": "city", "road": "ring", "route": "ring_loop"}})
    route = CITY.route("ring_loop")
    mc = MergeController("r1", CITY, "ring", 0, merge_params(cfg), path=Path(CITY, route))
    passes = {p.zone.id: p for p in CITY.zone_passes(route)}
    entry, exit_ = passes["o_w_in"], passes["o_w_out"]
    place = next(p for p in CITY.route_zones(route, entry.control_start_m + 0.1) if p.zone.id == "o_w_in")
    prm = mc._pass_params(place)
    base = merge_params(cfg)
    for hold in (prm.hold_margin_m, prm.hold_gap_m):
        front, rear = entry.start_m - hold + base.car_length_m / 2, entry.start_m - hold - base.car_length_m / 2
        assert front <= exit_.start_m or rear >= exit_.end_m  # the waiting car touches no part of the exit's zone
        assert hold < entry.zone.control_length_m  # ... and still waits inside its control zone
    assert prm.hold_margin_m > base.hold_margin_m and prm.hold_gap_m > base.hold_gap_m
    # a zone with nothing just before it keeps the configured places (the intersection, first on its route)
    west = CITY.route("west_to_east")
    mw = MergeController("w1", CITY, "x_w_in", 0, base, path=Path(CITY, west))
    x_pass = CITY.zone_passes(west)[0]
    place = next(p for p in CITY.route_zones(west, x_pass.control_start_m + 0.1) if p.zone.id == "x")
    assert mw._pass_params(place) == base


def test_that_the_lateral_monitor_waits_for_the_occupant_by_the_length_of_its_own_path_through_the_zone() -> None:
    """Zone x's S is 0.5 m, but a left turn runs 0.512 m inside it: a car of a crossing approach 12 mm
    before the end of its turn is still in the way (measured in the sweep: a 20 ms lateral conflict)."""
    cfg = config_from_dict({"id": "s1", "map": {"name": "city", "road": "x_s_in", "route": "south_to_west"}})
    route = CITY.route("south_to_west")
    mc = MergeController("s1", CITY, "x_s_in", 0, merge_params(cfg), path=Path(CITY, route))
    zone = CITY.zone("x")
    turn_s = zone.span_m(zone.approach("x_wn"))
    assert turn_s > zone.length_m + 0.01
    x_pass = CITY.zone_passes(route)[0]
    d = x_pass.start_m - 0.02  # 2 cm before the box at 0.22 m/s
    place = next(p for p in CITY.route_zones(route, d) if p.zone.id == "x")
    occupant = InfoSet("w1", 10.0, "x_wn", 0, "x", "merge", zone.control_length_m + turn_s - 0.012, 0.18, 1, 1,
                       0.0, 7.0, 9.0, route="west_to_hw", d_m=CITY.zone_passes("west_to_hw")[0].end_m - 0.012)
    mc.step(10.0, place, 0.22, place.p_m, 0.22, None, {"w1": occupant}, d_est_m=d)
    assert mc.state.mode == "hold_lateral"


def test_that_a_car_at_rest_just_before_a_diverge_drives_off_a_diverge_asks_no_entry_speed() -> None:
    """A diverge is car following (no zone of merging or crossing paths): a car standing a hair before
    its control zone drives off, where the entry-speed rule for a planned zone (v >= v_min at the
    entry) would keep it standing for ever (the onramp sweep: two highway cars never left)."""
    cfg = config_from_dict({"id": "h1", "map": {"name": "city", "road": "hw_e", "route": "hw_through"}})
    route = CITY.route("hw_through")
    mc = MergeController("h1", CITY, "hw_e", 0, merge_params(cfg), path=Path(CITY, route))
    d = CITY.zone_passes(route)[0].control_start_m - 3e-4
    lateral = {"hw_off": False, "hw_on": True}
    place = active_pass(CITY.route_zones(route, d), lambda z: lateral[z.zone.id])
    assert place is not None and place.zone.id == "hw_off" and place.region == "approach"
    out = mc.step(10.0, place, 0.0, place.p_m, 0.0, None, {}, d_est_m=d)
    assert out.u_mps2 > 0.0
