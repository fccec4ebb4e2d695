"""Merge-experiment metrics, ``report.json`` and the seed's figures, from a run's traces.

Positions ``p`` are distances along a car's road from its control-zone entry (seed §III.A:
p = 0 at the entry, L at the merging zone, L + S at its exit), computed from ground truth for
the measured series and taken from the car's published virtual robot for the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocol.citymap import CityMap

REPORT_SCHEMA = "udssc.merge.report/1"


@dataclass
class CarTrace:
    """Everything recorded about one car during a run (lockstep samples at the control rate)."""

    car_id: str
    road: str
    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    v: list[float] = field(default_factory=list)
    station: list[float] = field(default_factory=list)  # unwrapped station on its road
    soc: list[float] = field(default_factory=list)
    drawn_mah: list[float] = field(default_factory=list)
    # the car's own InfoSets: (t, p_ref, v_ref, u_ref, queue_i, t_m, feasible)
    ref_t: list[float] = field(default_factory=list)
    ref_p: list[float] = field(default_factory=list)
    ref_v: list[float] = field(default_factory=list)
    ref_u: list[float] = field(default_factory=list)
    queue_index: int = 0
    planned_tm: float = 0.0
    feasible: bool = True


def _crossing(t: np.ndarray, p: np.ndarray, level: float) -> float | None:
    """First time p rises through level (linear interpolation), or None."""
    idx = np.nonzero((p[:-1] < level) & (p[1:] >= level))[0]
    if len(idx) == 0:
        return None
    i = idx[0]
    frac = (level - p[i]) / (p[i + 1] - p[i])
    return float(t[i] + frac * (t[i + 1] - t[i]))


@dataclass
class VehicleResult:
    trace: CarTrace
    entry_station: float  # unwrapped station of the first control-zone entry crossed
    t0: float | None
    tm: float | None
    tf: float | None
    v0: float
    p: np.ndarray  # measured p over the whole run


def analyse_vehicle(trace: CarTrace, city: CityMap) -> VehicleResult:
    """Find the first control-zone entry the car crosses and its t0, tm, tf (measured)."""
    zone = city.merging_zones[0]
    t = np.asarray(trace.t)
    s = np.asarray(trace.station)
    entry_station = city.first_entry_station(trace.road, float(s[0]))
    p = s - entry_station
    t0 = _crossing(t, p, 0.0)
    if t0 is None and p[0] >= 0.0:
        t0 = float(t[0])
    tm = _crossing(t, p, zone.control_length_m)
    tf = _crossing(t, p, zone.control_length_m + zone.length_m)
    v0 = float(np.interp(t0, t, np.asarray(trace.v))) if t0 is not None else 0.0
    return VehicleResult(trace, entry_station, t0, tm, tf, v0, p)


def _window(t: np.ndarray, t0: float, tf: float) -> np.ndarray:
    return (t >= t0 - 1e-9) & (t <= tf + 1e-9)


def tracking_rms(vr: VehicleResult, city: CityMap) -> float:
    """RMS distance between the car and its virtual robot over [t0, tf]."""
    tr = vr.trace
    if vr.t0 is None or vr.tf is None or not tr.ref_t:
        return math.nan
    road = city.road(tr.road)
    t = np.asarray(tr.t)
    rt = np.asarray(tr.ref_t)
    rp = np.asarray(tr.ref_p)
    errs = []
    for i in np.nonzero(_window(t, vr.t0, vr.tf))[0]:
        j = int(np.searchsorted(rt, t[i] - 1e-9))
        if j >= len(rt) or abs(rt[j] - t[i]) > 1e-6:
            continue
        ref = road.point_at(vr.entry_station + rp[j])
        errs.append(math.hypot(tr.x[i] - ref.x_m, tr.y[i] - ref.y_m))
    return float(math.sqrt(np.mean(np.square(errs)))) if errs else math.nan


def pairwise_metrics(results: list[VehicleResult], city: CityMap, collision_m: float) -> dict:
    """Collisions (episodes of centre distance < collision_m), lateral conflicts (two cars of
    different roads inside the merging zone at once, seed eq. lateral), and the minimum rear gap
    (centre to centre along the lane, seed eq. rearend) while the follower is in a zone."""
    zone = city.merging_zones[0]
    L, S = zone.control_length_m, zone.length_m
    n = len(results)
    t = np.asarray(results[0].trace.t)
    xs = np.array([r.trace.x for r in results])
    ys = np.array([r.trace.y for r in results])
    ps = np.array([r.p for r in results])
    roads = [r.trace.road for r in results]
    collisions = 0
    conflicts = 0
    min_gap = math.inf
    for a in range(n):
        for b in range(a + 1, n):
            d = np.hypot(xs[a] - xs[b], ys[a] - ys[b])
            close = d < collision_m
            collisions += int(np.sum(close[1:] & ~close[:-1]) + close[0])
            if roads[a] != roads[b]:
                both = (ps[a] >= L) & (ps[a] < L + S) & (ps[b] >= L) & (ps[b] < L + S)
                conflicts += int(np.sum(both[1:] & ~both[:-1]) + both[0])
    for k in range(len(t)):
        for f in range(n):
            pf = ps[f, k]
            if not 0.0 <= pf < L + S:
                continue  # the follower is outside the control and merging zones
            for lead in range(n):
                pl = ps[lead, k]
                if lead == f or pl < pf:
                    continue
                # ahead on the same road, or ahead inside the shared merging zone
                if roads[lead] == roads[f] or L <= pl < L + S:
                    min_gap = min(min_gap, pl - pf)
    return {"collisions": collisions, "lateral_conflicts": conflicts,
            "min_rear_gap_m": (None if math.isinf(min_gap) else float(min_gap))}


def sum_u2(results: list[VehicleResult]) -> float:
    """Σ_i ∫_{t0}^{tf} u_i² dt of the commanded (virtual robot) acceleration — the seed's cost."""
    total = 0.0
    for r in results:
        tr = r.trace
        if r.t0 is None or r.tf is None or len(tr.ref_t) < 2:
            continue
        rt, ru = np.asarray(tr.ref_t), np.asarray(tr.ref_u)
        m = _window(rt, r.t0, r.tf)
        if m.sum() >= 2:
            total += float(np.trapezoid(ru[m] ** 2, rt[m]))
    return total


def series(vr: VehicleResult, city: CityMap, rate_hz: float = 50.0) -> tuple[dict, dict]:
    """Reference and measured {t, p, v(, u)} from t0 to tf (or to the end of the run)."""
    tr = vr.trace
    if vr.t0 is None:
        return {"t": [], "p": [], "v": [], "u": []}, {"t": [], "p": [], "v": []}
    t_end = vr.tf if vr.tf is not None else tr.t[-1]
    t = np.asarray(tr.t)
    m = _window(t, vr.t0, t_end)
    measured = {"t": _r(t[m]), "p": _r(vr.p[m]), "v": _r(np.asarray(tr.v)[m])}
    rt = np.asarray(tr.ref_t)
    rm = _window(rt, vr.t0, t_end) if len(rt) else np.zeros(0, bool)
    reference = {"t": _r(rt[rm]), "p": _r(np.asarray(tr.ref_p)[rm]), "v": _r(np.asarray(tr.ref_v)[rm]),
                 "u": _r(np.asarray(tr.ref_u)[rm])}
    return reference, measured


def _soc_series(tr: CarTrace, rate_hz: float = 2.0) -> dict:
    """State of charge over the whole run, thinned to ``rate_hz`` for the SOC figure."""
    if not tr.t:
        return {"t": [], "soc": []}
    stride = max(1, round((len(tr.t) / max(tr.t[-1] - tr.t[0], 1e-9)) / rate_hz))
    return {"t": _r(np.asarray(tr.t[::stride])), "soc": [round(v, 8) for v in tr.soc[::stride]]}


def _r(a: np.ndarray) -> list[float]:
    return [round(float(v), 6) for v in a]


def _round(v: float | None, nd: int = 6) -> float | None:
    return None if v is None or (isinstance(v, float) and math.isnan(v)) else round(float(v), nd)


def build_report(*, controller: str, seed: int, firmware: str, params: dict, traces: list[CarTrace],
                 city: CityMap, realtime_factor: float, wall_s: float, collision_m: float = 0.10,
                 extra: dict | None = None) -> dict:
    results = [analyse_vehicle(tr, city) for tr in traces]
    t0s = [r.t0 for r in results if r.t0 is not None]
    tfs = [r.tf for r in results if r.tf is not None]
    all_merged = len(tfs) == len(results)
    completion = (max(tfs) - min(t0s)) if (t0s and all_merged) else None
    vehicles = []
    for r in results:
        reference, measured = series(r, city)
        vehicles.append({
            "id": r.trace.car_id, "road": r.trace.road, "queue_index": r.trace.queue_index,
            "t0": _round(r.t0), "v0": _round(r.v0), "tm": _round(r.tm), "tf": _round(r.tf),
            "planned_tm": _round(r.trace.planned_tm), "feasible": r.trace.feasible,
            "tracking_rms_m": _round(tracking_rms(r, city), 7),
            "battery_mAh": _round(r.trace.drawn_mah[-1] if r.trace.drawn_mah else 0.0),
            "final_soc": _round(r.trace.soc[-1] if r.trace.soc else 1.0),
            "reference": reference, "measured": measured,
            "soc": _soc_series(r.trace),
        })
    report = {
        "schema": REPORT_SCHEMA,
        "controller": controller,
        "seed": seed,
        "firmware": firmware,
        "params": params,
        "merge_completion_s": _round(completion),
        "all_merged": all_merged,
        **pairwise_metrics(results, city, collision_m),
        "energy": {"sum_u2": _round(sum_u2(results), 9),
                   "battery_mAh": _round(sum(tr.drawn_mah[-1] for tr in traces if tr.drawn_mah))},
        "realtime_factor": round(realtime_factor, 3),
        "wall_s": round(wall_s, 3),
        "vehicles": vehicles,
    }
    if extra:
        report.update(extra)
    return report


# fields that depend on the wall clock; "recording" counts every udssc/v1/** sample, including the
# cars' "joined" announcements, which repeat every 0.5 s of wall time until the first step
WALL_CLOCK_FIELDS = ("realtime_factor", "wall_s", "recording")
