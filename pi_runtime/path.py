"""Where the other cars are along this car's route: car following across roads.

A car on one road (the seed's loops) finds the car ahead by comparing positions on that road. A
car on a route turns from road to road, and the car ahead of it may be on the next road, or have
come onto its road from another route. Every information set names where its car physically is
(:attr:`protocol.zenoh_v1.InfoSet.route` and ``d_m``, or its road's station); :class:`Path`
turns that into a distance along this car's own route, ahead (+) or behind (-).
"""

from __future__ import annotations

from protocol.citymap import CityMap, MapError, Route, RouteZonePos
from protocol.zenoh_v1 import InfoSet

ON_ROAD_TOL_M = 1e-6  # a station this close beyond a leg's end is still on the leg
# a car standing this close to the end of its open route has left the table (the roads' ends are the
# table's edge): the simulator takes it off, and the other cars stop treating it as an obstacle
LEAVE_M = 0.15
LEAVE_SPEED_MPS = 0.01


def has_left(cmap: CityMap, info: InfoSet, age_s: float = 0.0) -> bool:
    """Whether the car of an information set has left the table at the end of its open route: it
    was there, or (a Y up to a slow period old) would be by now at the speed it announced."""
    route = cmap.routes.get(info.route) if info.route else None
    if route is None or route.closed:
        return False
    return info.d_m + max(info.v_mps, 0.0) * max(age_s, 0.0) >= route.length_m - LEAVE_M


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
        self._places: list[tuple[float, tuple[RouteZonePos, ...]]] = []  # the last two route_zones asked

    def places(self, d_m: float) -> tuple[RouteZonePos, ...]:
        """:meth:`CityMap.route_zones` at d along the route, remembered for the last two distances (a
        tick asks for the estimate's and the reference's places several times)."""
        for d, found in self._places:
            if d == d_m:
                return found
        found = self.cmap.route_zones(self.route, d_m)
        self._places = [(d_m, found), *self._places[:1]]
        return found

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
                out = (leg.road, self.cmap.roads[leg.road].normalize(leg.from_m + into), leg.lane)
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
