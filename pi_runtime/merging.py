"""Decentralized merging (seed §III) and the IDM baseline (seed §IV, REFERENCE §6).

Pieces, from pure to stateful:

* :func:`merge_time` — the merge-time recursion, eqs. (condition1a/1b) in the corrected form of
  REFERENCE §6 (clock times and durations kept apart), with infeasibility reported.
* :class:`Profile` / :func:`unconstrained_profile` — the closed-form energy-optimal solution of
  eq. (decentral) in relative time tau = t - t0.
* :func:`plan_profile` — the constrained problem: if the unconstrained arc breaks u or v bounds,
  t_m is *re-timed* (moved later, the smallest such time on a grid refined by bisection) until no
  bound is active (Malikopoulos, Beaver & Chremos, Automatica 2021). Arriving later never breaks
  a separation, and followers read the new t_m from our Y_i. No profile outside the bounds is
  ever returned: ``None`` means "no feasible arc", and the caller yields (stops before the zone).
* :func:`idm_accel`, :func:`gap_accepted` — the baseline.
* :class:`MergeController` — per-tick longitudinal decision for one car.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from pi_runtime.config import CarConfig
from protocol.citymap import CityMap, MergingZone, Region, ZonePos
from protocol.zenoh_v1 import InfoSet, QueueEntry, QueueSnapshot

BOUND_TOL = 1e-9


@dataclass(frozen=True)
class Bounds:
    """Seed eq. (speed_accel constraints): u_min <= u <= u_max, 0 <= v_min <= v <= v_max."""

    u_min_mps2: float
    u_max_mps2: float
    v_min_mps: float
    v_max_mps: float


# --------------------------------------------------------------------------- merge-time recursion


@dataclass(frozen=True)
class MergeTime:
    t_m_s: float
    feasible: bool
    reason: str = ""  # "" | "infeasible: ..." ; why the separation cannot be met within v_min
    t_sep_s: float | None = None  # the earliest entry the predecessor allows (None: no predecessor)


def merge_time(t0_s: float, v0_mps: float, distance_m: float, v_srz_mps: float, v_min_mps: float,
               v_max_mps: float, *, pred_t_m_s: float | None, same_road: bool, delta_m: float,
               zone_length_m: float, margin_s: float = 0.0, u_max_mps2: float | None = None,
               pred_t_f_s: float | None = None) -> MergeTime:
    """Corrected recursion (REFERENCE §6, seed eqs. condition1a/1b).

    t_i^m = max{ min{t_{i-1}^m + Delta, t0 + L/v_min}, t0 + L/v_i(t0), t0 + L/v_max },
    Delta = delta/v_srz (same road, j = 1) or S/v_srz (conflicting road, j = 2). With no
    predecessor (first car of an empty queue) t_1^m = max(t0 + L/v0, t0 + L/v_max): it cruises.
    If t_{i-1}^m + Delta > t0 + L/v_min the min would silently break the separation: the result
    is flagged infeasible and carries the separation time t_{i-1}^m + Delta instead.
    ``distance_m`` is L at entry (or L - p when re-planning from p). ``margin_s`` widens Delta:
    the seed's separation is exact, so a car tracking its profile a few millimetres late would
    share the merging zone with its conflicting predecessor for a few milliseconds.

    A pass that begins below v_min (a car started at rest inside the control zone) would make the
    cruise term t0 + L/v0 meaningless (L/v_min = 20 s of crawling, and every follower behind it):
    with ``u_max_mps2`` given, its earliest arrival is then accelerating at u_max to v_srz instead
    (a documented deviation from the seed, which only has cars entering at road speed).

    ``pred_t_f_s``: the conflicting predecessor's announced exit from the merging zone. It is
    t_{i-1}^m + S/v_srz when that car crosses at v_srz (Assumption 1), later when it had to cross
    slower (see :meth:`MergeController._proceed`); the separation waits for the later of the two.
    """
    v0 = min(max(v0_mps, v_min_mps, 1e-3), v_max_mps)
    t_cruise = t0_s + distance_m / v0
    if u_max_mps2 is not None and v0_mps < v_min_mps:
        t_cruise = t0_s + crossing_time(distance_m, max(v0_mps, 0.0), u_max_mps2, v_srz_mps)
    t_fastest = t0_s + distance_m / v_max_mps
    if pred_t_m_s is None:
        return MergeTime(max(t_cruise, t_fastest), True)
    gap = (delta_m if same_road else zone_length_m) / v_srz_mps + margin_s
    t_sep = pred_t_m_s + gap
    if not same_road and pred_t_f_s is not None and pred_t_f_s > 0:
        t_sep = max(t_sep, pred_t_f_s + margin_s)
    t_slowest = t0_s + distance_m / v_min_mps if v_min_mps > 0 else math.inf
    if t_sep > t_slowest:
        why = f"infeasible: separation needs t_m >= {t_sep:.3f} s but v_min allows at most {t_slowest:.3f} s"
        return MergeTime(max(t_sep, t_cruise, t_fastest), False, why, t_sep)
    return MergeTime(max(min(t_sep, t_slowest), t_cruise, t_fastest), True, "", t_sep)


# --------------------------------------------------------------------------- energy-optimal profile


@dataclass(frozen=True)
class Profile:
    """u = a tau + b, v = v0 + b tau + a tau^2/2, p = v0 tau + b tau^2/2 + a tau^3/6 on [0, T]."""

    a: float
    b: float
    v0_mps: float
    duration_s: float

    def u(self, tau: float) -> float:
        return self.a * tau + self.b

    def v(self, tau: float) -> float:
        return self.v0_mps + self.b * tau + 0.5 * self.a * tau * tau

    def p(self, tau: float) -> float:
        return self.v0_mps * tau + 0.5 * self.b * tau * tau + self.a * tau**3 / 6.0

    def cost(self) -> float:
        """1/2 integral of u^2 over [0, T] (exact for the affine u)."""
        t = self.duration_s
        return 0.5 * (self.a**2 * t**3 / 3.0 + self.a * self.b * t * t + self.b**2 * t)

    def extremes(self) -> tuple[float, float, float, float]:
        """(u_lo, u_hi, v_lo, v_hi) over [0, T]: u at the ends, v also at tau* = -b/a."""
        t = self.duration_s
        us = (self.u(0.0), self.u(t))
        vs = [self.v(0.0), self.v(t)]
        if self.a != 0.0:
            tau_star = -self.b / self.a
            if 0.0 < tau_star < t:
                vs.append(self.v(tau_star))
        return min(us), max(us), min(vs), max(vs)


def unconstrained_profile(distance_m: float, v0_mps: float, vf_mps: float, duration_s: float) -> Profile:
    """Closed form of eq. (decentral) without constraints (REFERENCE §6), relative time.

    a = [6(v0 + vf)T - 12D]/T^3,  b = 6D/T^2 - (4 v0 + 2 vf)/T.
    """
    t, d = duration_s, distance_m
    if not t > 0:
        raise ValueError(f"duration must be > 0, got {t}")
    a = (6.0 * (v0_mps + vf_mps) * t - 12.0 * d) / t**3
    b = 6.0 * d / t**2 - (4.0 * v0_mps + 2.0 * vf_mps) / t
    return Profile(a, b, v0_mps, t)


def closed_form_cost(distance_m: float, v0_mps: float, vf_mps: float, duration_s: float) -> float:
    """(2/T)(v0^2 + v0 vf + vf^2) - (6/T^2) D (v0 + vf) + (6/T^3) D^2."""
    t, d, v0, vf = duration_s, distance_m, v0_mps, vf_mps
    return 2.0 / t * (v0 * v0 + v0 * vf + vf * vf) - 6.0 / t**2 * d * (v0 + vf) + 6.0 / t**3 * d * d


def within_bounds(profile: Profile, bounds: Bounds, tol: float = BOUND_TOL) -> bool:
    u_lo, u_hi, v_lo, v_hi = profile.extremes()
    return (u_lo >= bounds.u_min_mps2 - tol and u_hi <= bounds.u_max_mps2 + tol
            and v_lo >= bounds.v_min_mps - tol and v_hi <= bounds.v_max_mps + tol)


@dataclass(frozen=True)
class Plan:
    profile: Profile
    duration_s: float  # T actually used (>= the requested one)
    retimed: bool


def plan_profile(distance_m: float, v0_mps: float, vf_mps: float, duration_s: float, bounds: Bounds,
                 *, max_extra_s: float = 60.0, grid: int = 240) -> Plan | None:
    """Energy-optimal arc to (D, vf) in T, re-timed later if a bound would be active; None if impossible.

    The returned profile satisfies every bound of ``bounds`` (checked analytically, to 1e-9).
    Re-timing scans T' in [T, T + max_extra_s] (geometric grid), then bisects the first feasible
    cell down to 1e-6 s, keeping the feasible end.
    """
    if distance_m <= 0 or not duration_s > 0:
        return None
    prof = unconstrained_profile(distance_m, v0_mps, vf_mps, duration_s)
    if within_bounds(prof, bounds):
        return Plan(prof, duration_s, False)
    t_hi = duration_s + max_extra_s
    if bounds.v_min_mps > 0:
        t_hi = min(t_hi, distance_m / bounds.v_min_mps * 1.5 + 1e-3)
    if t_hi <= duration_s:
        return None
    ratio = (t_hi / duration_s) ** (1.0 / grid)
    lo = duration_s
    for k in range(1, grid + 1):
        t = duration_s * ratio**k
        cand = unconstrained_profile(distance_m, v0_mps, vf_mps, t)
        if within_bounds(cand, bounds):
            hi, best = t, cand
            while hi - lo > 1e-6:
                mid = 0.5 * (lo + hi)
                m = unconstrained_profile(distance_m, v0_mps, vf_mps, mid)
                if within_bounds(m, bounds):
                    hi, best = mid, m
                else:
                    lo = mid
            return Plan(best, hi, True)
        lo = t
    return None


def safe_gap_m(v_mps: float, v_lead_mps: float, delta_m: float, u_min_mps2: float, reaction_s: float) -> float:
    """The centre gap below which a follower must brake: delta, plus what it closes on a car ahead
    that is slower (both braking at u_min: (v^2 - v_l^2)/(2|u_min|), and the closing speed times
    the reaction time). Equal speeds give exactly delta: the seed's constraint, unchanged."""
    v, vl = max(v_mps, 0.0), max(v_lead_mps, 0.0)
    closing = max(0.0, v - vl)
    return delta_m + max(0.0, v * v - vl * vl) / (2.0 * -u_min_mps2) + closing * reaction_s


def stop_accel(v_mps: float, distance_m: float, u_min_mps2: float) -> float:
    """Constant deceleration that stops within ``distance_m``, never harder than u_min (best effort)."""
    if v_mps <= 0:
        return 0.0
    if distance_m <= 1e-4:
        return u_min_mps2
    return max(-v_mps * v_mps / (2.0 * distance_m), u_min_mps2)


# --------------------------------------------------------------------------- baseline (IDM)


@dataclass(frozen=True)
class IdmParams:
    a_max_mps2: float = 0.3
    b_mps2: float = 0.3
    headway_s: float = 1.0
    s0_m: float = 0.1


def idm_accel(v_mps: float, v_desired_mps: float, gap_m: float | None, dv_mps: float, p: IdmParams) -> float:
    """IDM: a = a_max[1 - (v/v0)^4 - (s*/s)^2], s* = s0 + v T_h + v dv/(2 sqrt(a_max b)).

    ``gap_m`` is the bumper gap to the leader (None: free road), ``dv_mps`` = v - v_leader.
    """
    free = 1.0 - (max(v_mps, 0.0) / v_desired_mps) ** 4
    if gap_m is None:
        return p.a_max_mps2 * free
    s_star = p.s0_m + max(0.0, v_mps * p.headway_s + v_mps * dv_mps / (2.0 * math.sqrt(p.a_max_mps2 * p.b_mps2)))
    gap = max(gap_m, 1e-3)
    return p.a_max_mps2 * (free - (s_star / gap) ** 2)


def crossing_time(distance_m: float, v_mps: float, a_mps2: float, v_max_mps: float) -> float:
    """Time to cover distance_m from speed v accelerating at a up to v_max (a car leaving a stop line)."""
    v = max(v_mps, 0.0)
    v_max = max(v_max_mps, v, 1e-3)
    t_acc = (v_max - v) / a_mps2
    d_acc = (v + v_max) / 2.0 * t_acc
    if d_acc >= distance_m:
        return (-v + math.sqrt(v * v + 2.0 * a_mps2 * distance_m)) / a_mps2
    return t_acc + (distance_m - d_acc) / v_max


def gap_accepted(p_self_m: float, v_self_mps: float, zone: MergingZone, others: list[InfoSet],
                 priority_road: str, margin_s: float, a_mps2: float = 0.3, v_cruise_mps: float = 0.2) -> bool:
    """Baseline yielding: cross only if the merging zone is empty and no priority-road car arrives
    at it before we have cleared it (plus a margin)."""
    crossing_s = crossing_time(zone.control_length_m + zone.length_m - p_self_m, v_self_mps, a_mps2, v_cruise_mps)
    for o in others:
        if o.zone_id != zone.id:
            continue
        if o.region == "merge":
            return False
        if o.road == priority_road and o.region in ("approach", "control"):
            eta = (zone.control_length_m - o.p_m) / max(o.v_mps, 0.05)
            if eta < crossing_s + margin_s:
                return False
    return True


# --------------------------------------------------------------------------- zone geometry
# one definition, in the map: protocol.citymap.CityMap.zone_pos


def zone_pos(cmap: CityMap, road_id: str, s_m: float) -> ZonePos | None:
    """:meth:`CityMap.zone_pos` (kept as a function for the car's call sites)."""
    return cmap.zone_pos(road_id, s_m)


def leader_gap(own: InfoSet, others: list[InfoSet], road_length_m: float | None) -> tuple[InfoSet, float] | None:
    """The nearest car physically ahead on our lane and its centre-to-centre distance.

    Same road and lane: p difference (modulo the loop length). Another road: only while it is in
    the shared merging zone of the same zone and we have not passed it.
    """
    best: tuple[InfoSet, float] | None = None
    for o in others:
        if o.car_id == own.car_id:
            continue
        if o.road == own.road and o.lane == own.lane:
            d = o.p_m - own.p_m
            if road_length_m is not None:
                d %= road_length_m
        elif o.zone_id == own.zone_id and o.region == "merge" and own.region in ("approach", "control", "merge"):
            d = o.p_m - own.p_m
        else:
            continue
        if d > 0 and (best is None or d < best[1]):
            best = (o, d)
    return best


# --------------------------------------------------------------------------- per-car controller


@dataclass
class MergeParams:
    v_srz_mps: float
    v_cruise_mps: float
    delta_m: float
    bounds: Bounds
    idm: IdmParams
    car_length_m: float = 0.13
    controller: Literal["optimal", "baseline"] = "optimal"
    hold_margin_m: float = 0.2  # where a yielding car stops before the merging zone: > v_srz²/(2 u_max),
    #                             so that from standstill it can still reach v_srz at the zone
    gap_margin_s: float = 0.5
    separation_margin_s: float = 0.0  # added to Delta in the merge-time recursion
    replan_tol_s: float = 1e-3
    reaction_s: float = 0.06  # rear-end monitor: information set age (one tick) + tracking lag
    hold_gap_m: float = 0.02  # lateral monitor: where a held car stops, short of the merging zone
    lateral_margin_s: float = 0.05  # lateral monitor: the car in the zone must be out this long before we enter


@dataclass
class MergeState:
    """What this car knows about its pass through the current zone (feeds Y_i)."""

    zone_id: str = ""
    region: Region = "approach"
    queue_i: int = 0
    queue_j: int = 0
    t0_s: float = 0.0
    t_m_s: float = 0.0
    feasible: bool = True
    mode: str = "cruise"  # cruise | follow | wait_queue | wait_pred | profile | yield | merge | brake
    reason: str = ""
    plan: Plan | None = None
    plan_t_s: float = 0.0
    plan_p_m: float = 0.0
    planned_pred_t_m_s: float | None = None
    planned_pred_car_id: str = ""
    v0_mps: float = 0.0  # v_i(t_i^0), the speed at the control-zone entry
    p0_m: float = 0.0  # p_i(t_i^0): 0, or more for a pass that began inside the zone (a start there)
    t_f_s: float = 0.0  # announced merging-zone exit when crossing slower than v_srz (0: t_m + S/v_srz)
    accepted_gap: bool = False
    in_pass: bool = False
    counters: dict[str, int] = field(default_factory=lambda: {"plans": 0, "retimed": 0, "infeasible": 0,
                                                              "rear_end_brakes": 0})


@dataclass(frozen=True)
class Longitudinal:
    """The virtual robot's command: an acceleration, or an exact (p, v) from a profile."""

    u_mps2: float
    p_m: float | None = None
    v_mps: float | None = None


class MergeController:
    """Per-tick longitudinal decision of one car (seed §III + baseline); I/O-free."""

    def __init__(self, car_id: str, cmap: CityMap, road_id: str, lane: int, params: MergeParams) -> None:
        self.car_id = car_id
        self.cmap = cmap
        self.road_id = road_id
        self.lane = lane
        self.params = params
        self.road = cmap.road(road_id)
        self.state = MergeState()
        self._ref_t_s = 0.0

    def info(self, now_s: float, pos: ZonePos | None, p_est_m: float, v_est_mps: float) -> InfoSet:
        """Y_i(t) = {p_i, v_i, Q, t_i^m} (seed Def. 3), with the fields a follower needs."""
        st = self.state
        if st.t_f_s > 0:
            t_f = st.t_f_s  # announced by _proceed: crossing slower than v_srz
        else:
            t_f = st.t_m_s + (pos.zone.length_m / self.params.v_srz_mps if pos else 0.0) if st.t_m_s > 0 else 0.0
        return InfoSet(car_id=self.car_id, t_s=max(now_s, 0.0), road=self.road_id, lane=self.lane,
                       zone_id=pos.zone.id if pos else "", region=pos.region if pos else "approach",
                       p_m=max(-1e3, min(1e3, p_est_m)), v_mps=max(-2.0, min(2.0, v_est_mps)),
                       queue_i=st.queue_i, queue_j=st.queue_j, t0_s=max(st.t0_s, 0.0),
                       t_m_s=max(st.t_m_s, 0.0), t_f_s=max(t_f, 0.0), feasible=st.feasible)

    def step(self, now_s: float, pos: ZonePos | None, v_ref_mps: float, p_est_m: float, v_est_mps: float,
             queue: QueueSnapshot | None, infos: dict[str, InfoSet], ref_t_s: float | None = None) -> Longitudinal:
        """One decision at ``now_s``. ``pos``/``v_ref`` are the virtual robot's state at ``ref_t_s``
        (the previous tick; default now), ``p_est``/``v_est`` the car's. A plan starts from the
        virtual robot's state at the time that state holds, so the reference is the closed form from
        the entry (t_i^0, v_i(t_i^0)) and never stands still for a tick when it starts."""
        prm, st = self.params, self.state
        self._ref_t_s = now_s if ref_t_s is None else ref_t_s
        if pos is None:
            st.mode = "cruise"
            return Longitudinal(self._toward(v_ref_mps, prm.v_cruise_mps))
        prev_region = st.region
        if pos.zone.id != st.zone_id:
            self._reset(pos.zone.id)
            st = self.state
        if pos.region == "control" and not st.in_pass:
            # a new pass through this zone starts at the control-zone entry: t_i^0
            self._reset(pos.zone.id)
            st = self.state
            v0 = max(v_ref_mps, 0.0)
            ref_t = self._ref_t_s
            if v0 > 1e-3 and pos.p_m <= v0 * (now_s - ref_t) + 1e-9:
                # crossed the entry during the last tick: t_i^0 is that crossing, p_i(t_i^0) = 0
                st.in_pass, st.t0_s, st.v0_mps, st.p0_m = True, ref_t - pos.p_m / v0, v0, 0.0
            else:  # the pass begins inside the zone (a start there)
                st.in_pass, st.t0_s, st.v0_mps, st.p0_m = True, now_s, v0, pos.p_m
        elif pos.region in ("approach", "exit"):
            st.in_pass = False
            if prev_region == "merge":
                st.queue_i = st.queue_j = 0  # left the queue (the coordinator drops us too)
        st.region = pos.region

        own = self.info(now_s, pos, p_est_m, v_est_mps)
        others = [o for cid, o in infos.items() if cid != self.car_id]
        lead = leader_gap(own, others, self.road.length_m if self.road.closed else None)

        # Rear-end monitor (seed eq. rearend), outside every plan: brake whenever the car ahead is
        # closer than delta plus the distance we close on it while braking at u_min (and while its
        # information set is a tick old). delta alone is only enough while the car ahead keeps its
        # profile; when it brakes for traffic ahead of it, a follower at road speed would otherwise
        # close in by v^2/(2|u_min|) more (measured: 0.12 m centre gaps, overlapping footprints).
        if lead is not None:
            safe_m = safe_gap_m(v_ref_mps, lead[0].v_mps, prm.delta_m, prm.bounds.u_min_mps2, prm.reaction_s)
            if lead[1] < safe_m:
                if st.mode != "brake":
                    st.counters["rear_end_brakes"] += 1
                st.mode, st.reason = "brake", (f"rear-end gap {lead[1]:.3f} m < {safe_m:.3f} m (delta "
                                               f"{prm.delta_m} m + closing) to {lead[0].car_id}")
                st.plan = None  # re-plan from the new state once the gap is back
                return Longitudinal(prm.bounds.u_min_mps2)

        # Lateral monitor (seed eq. lateral), outside every plan: a car of another road is inside the
        # merging zone (slowed there by traffic ahead, as on a full loop): hold before the zone until
        # it has left, whatever the plan says. Announced times cannot foresee a car stopped in the zone.
        occupant = self._zone_occupant(pos, others)
        if occupant is not None and pos.region in ("approach", "control"):
            to_zone = pos.zone.control_length_m - pos.p_m
            v = max(v_ref_mps, 0.0)
            braking_m = v * v / (2.0 * -prm.bounds.u_min_mps2) + v * prm.reaction_s + prm.hold_gap_m
            # it leaves before we arrive (the separation of the recursion, as planned): nothing to do
            exit_s = (pos.zone.control_length_m + pos.zone.length_m - occupant.p_m) / max(occupant.v_mps, 0.01)
            arrive_s = to_zone / max(v, 0.01)
            if 0.0 <= to_zone <= braking_m + prm.hold_gap_m and exit_s + prm.lateral_margin_s > arrive_s:
                if st.mode != "hold_lateral":
                    st.counters["lateral_holds"] = st.counters.get("lateral_holds", 0) + 1
                st.mode, st.reason = "hold_lateral", f"{occupant.car_id} of {occupant.road} is in the merging zone"
                st.plan = None
                return Longitudinal(stop_accel(v, max(to_zone - prm.hold_gap_m, 0.0), prm.bounds.u_min_mps2))

        if pos.region == "control":
            if prm.controller == "baseline":
                return self._baseline_control(now_s, pos, v_ref_mps, own, others, lead)
            return self._optimal_control(now_s, pos, v_ref_mps, queue, infos)
        if pos.region == "merge":
            st.mode = "merge"
            if prm.controller == "optimal":
                if st.t_f_s > 0:  # proceeding: keep to the exit time announced in Y_i
                    return Longitudinal(self._accelerate_to_srz(v_ref_mps))
                return Longitudinal(self._toward(v_ref_mps, prm.v_srz_mps))
        # approach / exit / baseline in the merging zone: car following at road speed
        st.mode = "follow"
        return Longitudinal(self._idm(v_ref_mps, prm.v_cruise_mps, lead))

    # ------------------------------------------------------------------ helpers

    def _reset(self, zone_id: str) -> None:
        counters = self.state.counters
        self.state = MergeState(zone_id=zone_id, counters=counters)

    def _zone_occupant(self, pos: ZonePos, others: list[InfoSet]) -> InfoSet | None:
        """A car of another road inside this car's merging zone (by its latest Y), if any."""
        return next((o for o in others if o.zone_id == pos.zone.id and o.road != self.road_id
                     and o.region == "merge"), None)

    def _toward(self, v_mps: float, target_mps: float) -> float:
        """Approach a speed with a 0.5 s time constant, within [u_min, u_max]."""
        b = self.params.bounds
        return min(max((target_mps - v_mps) / 0.5, b.u_min_mps2), b.u_max_mps2)

    def _idm(self, v_mps: float, v_desired: float, lead: tuple[InfoSet, float] | None,
             stop_line_m: float | None = None) -> float:
        prm = self.params
        gap, dv = None, 0.0
        if lead is not None:
            gap, dv = lead[1] - prm.car_length_m, v_mps - lead[0].v_mps
        if stop_line_m is not None and (gap is None or stop_line_m < gap):
            gap, dv = stop_line_m, v_mps
        u = idm_accel(v_mps, v_desired, gap, dv, prm.idm)
        return min(max(u, prm.bounds.u_min_mps2), prm.bounds.u_max_mps2)

    def _yield(self, pos: ZonePos, v_mps: float, mode: str, reason: str) -> Longitudinal:
        """Conservative: plan to stop before the merging zone (never guess)."""
        st = self.state
        st.mode, st.reason, st.plan = mode, reason, None
        hold = pos.zone.control_length_m - self.params.hold_margin_m - pos.p_m
        return Longitudinal(stop_accel(v_mps, hold, self.params.bounds.u_min_mps2))

    def _optimal_control(self, now_s: float, pos: ZonePos, v_mps: float, queue: QueueSnapshot | None,
                         infos: dict[str, InfoSet]) -> Longitudinal:
        prm, st = self.params, self.state
        entry = _own_entry(queue, self.car_id, pos.zone.id)
        if entry is None:
            st.queue_i = st.queue_j = 0
            return self._yield(pos, v_mps, "wait_queue", "in the control zone without the coordinator's queue")
        st.queue_i, st.queue_j = entry.i, entry.j
        pred = next((e for e in queue.entries if e.i == entry.i - 1), None) if queue and entry.i > 1 else None
        pred_info = infos.get(pred.car_id) if pred else None
        if st.plan is not None:
            # t_i^m, once computed, stands (seed §III.B: later arrivals and the departure of cars that
            # already merged do not change it); re-plan only when the same predecessor re-timed
            planned = st.planned_pred_car_id
            info = infos.get(planned) if planned else None
            retimed = (info is not None and info.region == "control" and info.t_m_s > 0.0
                       and abs(info.t_m_s - (st.planned_pred_t_m_s or 0.0)) > prm.replan_tol_s)
            if not retimed:
                return self._follow_plan(now_s, pos, v_mps)
        pred_t_m: float | None = None
        if pred is not None:
            if pred_info is None or pred_info.t_m_s <= 0.0:
                why = f"waiting for Y_{entry.i - 1} of the car ahead in the queue"
                return self._yield(pos, v_mps, "wait_pred", why)
            pred_t_m = pred_info.t_m_s
        pred_t_f = pred_info.t_f_s if pred_info is not None else None
        dist = pos.zone.control_length_m - pos.p_m
        if dist <= 1e-3:
            st.mode = "merge"
            return Longitudinal(self._toward(v_mps, prm.v_srz_mps))
        b = prm.bounds
        # the recursion uses the entry conditions t_i^0, v_i(t_i^0) and L (seed eqs. condition1a/1b),
        # whatever the car's state now: re-planning from a slowed state must not push t_m later
        mt = merge_time(st.t0_s, st.v0_mps, pos.zone.control_length_m - st.p0_m, prm.v_srz_mps, b.v_min_mps,
                        b.v_max_mps, pred_t_m_s=pred_t_m, same_road=entry.j == 1, delta_m=prm.delta_m,
                        zone_length_m=pos.zone.length_m, margin_s=prm.separation_margin_s,
                        u_max_mps2=b.u_max_mps2, pred_t_f_s=pred_t_f)
        st.feasible = mt.feasible
        if not mt.feasible:
            st.counters["infeasible"] += 1
        # a car already below v_min (it was stopped or slowed) is only asked not to go lower
        bounds = Bounds(b.u_min_mps2, b.u_max_mps2, min(b.v_min_mps, max(v_mps, 0.0)), max(b.v_max_mps, v_mps))
        # the profile starts from the current state; plan_profile re-times t_m later if it must
        ref_t = self._ref_t_s  # the virtual robot's (dist, v) hold at ref_t, the previous tick
        plan = plan_profile(dist, max(v_mps, 0.0), prm.v_srz_mps, max(mt.t_m_s - ref_t, 1e-3), bounds)
        if plan is None:
            return self._proceed_or_hold(now_s, pos, v_mps, dist, mt)
        st.t_f_s = 0.0
        st.counters["plans"] += 1
        st.counters["retimed"] += int(plan.retimed)
        st.plan, st.plan_t_s, st.plan_p_m = plan, ref_t, pos.p_m
        st.planned_pred_t_m_s, st.planned_pred_car_id = pred_t_m, (pred.car_id if pred else "")
        st.t_m_s = ref_t + plan.duration_s
        st.reason = mt.reason
        return self._follow_plan(now_s, pos, v_mps)

    def _proceed_or_hold(self, now_s: float, pos: ZonePos, v_mps: float, dist_m: float,
                         mt: MergeTime) -> Longitudinal:
        """No energy-optimal arc reaches (L, v_srz) within the bounds from here: the car is too close
        to the merging zone to reach v_srz (it was held, braked or placed there) or too slow.

        Never a deadlock: hold before the zone only until the predecessor's separation time, then
        proceed at up to u_max toward v_srz, announcing the real arrival t_m and the (later) exit
        t_f in Y_i, so a conflicting follower waits for that exit (see ``merge_time``)."""
        prm, st = self.params, self.state
        b = prm.bounds
        v = max(v_mps, 0.0)
        t_arrive = now_s + crossing_time(dist_m, v, b.u_max_mps2, prm.v_srz_mps)
        if mt.t_sep_s is not None and t_arrive < mt.t_sep_s:
            st.t_m_s = mt.t_sep_s
            return self._yield(pos, v_mps, "yield", f"no profile reaches the zone: holding until the separation "
                                                    f"time {mt.t_sep_s:.2f} s")
        if st.mode != "proceed":
            st.counters["proceeds"] = st.counters.get("proceeds", 0) + 1
        st.mode, st.plan, st.feasible = "proceed", None, False
        st.t_m_s = t_arrive
        st.t_f_s = now_s + crossing_time(dist_m + pos.zone.length_m, v, b.u_max_mps2, prm.v_srz_mps)
        st.reason = (f"no profile reaches (L, v_srz) from v = {v:.3f} m/s, {dist_m:.3f} m before the zone: "
                     f"proceeding at up to u_max, exit at {st.t_f_s:.2f} s")
        return Longitudinal(self._accelerate_to_srz(v))

    def _accelerate_to_srz(self, v_mps: float) -> float:
        """u_max up to v_srz (what crossing_time assumes for the announced t_m and t_f), then hold it."""
        prm = self.params
        if v_mps < prm.v_srz_mps - 1e-3:
            return prm.bounds.u_max_mps2
        return self._toward(v_mps, prm.v_srz_mps)

    def _follow_plan(self, now_s: float, pos: ZonePos, v_mps: float) -> Longitudinal:
        st = self.state
        assert st.plan is not None
        elapsed = max(now_s - st.plan_t_s, 0.0)
        st.mode = "profile"
        prof, T = st.plan.profile, st.plan.duration_s
        if elapsed >= T:
            # the profile ends at p = L, v = v_srz: cruise on at v_srz (Assumption 1) so the virtual
            # robot crosses into the merging zone even when p(T) lands a hair short of L
            return Longitudinal(0.0, st.plan_p_m + prof.p(T) + prof.v(T) * (elapsed - T), prof.v(T))
        return Longitudinal(prof.u(elapsed), st.plan_p_m + prof.p(elapsed), prof.v(elapsed))

    def _baseline_control(self, now_s: float, pos: ZonePos, v_mps: float, own: InfoSet, others: list[InfoSet],
                          lead: tuple[InfoSet, float] | None) -> Longitudinal:
        prm, st = self.params, self.state
        priority_road = pos.zone.entries[0].road
        stop_line = None
        # decide near the line (like a driver at a yield sign), with a fresh view of the other cars
        # the map's stop line: closer to the merging zone the roads are less than a lane apart
        entry = pos.zone.entry_for(self.road_id)
        stop_margin_m = entry.stop_line_m if entry is not None else 0.05
        # (IDM holds its standstill gap s0 short of the line, so the decision zone reaches past it)
        decide_m = max(0.3, v_mps * v_mps / (2.0 * -prm.bounds.u_min_mps2)) + stop_margin_m + prm.idm.s0_m
        near_line = pos.p_m >= pos.zone.control_length_m - decide_m and now_s - st.t0_s >= 0.2
        if self.road_id != priority_road and not st.accepted_gap:
            if near_line and gap_accepted(pos.p_m, v_mps, pos.zone, others, priority_road, prm.gap_margin_s,
                                          prm.idm.a_max_mps2, prm.v_cruise_mps):
                st.accepted_gap = True
            else:
                stop_line = pos.zone.control_length_m - stop_margin_m - pos.p_m
                st.reason = "yielding to the main road"
        st.mode = "follow" if stop_line is None else "yield"
        return Longitudinal(self._idm(v_mps, prm.v_cruise_mps, lead, stop_line))


def merge_params(cfg: CarConfig) -> MergeParams:
    """The merging parameters of a car, from its configuration (their one definition:
    ``limits`` and ``idm`` of :class:`pi_runtime.config.CarConfig`)."""
    lim, i, m = cfg.limits, cfg.idm, cfg.merging
    bounds = Bounds(lim.u_min_mps2, lim.u_max_mps2, lim.v_min_mps, lim.v_max_mps)
    return MergeParams(v_srz_mps=lim.v_srz_mps, v_cruise_mps=lim.v_cruise_mps, delta_m=lim.delta_m, bounds=bounds,
                       idm=IdmParams(i.a_max_mps2, i.b_mps2, i.headway_s, i.s0_m), car_length_m=cfg.vehicle.length_m,
                       controller=cfg.service.controller, gap_margin_s=i.gap_margin_s,
                       separation_margin_s=lim.separation_margin_s, hold_margin_m=m.hold_margin_m,
                       replan_tol_s=m.replan_tol_s, reaction_s=m.reaction_s, hold_gap_m=m.hold_gap_m,
                       lateral_margin_s=m.lateral_margin_s)


def _own_entry(queue: QueueSnapshot | None, car_id: str, zone_id: str) -> QueueEntry | None:
    if queue is None or queue.zone_id != zone_id:
        return None
    return next((e for e in queue.entries if e.car_id == car_id), None)
