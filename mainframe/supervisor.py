"""Whether what a car says about itself is what motion capture measures of it.

Every car publishes where it is (its information set: route, distance along it, speed) and the
other cars plan with it. A car that lies, with its own valid certificate and every field inside
the contract's ranges (it has stopped in a zone but says it keeps driving), is caught here: each
information set is compared with that car's measured pose (projected on the route it names) and
speed. A car that disagrees for longer than ``after_s`` is *untrusted*: the mainframe names it in
every car's :class:`~protocol.zenoh_v1.Observed` (its Y is then not believed: the cars see it by
motion capture only, through their shields) and a safety event says so. It is trusted again once
it has agreed for ``restore_s``. The supervisor measures and flags; it drives no car.

The tolerances allow for what an honest car's information set cannot help: its age (a car
announces at 1 Hz outside the zones, so the claim is extrapolated at its own speed and the
tolerance grows with what an acceleration of ``u_max`` does in that time), the motion capture's
noise, and the car's estimate.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from protocol.citymap import CityMap, MapError
from protocol.zenoh_v1 import InfoSet, ObservedCar, SafetyEvent

EVENT_KINDS = ("untrusted", "trusted")  # the supervisor's SafetyEvent kinds


def event_record(ev: SafetyEvent) -> dict:
    """A supervisor event as a run's report lists it."""
    return {"kind": ev.kind, "t_s": round(ev.t_s, 3), "car": ev.car_a, "detail": ev.detail}


@dataclass(frozen=True)
class SupervisorParams:
    tolerance_m: float = 0.10  # where a car says it is vs where it is measured, for a fresh claim
    tolerance_mps: float = 0.10  # its speed
    lateral_m: float = 0.10  # how far off the route it names a car may be measured
    u_max_mps2: float = 0.5  # what an honest car's speed may have changed by per second since its claim
    max_claim_age_s: float = 1.5  # older claims are not compared (a silent car is the cars' business)
    after_s: float = 0.5  # disagreeing this long: untrusted
    restore_s: float = 3.0  # agreeing this long again: trusted


@dataclass
class _Record:
    info: InfoSet | None = None
    disagree_since: float | None = None
    agree_since: float | None = None
    why: str = ""


class Supervisor:
    def __init__(self, city: CityMap, params: SupervisorParams | None = None) -> None:
        self.city = city
        self.params = params or SupervisorParams()
        self._cars: dict[str, _Record] = {}
        self.untrusted: set[str] = set()
        self.counters: dict[str, int] = {"supervisor_checks": 0, "supervisor_disagreements": 0,
                                          "supervisor_untrusted": 0, "supervisor_unknown_route": 0}

    def on_info(self, info: InfoSet) -> None:
        rec = self._cars.setdefault(info.car_id, _Record())
        if rec.info is None or info.t_s >= rec.info.t_s:
            rec.info = info

    def step(self, now_s: float, measured: Mapping[str, ObservedCar]) -> list[SafetyEvent]:
        """Compare every car's newest claim with its measured state; the events of cars that became
        untrusted (or trusted again) now."""
        prm = self.params
        events = []
        for car_id, rec in self._cars.items():
            m, info = measured.get(car_id), rec.info
            if m is None or info is None or m.t_capture_s - info.t_s > prm.max_claim_age_s:
                continue
            why = self.disagreement(info, m)
            self.counters["supervisor_checks"] += 1
            if why:
                self.counters["supervisor_disagreements"] += 1
                rec.agree_since = None
                if rec.disagree_since is None:
                    rec.disagree_since = now_s
                if car_id not in self.untrusted and now_s - rec.disagree_since >= prm.after_s:
                    self.untrusted.add(car_id)
                    self.counters["supervisor_untrusted"] += 1
                    rec.why = why
                    events.append(SafetyEvent("untrusted", max(now_s, 0.0), car_id, car_id, 0.0, why[:200]))
            else:
                rec.disagree_since = None
                if rec.agree_since is None:
                    rec.agree_since = now_s
                if car_id in self.untrusted and now_s - rec.agree_since >= prm.restore_s:
                    self.untrusted.discard(car_id)
                    events.append(SafetyEvent("trusted", max(now_s, 0.0), car_id, car_id, 0.0,
                                              "its information set agrees with motion capture again"))
        return events

    def disagreement(self, info: InfoSet, m: ObservedCar) -> str:
        """Why an information set disagrees with the measured state ("" if it does not)."""
        prm = self.params
        route_id = info.route or info.road
        if not self.city.has_route(route_id):
            self.counters["supervisor_unknown_route"] += 1
            return f"it names route {route_id!r}, which the map does not have"
        route = self.city.route(route_id)
        age = m.t_capture_s - info.t_s  # the claim, carried to the measurement at its own speed
        claimed = route.normalize(info.d_m + info.v_mps * age) if route.closed else info.d_m + info.v_mps * age
        try:
            d, road_id, pr = self.city.route_project(route, m.x_m, m.y_m, m.yaw_rad, near_m=claimed, window_m=0.5)
        except MapError:
            return f"it names route {route_id!r}, which it cannot be on"
        off = d - claimed
        if route.closed:
            off = (off + route.length_m / 2) % route.length_m - route.length_m / 2
        slack = prm.u_max_mps2 * abs(age)
        if abs(off) > prm.tolerance_m + 0.5 * slack * abs(age):
            return f"it says it is at {claimed:.2f} m along {route_id}, motion capture has it {off:+.2f} m from there"
        if abs(info.v_mps - m.v_mps) > prm.tolerance_mps + slack:
            return f"it says {info.v_mps:.2f} m/s, motion capture measures {m.v_mps:.2f} m/s"
        lane = next((leg.lane for leg in route.legs if leg.road == road_id), 0)
        lateral = pr.lateral_m - self.city.roads[road_id].lanes[min(lane, len(self.city.roads[road_id].lanes) - 1)]
        if abs(lateral) > prm.lateral_m:
            return f"motion capture has it {lateral:+.2f} m off the route it names ({route_id})"
        return ""

