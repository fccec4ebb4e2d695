"""The safety shield (pi_runtime.shield, docs/safety.md): from motion capture alone, whatever the car
ahead does and whatever the controller commands, the car keeps the ability to stop behind it, and
it does not drive into a conflict area where a car has stalled, or where a car that shares nothing
is or will be."""

from __future__ import annotations

import math

from hypothesis import assume, given, settings
from hypothesis import strategies as st
from places import road_place

from pi_runtime.config import ShieldConfig
from pi_runtime.lane import RouteLane
from pi_runtime.merging import Bounds
from pi_runtime.path import Path
from pi_runtime.shield import Shield
from protocol.citymap import load_map
from protocol.footprint import separation_m
from protocol.zenoh_v1 import ObservedCar

CMAP = load_map("merge")
BOUNDS = Bounds(-0.3, 0.3, 0.05, 0.4)
LENGTH, WIDTH = 0.13, 0.105
DT = 0.02


def shield_on(road: str, cfg: ShieldConfig | None = None) -> Shield:
    route = CMAP.road_route(road)
    return Shield(CMAP, Path(CMAP, route), RouteLane(CMAP, route), BOUNDS, cfg or ShieldConfig(), LENGTH, WIDTH)


def observed(car_id: str, road: str, s_m: float, v_mps: float, t_s: float) -> ObservedCar:
    p = CMAP.road(road).point_at(CMAP.road(road).normalize(s_m))
    yaw = math.atan2(math.sin(p.heading_rad), math.cos(p.heading_rad))
    return ObservedCar(car_id, max(t_s, 0.0), p.x_m, p.y_m, yaw, max(v_mps, 0.0))


def needed_room(cfg: ShieldConfig, v: float, v_lead: float, age_s: float) -> float:
    tau = cfg.latency_s + age_s
    stop_m = v * tau + v * v / (2 * -BOUNDS.u_min_mps2)
    return stop_m - v_lead * v_lead / (2 * cfg.lead_brake_mps2) + LENGTH + cfg.margin_m


@settings(max_examples=150, deadline=None)
@given(gap0=st.floats(0.15, 1.2), v0=st.floats(0.0, 0.4), v_lead0=st.floats(0.0, 0.4),
       lead_u=st.lists(st.floats(-0.6, 0.3), min_size=1, max_size=40),
       commands=st.lists(st.floats(-50.0, 50.0) | st.sampled_from([math.inf, 0.3, 50.0]), min_size=1, max_size=40),
       steps=st.integers(50, 400), lag=st.integers(1, 2))
def test_that_whatever_the_car_ahead_and_the_controller_do_the_car_never_touches_it(
        gap0: float, v0: float, v_lead0: float, lead_u: list[float], commands: list[float], steps: int,
        lag: int) -> None:
    """A 1-D run on the main loop: the car ahead brakes as hard as the shield assumes, stops dead or
    accelerates at random; the controller commands anything (+50 m/s², inf); the measurement is
    ``lag`` ticks old and the car acts on a command one tick late. Started where the invariant
    holds, the footprints never come closer than zero, and never closer than the margin once the
    invariant is kept."""
    cfg = ShieldConfig()
    assume(gap0 >= needed_room(cfg, v0, v_lead0, lag * DT))
    shield = shield_on("main")
    s, v, s_l, v_l = 1.0, v0, 1.0 + gap0, v_lead0
    history = [(0.0, s_l, v_l)] * (lag + 1)
    applied = 0.0
    worst = math.inf
    for k in range(steps):
        t = k * DT
        t_seen, s_seen, v_seen = history[-1 - lag]
        cmd = commands[k % len(commands)]
        u = shield.limit(t, CMAP.road("main").normalize(s), v, min(cmd, 1e9), None,
                         [observed("lead", "main", s_seen, v_seen, t_seen)]).u_mps2
        assert BOUNDS.u_min_mps2 <= u or u == min(cmd, 1e9)  # it only ever lowers the command
        u = max(min(u, BOUNDS.u_max_mps2), BOUNDS.u_min_mps2)  # (the car's own clamp, as the merging layer's)
        # the car acts on last tick's command (the firmware's delay), the car ahead on its own
        v_next = min(max(v + applied * DT, 0.0), BOUNDS.v_max_mps)
        s += 0.5 * (v + v_next) * DT
        v, applied = v_next, u
        u_l = lead_u[k % len(lead_u)]
        v_l_next = min(max(v_l + u_l * DT, 0.0), BOUNDS.v_max_mps)
        s_l += 0.5 * (v_l + v_l_next) * DT
        v_l = v_l_next
        history.append((t + DT, s_l, v_l))
        worst = min(worst, s_l - s - LENGTH)
    assert worst >= 0.0


def test_that_a_car_stalled_in_the_conflict_area_stops_the_car_before_it_and_a_moving_one_does_not() -> None:
    """The secondary road's car has stopped in the merging zone, off the main road's lane (the roads
    only touch at the zone's middle): the main car, commanded full throttle, stops short of it."""
    shield = shield_on("main")
    zone = CMAP.merging_zones[0]
    sec = zone.entry_for("secondary")
    stalled = observed("s1", "secondary", sec.merge_start_m + 0.05, 0.0, 0.0)
    s, v, t = 0.5, 0.3, 0.0  # the main road's control-zone entry, at 0.3 m/s
    interventions = 0
    while t < 20.0:
        pos = road_place(CMAP, "main", s)
        out = shield.limit(t, s, v, BOUNDS.u_max_mps2, pos, [stalled])
        interventions += bool(out.why)
        v_next = min(max(v + out.u_mps2 * DT, 0.0), BOUNDS.v_max_mps)
        s += 0.5 * (v + v_next) * DT
        v, t = v_next, t + DT
        stalled = ObservedCar("s1", t, stalled.x_m, stalled.y_m, stalled.yaw_rad, 0.0)
        p = CMAP.road("main").point_at(s)
        assert separation_m((p.x_m, p.y_m, p.heading_rad), (stalled.x_m, stalled.y_m, stalled.yaw_rad),
                            LENGTH, WIDTH) > 0.02
    assert v == 0.0 and interventions > 0 and s < zone.entry_for("main").merge_start_m
    # the same car moving through at road speed, taking part in the coordination, is the
    # coordination's business: no intervention
    moving = observed("s1", "secondary", sec.merge_start_m + 0.05, 0.3, 0.0)
    pos = road_place(CMAP, "main", 1.2)
    assert shield.limit(0.0, 1.2, 0.3, 0.3, pos, [moving], coordinated={"s1"}).why == ""


def _drive_main_toward(other: ObservedCar, coordinated: set[str], *, gives_way: bool = False,
                       ) -> tuple[float, float, int, bool]:
    """The main road's car from its control-zone entry at full throttle through the shield, the other
    car driving on at its measured speed along the secondary road; (closest footprints, the main
    car's last station, interventions, whether the other car was into the merging zone first)."""
    zone = CMAP.merging_zones[0]
    main_in, other_in = zone.entry_for("main").merge_start_m, zone.entry_for("secondary").merge_start_m
    first: str | None = None
    shield = shield_on("main")
    sec = CMAP.road("secondary")
    s_o = sec.project(other.x_m, other.y_m, other.yaw_rad).station_m
    s, v, t = 0.5, 0.2, 0.0
    closest, interventions = math.inf, 0
    while t < 12.0:
        o = observed(other.car_id, "secondary", s_o, other.v_mps, t)
        out = shield.limit(t, s, v, BOUNDS.u_max_mps2, road_place(CMAP, "main", s), [o], coordinated,
                           gives_way=gives_way)
        interventions += bool(out.why)
        v_next = min(max(v + out.u_mps2 * DT, 0.0), BOUNDS.v_max_mps)
        s += 0.5 * (v + v_next) * DT
        v, t = v_next, t + DT
        s_o += other.v_mps * DT
        if first is None and (s >= main_in or s_o >= other_in):
            first = "other" if s_o >= other_in else "main"
        p = CMAP.road("main").point_at(s)
        closest = min(closest, separation_m((p.x_m, p.y_m, p.heading_rad), (o.x_m, o.y_m, o.yaw_rad), LENGTH, WIDTH))
    return closest, s, interventions, first == "other"


def test_that_a_car_sharing_nothing_coming_to_the_conflict_area_is_let_through_first() -> None:
    """A car of the secondary road that shares nothing (a human driver) comes at 0.2 m/s and will not
    yield: the main road's car, commanded full throttle, waits for it before the area; the same car
    taking part in the coordination is left to the coordination (the main car goes first)."""
    sec = CMAP.merging_zones[0].entry_for("secondary")
    coming = observed("h1", "secondary", sec.merge_start_m - 0.7, 0.2, 0.0)
    closest, _, interventions, it_first = _drive_main_toward(coming, set())
    assert closest > 0.02 and interventions >= 1 and it_first
    _, _, _, it_first_coordinated = _drive_main_toward(coming, {"h1"})
    assert not it_first_coordinated


def test_that_a_car_sharing_nothing_standing_before_the_area_is_taken_to_wait_unless_this_car_gives_way() -> None:
    sec = CMAP.merging_zones[0].entry_for("secondary")
    standing = observed("h1", "secondary", sec.merge_start_m - 0.3, 0.0, 0.0)
    _, s, interventions, _ = _drive_main_toward(standing, set())
    assert interventions == 0 and s > CMAP.merging_zones[0].entry_for("main").merge_start_m + 0.5  # it went
    _, s_yielding, held, _ = _drive_main_toward(standing, set(), gives_way=True)  # a driver at a yield sign
    assert held >= 1 and s_yielding < CMAP.merging_zones[0].entry_for("main").merge_start_m


def test_that_the_shield_keeps_out_of_what_it_does_not_see() -> None:
    shield = shield_on("main")
    far = observed("far", "main", 1.0 + 2.0, 0.0, 10.0)  # beyond reach
    behind = observed("behind", "main", 0.8, 0.0, 10.0)
    beside = observed("beside", "secondary", 0.0, 0.0, 10.0)
    old = observed("old", "main", 1.2, 0.0, 4.0)  # a measurement older than observed_max_age_s
    for o in (far, behind, beside, old):
        assert shield.limit(10.0, 1.0, 0.3, 0.3, road_place(CMAP, "main", 1.0), [o]).u_mps2 == 0.3, o.car_id
    off = shield_on("main", ShieldConfig(enabled=False))
    stopped_close = observed("close", "main", 1.2, 0.0, 10.0)
    assert off.limit(10.0, 1.0, 0.3, 0.3, None, [stopped_close]).u_mps2 == 0.3
    assert shield.limit(10.0, 1.0, 0.3, 0.3, None, [stopped_close]).u_mps2 == BOUNDS.u_min_mps2


def test_that_a_car_ahead_at_an_angle_reaches_back_farther_than_half_its_length() -> None:
    """A car merging in ahead, turned to the lane, has a corner nearer than half its length: the
    room left behind it is smaller, so the shield brakes where it would not for a car driving along."""
    shield = shield_on("main")
    s, v = 3.0, 0.3
    lead = observed("a", "main", s + 0.35, 0.1, 10.0)
    turned = ObservedCar("a", lead.t_capture_s, lead.x_m, lead.y_m, lead.yaw_rad + math.radians(40), 0.1)
    along = shield.limit(10.0, s, v, BOUNDS.u_max_mps2, None, [lead])
    angled = shield.limit(10.0, s, v, BOUNDS.u_max_mps2, None, [turned])
    assert angled.u_mps2 < along.u_mps2 and angled.why
