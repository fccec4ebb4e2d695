"""Where the other cars are along this car's route: car following across roads.

Every car drives a route (a road's own route for a car on one of the seed's loops). A car on a
route turns from road to road, and the car ahead of it may be on the next road, or have come onto
its road from another route. Every information set names where its car physically is
(:attr:`protocol.zenoh_v1.InfoSet.route` and ``d_m``, or, with no route, its road's station);
:class:`Path` turns that into a distance along this car's own route, ahead (+) or behind (-).
"""

from __future__ import annotations

from collections.abc import Callable

from protocol.citymap import CityMap, MapError, Route, ZonePos
from protocol.zenoh_v1 import InfoSet

ON_ROAD_TOL_M = 1e-6  # a station this close beyond a leg's end is still on the leg
# a car standing this close to the end of its open route has left the table (the roads' ends are the
# table's edge): the simulator takes it off, and the other cars stop treating it as an obstacle
LEAVE_M = 0.15
LEAVE_SPEED_MPS = 0.01


def has_left(cmap: CityMap, info: InfoSet, age_s: float = 0.0) -> bool:
    """Whether the car of an information set has left the table at the end of its open route: it
    was there, or (a Y up to a slow period old) would be by now at the speed it announced."""
    if not info.route or not cmap.has_route(info.route):
        return False
    route = cmap.route(info.route)
    if route.closed:
        return False
    return info.d_m + max(info.v_mps, 0.0) * max(age_s, 0.0) >= route.length_m - LEAVE_M


def active_pass(places: tuple[ZonePos, ...],
                lateral: Callable[[ZonePos], bool] = lambda z: True) -> ZonePos | None:
    """The one zone pass a car on a route deals with now, of :meth:`CityMap.route_zones`: the zone
    it is inside, else the control zone whose merging zone comes first, else the next zone ahead,
    else the exit region of the zone it passed last. In a compact city the control zones of
    neighbouring zones overlap; the choice only ever moves forward along the route (never back to
    a zone already handed over), so a pass's plan is not reset by a neighbour's.

    Passes where no path crosses or merges into the car's (``lateral`` false: a diverge, where the
    cars of both approaches share the lane in, or an approach nobody conflicts with) are left to car
    following when a pass that has such conflicts is at hand: a roundabout's exit lies just before
    its next entry, and a car that dealt with the exit until its end reached the entry's merging
    zone with no time left to keep the separation from the cars entering there."""
    if not places:
        return None
    crossing = tuple(z for z in places if lateral(z))
    places = crossing or places
    inside = [z for z in places if z.region == "merge"]
    if inside:
        return inside[0]
    control = [z for z in places if z.region == "control"]
    if control:
        return min(control, key=lambda z: z.zone.control_length_m - z.p_m)
    ahead = [z for z in places if z.region == "approach"]
    if ahead:
        return ahead[0]
    return min(places, key=lambda z: z.p_m)  # the exit of the zone passed last


class Path:
    """This car's route, indexed by road: (road, station, lane) -> distances along the route."""

    def __init__(self, cmap: CityMap, route: Route) -> None:
        self.cmap = cmap
        self.route = route
        self.length_m = route.length_m
        self.closed = route.closed
        # per road: (route distance of the leg start, leg start station, leg length, lane, loop length or 0)
        self._legs: dict[str, list[tuple[float, float, float, int, float]]] = {}
        for leg, d0 in zip(route.legs, route.leg_starts, strict=True):
            road = cmap.road(leg.road)
            self._legs.setdefault(leg.road, []).append(
                (d0, leg.from_m, leg.length_m, leg.lane, road.length_m if road.closed else 0.0))
        self._located: dict[str, tuple[InfoSet, tuple[str, float, int] | None]] = {}
        self.unknown_places = 0  # information sets naming a route or road the map lacks (ignored)
        self._places: list[tuple[float, tuple[ZonePos, ...]]] = []  # the last two route_zones asked
        self._lateral: dict[tuple[str, str], bool] = {}  # per (zone, approach): see has_lateral

    def places(self, d_m: float) -> tuple[ZonePos, ...]:
        """:meth:`CityMap.route_zones` at d along the route, remembered for the last two distances (a
        tick asks for the estimate's and the reference's places several times)."""
        for d, found in self._places:
            if d == d_m:
                return found
        found = self.cmap.route_zones(self.route, d_m)
        self._places = [(d_m, found), *self._places[:1]]
        return found

    def zone_at(self, d_m: float) -> ZonePos | None:
        """The zone pass a route distance is in or approaching, the one a car there deals with now
        (:func:`active_pass` of :meth:`CityMap.route_zones`): the one way a car is placed."""
        return active_pass(self.places(d_m), self.has_lateral)

    def has_lateral(self, place: ZonePos) -> bool:
        """Whether any approach of the zone merges into or crosses this pass's (remembered per pass)."""
        key = (place.zone.id, place.zone_pass.entry.id)
        known = self._lateral.get(key)
        if known is None:
            zone, mine = place.zone, place.zone_pass.entry.id
            known = self._lateral[key] = any(zone.conflict(mine, e.id) in ("merging", "crossing")
                                             for e in zone.entries)
        return known

    def where(self, info: InfoSet) -> tuple[str, float, int] | None:
        """The physical (road, station, lane) of another car by its information set; None if it
        names a route or road this map does not have (a forged or foreign message: ignored).
        Remembered per car until its next information set (a tick asks several times)."""
        kept = self._located.get(info.car_id)
        if kept is not None and kept[0] is info:
            return kept[1]
        out: tuple[str, float, int] | None
        try:
            if info.route:
                r = self.cmap.route(info.route)
                i, into = r.leg_at(info.d_m)
                leg = r.legs[i]
                # a road's own route names no lane (the information set does)
                lane = leg.lane if info.route in self.cmap.routes else info.lane
                out = (leg.road, self.cmap.roads[leg.road].normalize(leg.from_m + into), lane)
            else:
                road = self.cmap.road(info.road)
                out = (info.road, road.normalize(info.d_m), info.lane)
        except MapError:
            out = None
            self.unknown_places += 1
        self._located[info.car_id] = (info, out)
        return out

    def offsets_m(self, d_own_m: float, road_id: str, s_m: float, lane: int) -> list[float]:
        """Route distance of (road, station, lane) minus ours, for every time the route drives that
        spot in that lane (empty: not on our route). On a closed route in (-length/2, length/2]."""
        out = []
        for d0, from_m, length, leg_lane, loop in self._legs.get(road_id, ()):
            if leg_lane != lane:
                continue
            into = (s_m - from_m) % loop if loop else s_m - from_m
            if -ON_ROAD_TOL_M <= into <= length + ON_ROAD_TOL_M:
                off = d0 + into - d_own_m
                if self.closed:
                    off %= self.length_m
                    if off > self.length_m / 2:
                        off -= self.length_m
                out.append(off)
        return out

    def gap_m(self, d_own_m: float, info: InfoSet) -> float | None:
        """How far ahead (+) or behind (-) of us along our route the other car is, the nearest of the
        places it could be; None when it is not on our route (another road, another lane)."""
        at = self.where(info)
        if at is None:
            return None
        offs = self.offsets_m(d_own_m, *at)
        return min(offs, key=abs) if offs else None

    def ahead_m(self, d_own_m: float, info: InfoSet) -> float | None:
        """How far ahead along our route the other car is, in the direction we drive: on a closed
        route a car just behind us is also the one a lap ahead (the car we follow on a loop with one
        car ahead of us is that one, however far); None when it is not on our route or not ahead."""
        at = self.where(info)
        if at is None:
            return None
        offs = self.offsets_m(d_own_m, *at)
        if self.closed:
            offs = [off % self.length_m for off in offs]
        return min((off for off in offs if off > 0.0), default=None)
