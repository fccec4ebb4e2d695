"""The human driver model (pi_runtime.human): it acts on what it saw ``reaction_s`` ago, follows the
car it sees ahead, never brakes harder than every car assumes of the car ahead, and gives way at a
merge only where its approach is not the priority one."""

from __future__ import annotations

import math

from places import road_place

from pi_runtime.config import DriverConfig, ShieldConfig, config_from_dict
from pi_runtime.human import HumanDriver
from pi_runtime.lane import RouteLane
from pi_runtime.merging import merge_params
from pi_runtime.path import Path
from pi_runtime.shield import Shield
from protocol.citymap import load_map
from protocol.zenoh_v1 import ObservedCar

CMAP = load_map("merge")
PARAMS = merge_params(config_from_dict({"id": "h1"}))  # a car's own parameters
DT = 0.02


def driver(road: str, reaction_s: float = 0.5, patience_s: float = 2.0) -> HumanDriver:
    route = CMAP.road_route(road)
    shield = Shield(CMAP, Path(CMAP, route), RouteLane(CMAP, route), PARAMS.bounds, ShieldConfig(), 0.13, 0.105)
    return HumanDriver(DriverConfig("human", reaction_s, patience_s), PARAMS, shield, ShieldConfig().lead_brake_mps2)


def seen(car_id: str, road: str, s_m: float, v_mps: float, t_s: float) -> ObservedCar:
    p = CMAP.road(road).point_at(CMAP.road(road).normalize(s_m))
    return ObservedCar(car_id, t_s, p.x_m, p.y_m, math.atan2(math.sin(p.heading_rad), math.cos(p.heading_rad)), v_mps)


def _follow(reaction_s: float, lead_stops_at_s: float) -> tuple[list[float], float, float]:
    """A driver following a car on the main road's far side (away from the zone), both at road speed
    0.8 m apart, the car ahead stopping dead at ``lead_stops_at_s``: its accelerations, the final
    gap between the centres and its final speed."""
    d = driver("main", reaction_s=reaction_s)
    s, v = 4.0, 0.2
    lead_s, lead_v = 4.8, 0.2
    us = []
    for k in range(300):
        t = k * DT
        if t >= lead_stops_at_s:
            lead_v = 0.0
        lead_s += lead_v * DT
        u = d.accel(t, s, v, None, [seen("a", "main", lead_s, lead_v, t)])
        us.append(u)
        v = max(v + u * DT, 0.0)
        s += v * DT
    return us, lead_s - s, v


def test_that_the_driver_brakes_for_a_stopped_car_only_reaction_s_after_it_stopped() -> None:
    stops, gap, v = _follow(0.5, lead_stops_at_s=1.0)
    never, _, _ = _follow(0.5, lead_stops_at_s=1e9)
    react = round(1.5 / DT)  # the stop, seen 0.5 s later
    assert stops[:react] == never[:react]  # until then it drives as if nothing had happened
    assert stops[react] < never[react]  # from then on it brakes for it
    assert all(-ShieldConfig().lead_brake_mps2 - 1e-9 <= u <= PARAMS.idm.a_max_mps2 for u in stops)
    assert v < 0.02 and gap > 0.13  # and it comes to a stop behind it (IDM creeps toward its standstill gap)
    _, gap_alert, _ = _follow(0.0, lead_stops_at_s=1.0)
    assert gap_alert > gap  # a driver who sees at once stops farther back


def _approach(road: str, other_road: str, *, patience_s: float = 2.0, other_v_mps: float = 0.2,
              other_back_m: float = 0.6) -> tuple[float | None, float | None, float | None]:
    """A driver 0.3 m before its merging zone, a car ``other_back_m`` before it on the other approach
    at a constant ``other_v_mps``; (when the driver came to a stand, when it entered the merging zone,
    when the other car did)."""
    zone = CMAP.merging_zones[0]
    d = driver(road, reaction_s=0.0, patience_s=patience_s)
    mine, theirs = zone.entry_for(road).merge_start_m, zone.entry_for(other_road).merge_start_m
    s, v, s_o = mine - 0.3, 0.1, theirs - other_back_m
    stood = went = other_in = None
    for k in range(500):
        t = k * DT
        u = d.accel(t, s, v, road_place(CMAP, road, s), [seen("o", other_road, s_o, other_v_mps, t)])
        v = max(v + u * DT, 0.0)
        s += v * DT
        s_o += other_v_mps * DT
        if stood is None and v <= 0.01:
            stood = t
        if went is None and s >= mine:
            went = t
        if other_in is None and s_o >= theirs:
            other_in = t
    return stood, went, other_in


def test_that_on_the_priority_road_it_drives_through_and_elsewhere_it_gives_way() -> None:
    stood, went, other_in = _approach("main", "secondary")
    assert stood is None and went is not None and other_in is not None and went < other_in  # on it goes
    stood, went, other_in = _approach("secondary", "main")
    assert stood is not None and other_in is not None and went is not None and went > other_in  # a yield sign


def test_that_a_driver_waits_for_a_standing_priority_car_only_as_long_as_its_patience() -> None:
    stood, went, _ = _approach("secondary", "main", other_v_mps=0.0, other_back_m=0.25)
    assert stood is not None and went is not None  # it stopped at its line, then went
    assert went - stood >= 2.0  # after its patience, not before
