"""Merge-experiment metrics, ``report.json`` and the seed's figures, from a run's traces.

Positions ``p`` are distances along a car's road from its control-zone entry (seed §III.A:
p = 0 at the entry, L at the merging zone, L + S at its exit), computed from ground truth for
the measured series and taken from the car's published virtual robot for the reference.
"In the control zone" means 0 <= p < L on any lap (p taken modulo the loop's length).

Safety and sweep fields of the report (top level, SI units):

- ``collisions``: episodes (per pair of cars, a run of consecutive samples) in which the two
  footprints (oriented rectangles body_length_m x body_width_m of the vehicle model, at the ground
  truth pose) overlap. Centre distances are not enough: cars are longer than wide.
- ``near_misses``: episodes in which two footprints come closer than ``near_miss_m`` (0.02 m)
  without overlapping at any sample of the episode (an approach that ends in overlap is a collision).
- ``safety_events``: every collision and near-miss episode (the first MAX_EVENTS): kind, the pair,
  the time the footprints were closest and their separation then (negative: overlap depth).
- ``lateral_conflicts``: episodes of two cars *of different roads* inside the merging zone at once
  (seed eq. lateral; same-road cars delta apart may share it), first pass.
- ``min_rear_gap_m``: smallest centre-to-centre distance along the lane to a car ahead (same road,
  or anywhere in the shared merging zone) while the follower is in a zone, first pass (seed eq. rearend).
- ``stalls``: cars that stood still (|v| < 0.01 m/s) in the control zone for more than 5 s in a row
  after the start command (params ``settle_s``): a deadlock or a car waiting for a gap that never comes.
- ``bound_violations``: per car, episodes of consecutive reference samples in which the commanded
  ref_v leaves [v_min - 1e-3, v_max + 1e-3] or ref_u leaves [u_min - 1e-3, u_max + 1e-3] while the car
  is in the control zone (params v_min, v_max, u_min, u_max), summed over cars, from the start
  command on (before it no car is driven: a car a scenario placed inside the zone stands there at
  v = 0). The seed's problem has these as hard constraints, so *every* cause counts, including the
  car's own safety actions: the rear-end monitor brakes at u_min (inside the u bounds) but the speed it
  leaves can be below v_min, and the lateral monitor's hold stops the car in the zone. Such a brake is
  the right thing to do, and it still means the run left the seed's model: it is counted, not excused.
  ``bound_violation_events`` lists the first MAX_EVENTS episodes: the car, when it began and ended,
  which bound (``v_min``, ``v_max``, ``u_min``, ``u_max``) and the furthest value past it.
- ``zone_throughput_cps``: cars that left the merging zone (first pass) divided by (last exit time -
  first merging-zone entry time); None with fewer than 2 such cars. ``zone_throughput_bound_cps`` =
  v_srz / S is its bound for alternating roads (consecutive entries at least Delta = S / v_srz apart),
  so a sweep can say how close a controller comes to the zone's capacity.

Per vehicle, ``optimum_max_err_p_m`` / ``optimum_max_err_v_mps``: the largest deviation of the
reference (ref_p, ref_v) over [t0, planned_tm] from the unconstrained energy-optimal profile of eq.
(decentral) (REFERENCE §6, ``pi_runtime.merging.unconstrained_profile``) from (t0, v0 = ref_v(t0), p = 0)
to (planned_tm, v_srz, p = L); None without a planned_tm. ``optimum_closed_form``: both within
OPTIMUM_TOL_P_M (3 mm) and OPTIMUM_TOL_V_MPS (6 mm/s), i.e. the car drove the closed form from its entry
(issue 11 item 7); None without a planned_tm. When it did not, ``optimum_left_at_s`` is the first
reference sample off the closed form and ``optimum_note`` says what the reference did there: the
commanded u at u_min (a monitor braked), v at v_min (the v_min constraint was active), or a new plan
(re-timed: a bound, a brake or the predecessor moved t_m). A plan that a bound re-timed *at the entry*
(``pi_runtime.merging.plan_profile``) is still the closed form to its planned_tm: such a car is within
the tolerance, and its re-timing shows as a planned_tm later (or, from a slow entry, earlier) than the
recursion's t0 + L/v0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from pi_runtime.merging import unconstrained_profile
from protocol.citymap import CityMap
from sim_harness.footprint import separations_m
from sim_harness.vehicle_model import load_vehicle_model

REPORT_SCHEMA = "udssc.merge.report/1"
MAX_EVENTS = 100  # safety_events listed in a report (all are counted)
NEAR_MISS_M = 0.02  # footprints closer than this (without overlapping) are a near miss
STALL_SPEED_MPS = 0.01
STALL_S = 5.0
BOUND_TOL = 1e-3
OPTIMUM_TOL_P_M = 0.003  # issue 11 item 7: the reference equals the closed form within 3 mm ...
OPTIMUM_TOL_V_MPS = 0.006  # ... and 6 mm/s
_PAIR_CHUNK = 256  # pairs per block in the pairwise arrays (bounds the memory to a few MB)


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
    yaw: list[float] = field(default_factory=list)  # ground-truth heading, rad (empty: the lane's)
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


def _episodes(mask: np.ndarray) -> int:
    """Runs of consecutive True along the last axis, summed over the other axes."""
    if mask.shape[-1] == 0:
        return 0
    return int(np.sum(mask[..., 1:] & ~mask[..., :-1]) + np.sum(mask[..., 0]))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of True in a 1-D mask."""
    m = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _yaw(trace: CarTrace, city: CityMap) -> np.ndarray:
    """The recorded heading, or (traces without yaw) the lane heading at each station."""
    if trace.yaw:
        if len(trace.yaw) != len(trace.t):
            raise ValueError(f"car {trace.car_id}: {len(trace.yaw)} yaw samples for {len(trace.t)} times")
        return np.asarray(trace.yaw, dtype=float)
    road = city.road(trace.road)
    return np.array([road.point_at(s).heading_rad for s in trace.station])


def footprint_episodes(results: list[VehicleResult], city: CityMap, length_m: float, width_m: float,
                       near_miss_m: float = NEAR_MISS_M) -> dict:
    """Collision and near-miss episodes of every pair of footprints (see the module docstring).

    Only the samples whose centres are within the footprint diagonal + near_miss_m get the exact
    separation: farther apart two rectangles cannot come that close."""
    n = len(results)
    if n < 2:
        return {"collisions": 0, "near_misses": 0, "safety_events": []}
    xs = np.array([r.trace.x for r in results], dtype=float)
    ys = np.array([r.trace.y for r in results], dtype=float)
    yaws = np.array([_yaw(r.trace, city) for r in results])
    ia, ib = np.triu_indices(n, 1)
    reach2 = (math.hypot(length_m, width_m) + near_miss_m) ** 2
    collisions = near = 0
    events: list[dict] = []  # each episode: kind, the pair, when it was closest and how close
    for c0 in range(0, len(ia), _PAIR_CHUNK):
        a, b = ia[c0:c0 + _PAIR_CHUNK], ib[c0:c0 + _PAIR_CHUNK]
        cand = (xs[a] - xs[b]) ** 2 + (ys[a] - ys[b]) ** 2 <= reach2  # (pairs, samples)
        pi, k = np.nonzero(cand)
        if len(pi) == 0:
            continue
        rows, row = np.unique(pi, return_inverse=True)  # only the pairs that ever come close
        ga, gb = a[pi], b[pi]
        sep = separations_m(np.stack([xs[ga, k], ys[ga, k], yaws[ga, k]], -1),
                            np.stack([xs[gb, k], ys[gb, k], yaws[gb, k]], -1), length_m, width_m)
        shape = (len(rows), cand.shape[1])
        overlap = np.zeros(shape, bool)
        close = np.zeros(shape, bool)
        overlap[row, k] = sep < 0.0
        close[row, k] = sep < near_miss_m
        collisions += _episodes(overlap)
        # number the close episodes; those containing an overlapping sample are collisions
        starts = close.copy()
        starts[:, 1:] &= ~close[:, :-1]
        label = np.cumsum(starts, axis=1) + (np.arange(len(rows)) * (shape[1] + 1))[:, None]
        near += int(starts.sum()) - len(np.unique(label[overlap]))
        sep_full = np.full(shape, np.inf)
        sep_full[row, k] = sep
        for r_i, pair_row in enumerate(rows):
            for first, last in _runs(close[r_i]):
                i_min = first + int(np.argmin(sep_full[r_i, first:last + 1]))
                if len(events) < MAX_EVENTS:
                    events.append({"kind": "collision" if overlap[r_i, first:last + 1].any() else "near_miss",
                                   "a": results[int(a[pair_row])].trace.car_id,
                                   "b": results[int(b[pair_row])].trace.car_id,
                                   "t_s": round(float(results[0].trace.t[i_min]), 3),
                                   "separation_m": round(float(sep_full[r_i, i_min]), 4)})
    events.sort(key=lambda e: (e["t_s"], e["a"], e["b"]))
    return {"collisions": collisions, "near_misses": near, "safety_events": events}



def pairwise_metrics(results: list[VehicleResult], city: CityMap, length_m: float, width_m: float,
                     near_miss_m: float = NEAR_MISS_M) -> dict:
    """Footprint collisions and near misses, lateral conflicts (two cars of different roads inside
    the merging zone at once, seed eq. lateral), and the minimum rear gap (centre to centre along the
    lane, seed eq. rearend) while the follower is in a zone (first pass, measured p)."""
    zone = city.merging_zones[0]
    L, S = zone.control_length_m, zone.length_m
    n = len(results)
    out = footprint_episodes(results, city, length_m, width_m, near_miss_m)
    if n == 0:
        return {**out, "lateral_conflicts": 0, "min_rear_gap_m": None}
    ps = np.array([r.p for r in results], dtype=float)
    roads = np.array([r.trace.road for r in results])
    in_merge = (ps >= L) & (ps < L + S)
    ia, ib = np.triu_indices(n, 1)
    other = roads[ia] != roads[ib]
    conflicts = _episodes(in_merge[ia[other]] & in_merge[ib[other]])
    min_gap = math.inf
    for f in range(n):
        follower_in = (ps[f] >= 0.0) & (ps[f] < L + S)  # in the control or merging zone
        if not follower_in.any():
            continue
        gap = ps - ps[f]  # (leaders, samples)
        # ahead on the same road, or ahead inside the shared merging zone
        ok = (gap >= 0.0) & follower_in & ((roads == roads[f])[:, None] | in_merge)
        ok[f] = False
        if ok.any():
            min_gap = min(min_gap, float(gap[ok].min()))
    return {**out, "lateral_conflicts": conflicts,
            "min_rear_gap_m": (None if math.isinf(min_gap) else float(min_gap))}


def _lap_p(vr: VehicleResult, city: CityMap) -> np.ndarray:
    """p on the current lap: modulo the loop length on a closed road (negative p stays outside)."""
    road = city.road(vr.trace.road)
    return np.mod(vr.p, road.length_m) if road.closed else vr.p


def stalls(results: list[VehicleResult], city: CityMap, speed_mps: float = STALL_SPEED_MPS,
           min_s: float = STALL_S, t_start_s: float = 0.0) -> int:
    """Cars that stood still in the control zone for more than ``min_s`` without a break, after ``t_start_s``."""
    big_l = city.merging_zones[0].control_length_m
    count = 0
    for r in results:
        t = np.asarray(r.trace.t, dtype=float)
        p = _lap_p(r, city)
        still = ((np.abs(np.asarray(r.trace.v, dtype=float)) < speed_mps) & (p >= 0.0) & (p < big_l)
                 & (t >= t_start_s - 1e-9))
        if any(t[b] - t[a] > min_s for a, b in _runs(still)):
            count += 1
    return count


def bound_violations(results: list[VehicleResult], city: CityMap, params: dict, tol: float = BOUND_TOL) -> int:
    """Episodes of commanded ref_v / ref_u outside the bounds while in the control zone, over all cars."""
    return len(bound_violation_events(results, city, params, tol))


def bound_violation_events(results: list[VehicleResult], city: CityMap, params: dict,
                           tol: float = BOUND_TOL) -> list[dict]:
    """Every bound violation episode (module docstring): car, began/ended, the bound, the furthest value."""
    big_l = city.merging_zones[0].control_length_m
    lo = {"v": params["v_min"], "u": params["u_min"]}
    hi = {"v": params["v_max"], "u": params["u_max"]}
    t_start = float(params.get("settle_s", 0.0))
    events = []
    for r in results:
        tr = r.trace
        if not tr.ref_t:
            continue
        rt = np.asarray(tr.ref_t, dtype=float)
        # the car's place at each reference sample: the last ground-truth sample at or before it
        # (no interpolation: p jumps back by a loop length at each lap)
        idx = np.clip(np.searchsorted(np.asarray(tr.t, dtype=float), rt + 1e-9, side="right") - 1, 0, len(tr.t) - 1)
        p_at = _lap_p(r, city)[idx]
        series = {"v": np.asarray(tr.ref_v, dtype=float), "u": np.asarray(tr.ref_u, dtype=float)}
        below = {k: x < lo[k] - tol for k, x in series.items()}
        above = {k: x > hi[k] + tol for k, x in series.items()}
        where = (p_at >= 0.0) & (p_at < big_l) & (rt >= t_start - 1e-9)
        bad = (below["v"] | above["v"] | below["u"] | above["u"]) & where
        for a, b in _runs(bad):
            # the bound broken furthest in the episode (relative to its range)
            worst = None
            for k in ("v", "u"):
                sides = ((f"{k}_min", below[k], lo[k] - series[k]), (f"{k}_max", above[k], series[k] - hi[k]))
                for name, mask, past in sides:
                    m = mask[a:b + 1] & where[a:b + 1]
                    if m.any():
                        depth = float(np.max(past[a:b + 1][m]))
                        scale = hi[k] - lo[k]
                        if worst is None or depth / scale > worst[2]:
                            extreme = series[k][a:b + 1][m]
                            value = float(extreme.min() if name.endswith("min") else extreme.max())
                            worst = (name, value, depth / scale)
            assert worst is not None
            events.append({"car": tr.car_id, "t_s": round(float(rt[a]), 3), "until_s": round(float(rt[b]), 3),
                           "bound": worst[0], "value": round(worst[1], 4)})
    events.sort(key=lambda e: (e["t_s"], e["car"]))
    return events


def zone_throughput(results: list[VehicleResult]) -> float | None:
    """Cars out of the merging zone per second, from the first entry to the last exit (first pass)."""
    tfs = [r.tf for r in results if r.tf is not None]
    tms = [r.tm for r in results if r.tm is not None]
    if len(tfs) < 2 or not tms or max(tfs) <= min(tms):
        return None
    return len(tfs) / (max(tfs) - min(tms))


def optimum_errors(vr: VehicleResult, city: CityMap, v_srz_mps: float) -> tuple[float | None, float | None]:
    """Largest |ref_p - P(t)| and |ref_v - V(t)| over [t0, planned_tm] against eq. (decentral)'s
    closed form from (t0, ref_v(t0)) to (planned_tm, v_srz) over D = L; (None, None) without a plan."""
    check = optimum_check(vr, city, v_srz_mps, None)
    return (None, None) if check is None else (check["err_p"], check["err_v"])


def optimum_check(vr: VehicleResult, city: CityMap, v_srz_mps: float, params: dict | None) -> dict | None:
    """The closed-form comparison of :func:`optimum_errors`, and where and why the reference left it
    (``params``: the bounds, for the note; None: no note). None without a planned_tm."""
    tr = vr.trace
    if vr.t0 is None or not tr.planned_tm or tr.planned_tm <= vr.t0 or len(tr.ref_t) < 2:
        return None
    rt = np.asarray(tr.ref_t, dtype=float)
    rv = np.asarray(tr.ref_v, dtype=float)
    m = _window(rt, vr.t0, tr.planned_tm)
    if not m.any():
        return None
    big_l = city.merging_zones[0].control_length_m
    prof = unconstrained_profile(big_l, float(np.interp(vr.t0, rt, rv)), v_srz_mps, tr.planned_tm - vr.t0)
    tau = rt[m] - vr.t0
    dp = np.abs(np.asarray(tr.ref_p, dtype=float)[m] - prof.p(tau))
    dv = np.abs(rv[m] - prof.v(tau))
    out: dict = {"err_p": float(np.max(dp)), "err_v": float(np.max(dv)), "left_at": None, "note": None}
    off = np.flatnonzero((dp > OPTIMUM_TOL_P_M) | (dv > OPTIMUM_TOL_V_MPS))
    if len(off) and params is not None:
        k = int(np.flatnonzero(m)[off[0]])
        u, v = float(tr.ref_u[k]), float(tr.ref_v[k])
        if u <= params["u_min"] + BOUND_TOL:
            why = "the commanded u was u_min (a monitor braked)"
        elif v <= params["v_min"] + BOUND_TOL:
            why = "the speed was at v_min (the v_min constraint was active)"
        else:
            why = "a new plan (re-timed: a bound, a brake or the predecessor moved t_m)"
        out["left_at"] = float(rt[k])
        out["note"] = f"left the closed form at t = {rt[k]:.2f} s: {why}"
    return out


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
                 city: CityMap, realtime_factor: float, wall_s: float, body_length_m: float | None = None,
                 body_width_m: float | None = None, near_miss_m: float = NEAR_MISS_M,
                 extra: dict | None = None) -> dict:
    """The run's ``report.json`` (fields in the module docstring); footprints default to the vehicle model.

    ``params`` must hold v_min, v_max, u_min, u_max and v_srz (``Scenario.report_params``)."""
    if body_length_m is None or body_width_m is None:
        model = load_vehicle_model()
        body_length_m = model.body_length_m if body_length_m is None else body_length_m
        body_width_m = model.body_width_m if body_width_m is None else body_width_m
    lengths = {len(tr.t) for tr in traces}
    if len(lengths) > 1:
        raise ValueError(f"traces of different lengths {sorted(lengths)}: the report needs lockstep samples")
    results = [analyse_vehicle(tr, city) for tr in traces]
    violations = bound_violation_events(results, city, params)
    zone = city.merging_zones[0]
    t0s = [r.t0 for r in results if r.t0 is not None]
    tfs = [r.tf for r in results if r.tf is not None]
    all_merged = len(tfs) == len(results)
    completion = (max(tfs) - min(t0s)) if (t0s and all_merged) else None
    vehicles = []
    for r in results:
        reference, measured = series(r, city)
        check = optimum_check(r, city, params["v_srz"], params)
        err_p, err_v = (None, None) if check is None else (check["err_p"], check["err_v"])
        vehicles.append({
            "id": r.trace.car_id, "road": r.trace.road, "queue_index": r.trace.queue_index,
            "t0": _round(r.t0), "v0": _round(r.v0), "tm": _round(r.tm), "tf": _round(r.tf),
            "planned_tm": _round(r.trace.planned_tm), "feasible": r.trace.feasible,
            "tracking_rms_m": _round(tracking_rms(r, city), 7),
            "optimum_max_err_p_m": _round(err_p, 7), "optimum_max_err_v_mps": _round(err_v, 7),
            "optimum_closed_form": (None if check is None
                                    else check["err_p"] <= OPTIMUM_TOL_P_M and check["err_v"] <= OPTIMUM_TOL_V_MPS),
            "optimum_left_at_s": None if check is None else _round(check["left_at"]),
            "optimum_note": None if check is None else check["note"],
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
        **pairwise_metrics(results, city, body_length_m, body_width_m, near_miss_m),
        "stalls": stalls(results, city, t_start_s=float(params.get("settle_s", 0.0))),
        "bound_violations": len(violations),
        "bound_violation_events": violations[:MAX_EVENTS],
        "zone_throughput_cps": _round(zone_throughput(results)),
        "zone_throughput_bound_cps": _round(params["v_srz"] / zone.length_m),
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
