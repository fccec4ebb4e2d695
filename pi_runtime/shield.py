"""The car's safety shield: the last word on its acceleration, from what motion capture measures.

Everything before the shield (the controller plugin, the car's monitors, the other cars'
information sets) may be wrong: a plugin can be buggy, a car can lie about where it is or share
nothing. The shield trusts only the states the mainframe measures (:class:`~protocol.zenoh_v1.Observed`:
each neighbour's pose and speed from motion capture, with its capture time) and the car's own
estimate, and lowers the commanded acceleration where it must. Every engine runs it, after every
plugin; ``docs/safety.md`` states its invariants and why they hold.

**Rear-end (braking-distance invariant).** For every car measured on this car's lane ahead along
its route, at centre distance g, with speed v_l along the route, the shield keeps

    g + v_l² / (2 b_l)  >=  v τ + u τ²/2 + v_τ² / (2 b) + ℓ + m,   v_τ = max(v + u τ, 0)

where b = |u_min| is this car's braking, b_l the hardest braking assumed of the car ahead,
τ the latency between the measurement and this car's wheels acting on the command (the
measurement's age, one tick, the firmware's response), ℓ the car length and m the margin. The
left side is the earliest place the car ahead can stop; the right side where this car stops if it
drives u for τ and then brakes. If it held at the last tick, the largest u in [u_min, u] for which
it holds is taken; if none does, u_min.

**Zone (occupancy).** Before the merging zone of its pass, this car keeps the ability to stop
short of a conflict area (the stretch where a car of a conflicting approach, merging or crossing,
can touch it: the largest u whose stopping point stays half a car length plus the margin before
it) while a car measured there, off this car's lane, would still be in it when this car could
get there (at u_max up to v_max) plus a margin:

* a car that takes part in the coordination (its information set is fresh and believed): when it
  is stalled in the area or committed to it (it cannot stop short at ``lead_brake``); a car moving
  through is the coordination's business (the plugin and the monitors);
* a car that does not (it shares nothing, like a human driver or a car whose process died, or the
  supervisor does not believe it): whenever it is in the area, or, moving toward it, could be
  there (at its measured speed held, or speeding up at u_max to v_max) before this car could have
  crossed it (at u_max) plus the margin. It yields to no one; one standing before the area waits.

(Once this car can no longer stop short, it is committed: braking would stop it inside the area,
so the rule no longer acts.)
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass

from pi_runtime.config import ShieldConfig
from pi_runtime.lane import RouteLane
from pi_runtime.merging import Bounds, crossing_time
from pi_runtime.path import Path
from protocol.citymap import CityMap, ZonePos
from protocol.zenoh_v1 import ObservedCar

_LATERAL = ("merging", "crossing")


@dataclass(frozen=True)
class ShieldOutput:
    u_mps2: float
    why: str  # "" when the command stands


class Shield:
    """One car's shield over its route; :meth:`limit` each tick."""

    def __init__(self, cmap: CityMap, path: Path, lane: RouteLane, bounds: Bounds, params: ShieldConfig,
                 car_length_m: float, car_width_m: float) -> None:
        self.cmap = cmap
        self.path = path
        self.lane = lane
        self.bounds = bounds
        self.params = params
        self.car_length_m = car_length_m
        self.car_width_m = car_width_m
        self._conflict_memo: dict[tuple[str, str], list[_Conflict]] = {}

    def limit(self, now_s: float, d_m: float, v_mps: float, u_mps2: float, pos: ZonePos | None,
              observed: Sequence[ObservedCar], coordinated: Collection[str] = (), *,
              gives_way: bool = False) -> ShieldOutput:
        """The acceleration the car may drive now: ``u_mps2``, or less. ``coordinated``: the cars
        taking part in the coordination (fresh, believed information sets); every other measured
        car is taken to keep its speed and yield to no one. ``gives_way``: this car yields to every
        car it sees, a standing one too (it may start at once): a driver at a yield sign."""
        prm, b = self.params, self.bounds
        observed = [o for o in observed if now_s - o.t_capture_s <= prm.observed_max_age_s]
        if not prm.enabled or not observed:
            return ShieldOutput(u_mps2, "")
        v = max(v_mps, 0.0)
        # (how far the car may still go before it must have stopped, why, the latency to that measurement)
        limits: list[tuple[float, str, float]] = []
        lanes = [(o, self._along(d_m, o)) for o in observed]
        for o, along in lanes:
            if along is None:
                continue
            gap_m, v_l, heading_err = along
            tau = prm.latency_s + max(now_s - o.t_capture_s, 0.0)
            # how far back toward this car the footprint ahead reaches from its centre: half a length
            # when it drives along the lane, more when it is at an angle to it (a car merging in)
            half = self.car_length_m / 2
            back_m = max(half * abs(math.cos(heading_err)) + (self.car_width_m / 2) * abs(math.sin(heading_err)), half)
            room = gap_m + v_l * v_l / (2.0 * prm.lead_brake_mps2) - half - back_m - prm.margin_m
            limits.append((room, f"car {o.car_id} {gap_m:.3f} m ahead at {v_l:.2f} m/s", tau))
        zone = self._zone_limit(now_s, v, pos, [o for o, along in lanes if along is None], coordinated, gives_way)
        if zone is not None:
            limits.append(zone)
        u = u_mps2
        why = ""
        for room_m, reason, tau in limits:
            if _stop_distance(v, u, tau, -b.u_min_mps2) <= room_m:
                continue
            u_ok = _largest_safe_u(v, b.u_min_mps2, u, tau, -b.u_min_mps2, room_m)
            if u_ok < u:
                u, why = u_ok, reason
        return ShieldOutput(u, why)

    def car_ahead(self, d_m: float, observed: Sequence[ObservedCar]) -> tuple[ObservedCar, float, float] | None:
        """The nearest measured car in this car's way ahead (its lane, within ``reach_m``): the car,
        its centre distance ahead along the route and its speed along it; None on a free road."""
        best = None
        for o in observed:
            along = self._along(d_m, o)
            if along is not None and (best is None or along[0] < best[1]):
                best = (o, along[0], along[1])
        return best

    # ------------------------------------------------------------------ pieces

    def _along(self, d_m: float, o: ObservedCar) -> tuple[float, float, float] | None:
        """(centre distance ahead along the route, speed along it, its heading relative to the lane)
        of a measured car in this car's way ahead within reach: on its lane (footprints overlapping
        sideways), or, stalled, close enough to its path that its footprint reaches into this car's
        (a car stopped at an angle in a zone); None if it is not (behind, farther, off the lane)."""
        prm = self.params
        x, y, heading, _ = self.lane.point(d_m)
        dx, dy = o.x_m - x, o.y_m - y
        forward = dx * math.cos(heading) + dy * math.sin(heading)
        if forward < -self.car_length_m or (forward <= 0.0 and dx * dx + dy * dy < (2.0 * self.car_length_m) ** 2):
            # behind: a car ahead along a curve of the reach is never this far back, and a close car
            # whose centre is not ahead of this one's is beside or behind it (where two lanes join,
            # its projection on this route can land just ahead)
            return None
        d_o, lateral, heading_err = self.lane.project(o.x_m, o.y_m, o.yaw_rad, near_s_m=d_m,
                                                     window_m=prm.reach_m)
        beside = self.car_width_m if o.v_mps >= prm.stalled_mps else self._reach_m + self.car_width_m / 2
        if abs(lateral) >= beside:  # footprints side by side: another lane
            return None
        gap = d_o - d_m
        if self.path.closed:
            n = self.path.length_m
            gap = (gap + n / 2) % n - n / 2
        if not 0.0 < gap <= prm.reach_m:
            return None
        return gap, max(o.v_mps * math.cos(heading_err), 0.0), heading_err

    def _zone_limit(self, now_s: float, v: float, pos: ZonePos | None, off_lane: Sequence[ObservedCar],
                    coordinated: Collection[str], gives_way: bool) -> tuple[float, str, float] | None:
        if pos is None or pos.region not in ("approach", "control") or not off_lane:
            return None
        prm, b = self.params, self.bounds
        tau = prm.latency_s + max(now_s - min(o.t_capture_s for o in off_lane), 0.0)
        reach = self._reach_m
        for conflict in self._conflicts(pos):
            # this car's centre must stop this far before the conflict area's first point on its path
            room = pos.zone.control_length_m + conflict.mine_from_m - pos.p_m - reach - prm.margin_m
            if room + prm.margin_m < 0.0 or _stop_distance(v, b.u_min_mps2, tau, -b.u_min_mps2) > room + prm.margin_m:
                # past it, or it can no longer stop short of it: braking would stop it inside (the
                # margin is also the slack of a car held at the line: creeping into it is not passing)
                continue
            arrive_s = crossing_time(room + prm.margin_m, v, b.u_max_mps2, b.v_max_mps)
            # the rule holds the car this much before its last chance to stop: a limit taken to the
            # edge (any lag of the wheels behind the command) is past it a tick later, and committed
            hold_m = room - 2.0 * v * prm.latency_s
            crossed_s = crossing_time(room + prm.margin_m + conflict.mine_length_m + 2.0 * reach, v,
                                      b.u_max_mps2, b.v_max_mps)
            # the cars on that approach's lane, nearest the area's end first: one still coming can
            # only be there after the car ahead of it on that lane
            blocked = False
            for o, into in sorted(self._on_approach(conflict, off_lane), key=lambda c: -c[1]):
                to_clear = conflict.to_m + (0.0 if conflict.joins else reach) - into
                if to_clear <= 0.0:
                    continue  # out of the area
                v_o = max(o.v_mps, 0.0)
                moving = v_o >= prm.stalled_mps
                to_area = conflict.from_m - reach - into  # until its footprint can touch this path
                inside = to_area <= 0.0
                clear_s = to_clear / v_o if moving else math.inf
                ahead_of_it, blocked = blocked, blocked or not inside
                if o.car_id in coordinated:
                    # a car still before the area that cannot stop short of it will be in it
                    committed = not inside and v_o * v_o / (2.0 * prm.lead_brake_mps2) > to_area
                    if not (inside or committed) or moving:
                        continue  # a car moving through is the coordination's (plugin, monitors)
                    if clear_s + prm.clear_margin_s > arrive_s:
                        return hold_m, (f"car {o.car_id} in zone {pos.zone.id}'s conflict area ({v_o:.2f} m/s, out "
                                        f"in {clear_s:.1f} s)"), tau
                    continue
                # it shares nothing (or is not believed): it yields to no one, and a car moving toward the
                # area may speed up (up to u_max and v_max, as this car could): it is there at the
                # earlier of its speed held and that
                if inside:
                    in_s = 0.0
                elif ahead_of_it or not (moving or gives_way):
                    continue  # behind a car on its lane, or standing before the area: it waits
                else:
                    in_s = crossing_time(to_area, v_o, b.u_max_mps2, b.v_max_mps)
                    if moving:
                        in_s = min(in_s, to_area / v_o)
                if in_s < crossed_s + prm.clear_margin_s and clear_s + prm.clear_margin_s > arrive_s:
                    when = "in" if inside else f"there in {in_s:.1f} s"
                    return hold_m, (f"car {o.car_id} (shares nothing) {when} zone {pos.zone.id}'s conflict area "
                                    f"({v_o:.2f} m/s)"), tau
        return None

    def _on_approach(self, conflict: _Conflict, cars: Sequence[ObservedCar]) -> list[tuple[ObservedCar, float]]:
        """The cars measured on a conflict's approach lane, from ``reach_m`` before its area to the
        area's end (a car that shares nothing is watched while it comes), each with how far it is
        past the approach's merge start (negative: before it)."""
        prm, reach = self.params, self._reach_m
        road = self.cmap.roads[conflict.road]
        near = road.normalize(conflict.start_m + (conflict.to_m - prm.reach_m) / 2)
        window = (conflict.to_m + prm.reach_m) / 2 + reach
        out = []
        for o in cars:
            pr = road.project(o.x_m, o.y_m, o.yaw_rad, near_s=near, window_m=window)
            if abs(pr.lateral_m - conflict.lane_offset_m) >= self.car_width_m:
                continue  # not on that approach's lane
            into = (road.advance(road.normalize(conflict.start_m), pr.station_m) if road.closed
                    else pr.station_m - conflict.start_m)
            if road.closed and into > road.length_m / 2:
                into -= road.length_m
            out.append((o, into))
        return out

    @property
    def _reach_m(self) -> float:
        """How far from its centre a footprint reaches at most (half its diagonal)."""
        return math.hypot(self.car_length_m, self.car_width_m) / 2

    def _conflicts(self, pos: ZonePos) -> list[_Conflict]:
        """The conflict areas of this pass: for each approach of the zone whose path merges into or
        crosses this one's, the stretch of its path (stations from its merge start) where a car's
        footprint can touch a car on this path, and where on this path that begins (metres from the
        zone's start). Computed once per pass, from the map (1 cm samples)."""
        zp = pos.zone_pass
        key = (zp.zone.id, zp.entry.id)
        known = self._conflict_memo.get(key)
        if known is not None:
            return known
        zone, mine = zp.zone, zp.entry.id
        touch_m = self._reach_m + self.car_width_m / 2  # a centre this close to our path: footprints may touch
        out = []
        for e in zone.entries:
            if e.id == mine or zone.conflict(mine, e.id) not in _LATERAL:
                continue
            road = self.cmap.roads[e.road]
            span = zone.span_m(e)
            hits = []
            n = max(2, math.ceil(span / 0.01))
            for k in range(n + 1):
                s_o = span * k / n
                pt = road.point_at(road.normalize(e.merge_start_m + s_o))
                d, lateral, _ = self.lane.project(pt.x_m, pt.y_m, 0.0, near_s_m=zp.start_m + zp.length_m / 2,
                                                  window_m=zp.length_m / 2 + touch_m)
                along = d - zp.start_m
                if self.path.closed:
                    along = (along + self.path.length_m / 2) % self.path.length_m - self.path.length_m / 2
                if abs(lateral) < touch_m and -touch_m <= along <= zp.length_m + touch_m:
                    hits.append((s_o, along, abs(lateral) < self.car_width_m))
            if hits:
                # a merging car has left the area once it is on this car's lane (the rear-end rule's
                # from there: it is ahead, or behind); a crossing car once it is past this path
                joined = [h for h in hits if h[2]] if zone.conflict(mine, e.id) == "merging" else []
                alongs = [h[1] for h in hits]
                # and where this car's footprint can touch that path, from this side (where two paths
                # meet at an angle, this path comes within reach of the other before the other's
                # points come within reach of this one's)
                near_o = road.normalize(e.merge_start_m + span / 2)
                n_own = max(2, math.ceil((zp.length_m + 2 * touch_m) / 0.01))
                for k in range(n_own + 1):
                    along = -touch_m + (zp.length_m + 2 * touch_m) * k / n_own
                    x, y, _, _ = self.lane.point(zp.start_m + along)
                    pr = road.project(x, y, 0.0, near_s=near_o, window_m=span / 2 + touch_m)
                    if abs(pr.lateral_m - road.lanes[0]) < touch_m:
                        alongs.append(along)
                        break
                out.append(_Conflict(e.road, e.merge_start_m, road.lanes[0], hits[0][0],
                                     joined[0][0] if joined else hits[-1][0], min(alongs),
                                     max(alongs) - min(alongs), bool(joined)))
        self._conflict_memo[key] = out
        return out


@dataclass(frozen=True)
class _Conflict:
    road: str
    start_m: float  # the other approach's merge start (its station)
    lane_offset_m: float
    from_m: float  # the stretch of its path, from its merge start, where it can touch this path
    to_m: float
    mine_from_m: float  # where on this path (from the zone's start) the conflict area begins
    mine_length_m: float  # how long it is on this path
    joins: bool  # a merge: ``to_m`` is where its path joins this car's lane


def _stop_distance(v: float, u: float, tau: float, brake: float) -> float:
    """How far the car goes driving u for tau, then braking at ``brake`` to a stop."""
    if u < 0.0 and v + u * tau < 0.0:  # it stops within tau
        return v * v / (2.0 * -u)
    v_tau = v + u * tau
    return v * tau + 0.5 * u * tau * tau + v_tau * v_tau / (2.0 * brake)


def _largest_safe_u(v: float, u_lo: float, u_hi: float, tau: float, brake: float, room_m: float) -> float:
    """The largest u in [u_lo, u_hi] whose stopping distance fits ``room_m`` (u_lo if none does):
    the stopping distance grows with u, so bisection finds it."""
    if _stop_distance(v, u_lo, tau, brake) > room_m:
        return u_lo
    lo, hi = u_lo, u_hi
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if _stop_distance(v, mid, tau, brake) <= room_m:
            lo = mid
        else:
            hi = mid
    return lo
