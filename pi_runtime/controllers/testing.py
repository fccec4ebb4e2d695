"""Unit-test a controller plugin without an engine: the situation a car would hand it, from a few numbers.

A plugin's ``decide(ctx, memo)`` needs a :class:`~pi_runtime.controllers.api.ZoneContext`, which only
a running car makes. This module makes one the way the car does: it places a car on a road of a map
(the bundled ``merge`` map by default), with the car's default parameters (those of a car config with
no keys set), and runs the car's own per-tick decision (:class:`pi_runtime.merging.MergeController`)
once with a plugin that only keeps what it is given. So the context's fields are the car's (the car
ahead and its distance, the queue, the time of the previous tick), and a situation in which the car
would not ask the plugin at all (a monitor brakes) is refused rather than faked.

* :func:`fake_context` -- the context of one decision of a car inside a zone.
* :func:`other_car` -- another car's information set, as that car would publish it.
* :func:`tick` -- one tick of the car with a plugin: what it drives after the sandbox, and its counters.
* :func:`default_params` -- the parameters every context gets unless it is given others.

Nothing here is used by a car: it is for tests (``docs/controllers.md``, "Test it without an engine").
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from functools import cache
from typing import Any, Literal

from pi_runtime.config import CarConfig
from pi_runtime.controllers.api import Decision, Pass, Share, ZoneContext, ZoneController
from pi_runtime.merging import Longitudinal, MergeController, MergeParams, MergeState, merge_params
from pi_runtime.path import Path
from protocol.citymap import CityMap, ZonePass, ZonePos, load_map
from protocol.zenoh_v1 import InfoSet, QueueSnapshot

DEFAULT_MAP = "merge"  # the seed's merging experiment: roads "main" and "secondary", zone "merge1"
TEST_CAR_ID = "me"  # the car the context is about, unless told otherwise
# what the queue of a context is unless given: every car of the situation that is in the zone,
# furthest in first (the coordinator's first-come order when they all drove at one speed)
AUTO: Literal["auto"] = "auto"


class NotAsked(ValueError):
    """The car would not ask its plugin in this situation (a monitor acts, or the car is not in a zone)."""


@cache
def _default_config() -> CarConfig:
    # a car config with no keys set: the one definition of every default (pi_runtime/config.py)
    return CarConfig(id=TEST_CAR_ID)


def default_params() -> MergeParams:
    """The merging parameters of a car whose config sets nothing (``[limits]``, ``[idm]``,
    ``[merging]``, ``[vehicle]`` defaults): what ``ctx.params`` is unless ``params=`` is given.
    Change one with ``dataclasses.replace(default_params(), delta_m=0.25)``."""
    return merge_params(_default_config())


def tick_s() -> float:
    """One tick of the car's loop, in seconds (``[service] rate_hz``: 50 Hz, 20 ms)."""
    return 1.0 / _default_config().service.rate_hz


@cache
def _map(name: str) -> CityMap:
    return load_map(name)


def _zone_pass(cmap: CityMap, road: str, lane: int, zone_id: str | None) -> tuple[Path, ZonePass]:
    """The car's route (the whole road ``road``, as a car on one of the map's loops drives it) and its
    pass through the zone ``zone_id`` (default: the road's first zone)."""
    route = cmap.road_route(road, lane)
    passes = cmap.zone_passes(route)
    chosen = [zp for zp in passes if zone_id is None or zp.zone.id == zone_id]
    if not chosen:
        raise ValueError(f"road {road!r} of map {cmap.name!r} passes no zone {zone_id!r} "
                         f"(it passes: {sorted({zp.zone.id for zp in passes})})")
    return Path(cmap, route), chosen[0]


def _place(cmap: CityMap, road: str, lane: int, zone_id: str | None, p_m: float) -> tuple[Path, ZonePos]:
    """Where a car ``p_m`` from the control-zone entry of its road's pass is, found as the car finds
    it (:meth:`pi_runtime.path.Path.zone_at`); refused if the car there deals with another pass."""
    if not math.isfinite(p_m):
        raise ValueError(f"p_m must be a finite number of metres, got {p_m}")
    path, zp = _zone_pass(cmap, road, lane, zone_id)
    pos = path.zone_at(path.route.normalize(zp.control_start_m + p_m))
    if pos is None or pos.zone_pass != zp or abs(pos.p_m - p_m) > 1e-9:
        found = "no zone" if pos is None else f"zone {pos.zone.id!r} at p = {pos.p_m:.3f} m"
        raise ValueError(f"a car at p = {p_m} m on road {road!r} deals with {found}, not the pass through "
                         f"zone {zp.zone.id!r} (p runs from 0 at its control-zone entry to L + S = "
                         f"{zp.zone.control_length_m + zp.length_m:.3f} m at its exit)")
    return path, ZonePos(pos.zone_pass, pos.region, p_m)  # (p exactly as asked, not as re-measured)


def other_car(car_id: str, *, road: str = "secondary", p_m: float = 0.5, v_mps: float | None = None,
              now_s: float = 10.0, t_m_s: float = 0.0, t_f_s: float = 0.0, feasible: bool = True,
              queue_i: int = 0, queue_j: int = 0, t0_s: float | None = None, t_s: float | None = None,
              lane: int = 0, zone_id: str | None = None, params: MergeParams | None = None,
              cmap: CityMap | None = None, controller: str = "") -> InfoSet:
    """The information set another car publishes, ``p_m`` from the control-zone entry of its road
    (negative: before it; its region is found on the map), at speed ``v_mps`` (default: road speed).

    It is made by that car's own code (:meth:`pi_runtime.merging.MergeController.info`), so it says
    what a car says: ``t_f_s`` 0 with a ``t_m_s`` is published as t_m + S/v_srz, and a ``t_m_s`` the
    car could not keep is published corrected. ``t_s`` (when it was published) defaults to one tick
    before ``now_s``, the age of the newest one a car has of another; ``t0_s`` (its control-zone entry)
    to when it entered at its speed if it is inside the zone, else 0."""
    prm = default_params() if params is None else params
    cmap = _map(DEFAULT_MAP) if cmap is None else cmap
    v = prm.v_cruise_mps if v_mps is None else v_mps
    t_s = now_s - tick_s() if t_s is None else t_s
    path, pos = _place(cmap, road, lane, zone_id, p_m)
    if t0_s is None:
        t0_s = t_s - p_m / v if pos.region in ("control", "merge") and v > 0 else 0.0
    car = MergeController(car_id, cmap, road, lane, prm, controller=ZoneController(), path=path)
    st = car.state
    st.zone_id, st.region, st.t0_s = pos.zone.id, pos.region, max(t0_s, 0.0)
    st.queue_i, st.queue_j, st.t_m_s, st.t_f_s, st.feasible = queue_i, queue_j, t_m_s, t_f_s, feasible
    d_m = path.route.normalize(pos.zone_pass.control_start_m + p_m)
    return car.info(t_s, pos, p_m, v, d_m, reference=(p_m, v, 0.0), controller=controller)


def _queue(zone_id: str, order: Iterable[tuple[str, str, float]], t_s: float) -> QueueSnapshot:
    """The coordinator's queue of these cars (car id, approach, entry time), in this order."""
    # the coordinator itself numbers them (i) and says whose predecessor is on the same approach (j)
    import random

    from mainframe.coordinator import MergeQueue

    q = MergeQueue(zone_id, random.Random(0))
    for car_id, road, t_entry_s in order:
        q.admit(max(t_entry_s, 0.0), [(car_id, road)])  # one at a time: the order given, no draw
    return q.snapshot(max(t_s, 0.0))


class _Keep(ZoneController):
    """A plugin that keeps the context it is asked with and asks nothing of the car."""

    def __init__(self) -> None:
        super().__init__()
        self.ctx: ZoneContext | None = None

    def decide(self, ctx: ZoneContext, memo: Any) -> Decision:
        self.ctx = ctx
        return Decision(0.0)


def _car_in_pass(controller: ZoneController, cmap: CityMap, ctx: ZoneContext, memo: Any) -> MergeController:
    """A car with ``controller`` in the middle of its pass as ``ctx`` describes it (entry, what it
    announces, its mode and memo), about to decide at ``ctx.now_s``."""
    path, _ = _zone_pass(cmap, ctx.road_id, ctx.lane, ctx.zone.id)
    car = MergeController(ctx.car_id, cmap, ctx.road_id, ctx.lane, ctx.params, controller=controller, path=path)
    st = car.state
    st.zone_id, st.region, st.in_pass, st.admitted = ctx.zone.id, ctx.pos.region, True, True
    st.t0_s, st.v0_mps, st.p0_m = ctx.entry.t0_s, ctx.entry.v0_mps, ctx.entry.p0_m
    sh = ctx.share
    st.queue_i, st.queue_j, st.t_m_s, st.t_f_s, st.feasible = sh.queue_i, sh.queue_j, sh.t_m_s, sh.t_f_s, sh.feasible
    st.mode = ctx.mode
    if memo is not None:
        st.memo = memo
    return car


def _step(car: MergeController, ctx: ZoneContext) -> Longitudinal:
    """The car's decision at ``ctx.now_s`` in the situation ``ctx`` (what the car's loop calls each tick)."""
    return car.step(ctx.now_s, ctx.pos, ctx.v_mps, ctx.p_est_m, ctx.v_est_mps, ctx.queue, dict(ctx.infos),
                    ref_t_s=ctx.ref_t_s)


def fake_context(*, road: str = "main", p_m: float = 0.5, v_mps: float | None = None, now_s: float = 10.0,
                 others: Sequence[InfoSet] = (), queue: Sequence[str] | QueueSnapshot | Literal["auto"] | None = AUTO,
                 share: Share | None = None, entry: Pass | None = None, mode: str | None = None,
                 p_est_m: float | None = None, v_est_mps: float | None = None, params: MergeParams | None = None,
                 cmap: CityMap | None = None, zone_id: str | None = None, car_id: str = TEST_CAR_ID,
                 lane: int = 0) -> ZoneContext:
    """The context a car ``p_m`` from the control-zone entry of ``road`` gives its plugin at ``now_s``.

    ``p_m`` in [0, L + S): the control zone ("control") or the merging zone ("merge") of the road's
    zone (``zone_id``, default its first; on the ``merge`` map L = 1.0 m, S = 0.4 m). ``v_mps``: the
    reference's speed (default: road speed). ``others``: the other cars (:func:`other_car`).
    ``queue``: the coordinator's queue as car ids in order (this car among them or not), a
    :class:`~protocol.zenoh_v1.QueueSnapshot`, None (none received yet), or ``"auto"``: every car of
    the situation inside this zone, furthest in first. ``share``: what the car announces now (default:
    nothing yet); ``entry``: this pass's entry (default: at p = 0, driving ``v_mps`` since); ``mode``:
    the last decision's mode (default: the car's initial one). ``p_est_m``/``v_est_mps``: the car's
    estimate (default: on its reference). ``params``: default :func:`default_params`.

    Raises :class:`NotAsked` when the car would not ask its plugin here: outside the two zones, or
    when its rear-end monitor brakes (a car ahead too close) or its lateral monitor holds it (a car of
    another road in the merging zone). A plugin is never asked in those situations, so they are not
    faked; a ``ValueError`` for a place or a queue that is not one."""
    prm = default_params() if params is None else params
    cmap = _map(DEFAULT_MAP) if cmap is None else cmap
    v = prm.v_cruise_mps if v_mps is None else v_mps
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"v_mps must be a finite speed >= 0, got {v}")
    _, pos = _place(cmap, road, lane, zone_id, p_m)
    if pos.region not in ("control", "merge"):
        raise NotAsked(f"at p = {p_m} m the car is in the {pos.region!r} region: decide is asked only in the "
                       f"control zone (0 <= p < L) and the merging zone (L <= p < L + S)")
    ref_t_s = now_s - tick_s()  # the reference's state holds at the previous tick
    if entry is None:  # entered at p = 0 at this speed; a car at rest: its pass begins here and now, as the
        entry = Pass(ref_t_s - p_m / v, v, 0.0) if v > 0 else Pass(now_s, 0.0, p_m)  # car's own for a start here
    infos = {o.car_id: o for o in others}
    if len(infos) != len(others) or car_id in infos:
        raise ValueError(f"the other cars need ids of their own, other than {car_id!r}: "
                         f"{[o.car_id for o in others]}")
    zone = pos.zone
    if isinstance(queue, str) and queue != AUTO:
        raise ValueError(f"queue must be car ids in order, a QueueSnapshot, None or {AUTO!r}, got {queue!r}")
    if queue == AUTO:
        inside = [(o.p_m, o.car_id, o.road, o.t0_s) for o in others
                  if o.zone_id == zone.id and o.region in ("control", "merge")]
        inside.append((p_m, car_id, pos.zone_pass.entry.id, entry.t0_s))
        queue = _queue(zone.id, [(c, r, t0) for _, c, r, t0 in sorted(inside, key=lambda x: (-x[0], x[1]))], ref_t_s)
    elif queue is not None and not isinstance(queue, QueueSnapshot):
        by_id = {o.car_id: o for o in others}
        unknown = [c for c in queue if c != car_id and c not in by_id]
        if unknown:
            raise ValueError(f"queue names cars that are not in the situation: {unknown}")
        queue = _queue(zone.id, [(c, pos.zone_pass.entry.id, entry.t0_s) if c == car_id
                                 else (c, by_id[c].road, by_id[c].t0_s) for c in queue], ref_t_s)
    first = MergeState()  # what a car announces and which mode it is in before its first decision
    seed = ZoneContext(car_id, pos.zone_pass.entry.id, lane, now_s, ref_t_s, pos, v,
                       p_m if p_est_m is None else p_est_m, v if v_est_mps is None else v_est_mps, entry, queue,
                       infos, None, first.share if share is None else share, first.mode if mode is None else mode,
                       prm, {})
    keep = _Keep()
    car = _car_in_pass(keep, cmap, seed, None)
    _step(car, seed)
    if keep.ctx is None:
        raise NotAsked(f"the car does not ask its plugin here: {car.state.mode} ({car.state.reason})")
    return keep.ctx


@dataclass(frozen=True)
class Tick:
    """What the car did with its plugin in one tick (:func:`tick`)."""

    u_mps2: float  # the acceleration the car drives (before its shield, which needs motion capture)
    p_m: float | None  # the exact reference it takes, if the plugin gave one (and the car took it)
    v_mps: float | None
    mode: str  # the car's mode: the plugin's, or "fallback", "rejected", "brake", "hold_lateral"
    reason: str  # why (a fault's reason starts with the plugin's name)
    share: Share  # what the car announces now, as the plugin said it (nothing, after a fault)
    counters: dict[str, int]  # the car's merge counters: plugin_errors, plugin_overruns, fallbacks, ...
    fell_back: bool  # the built-in fallback drives the rest of this pass


def tick(controller: ZoneController, ctx: ZoneContext | None = None, memo: Any = None, *,
         name: str | None = None, cmap: CityMap | None = None) -> Tick:
    """One tick of the car in the situation ``ctx`` (default :func:`fake_context`) with ``controller``
    as its plugin: the car's monitors, the plugin's ``decide`` through the sandbox (an exception, an
    overrun of the CPU budget or an invalid output hands the pass to the built-in fallback, counted
    and logged once on the ``udssc.plugin`` logger), the car's clamp and refusals. ``memo`` is the
    plugin's per-pass state (default: a fresh ``controller.Memo()``, as at a zone entry).

    The car ahead, the queue and the other cars are taken again from the situation, as the car does
    each tick (a ``ctx`` changed with ``dataclasses.replace`` keeps its changes to the fields the car
    keeps: position, speeds, entry, share, mode, queue, other cars, time). ``cmap``: the map ``ctx``
    was made on (default: ``merge``). ``name``: the plugin's name, as faults name it (default: its
    class's name). The shield is not in it: it needs motion capture."""
    ctx = fake_context() if ctx is None else ctx
    cmap = _map(DEFAULT_MAP) if cmap is None else cmap
    # the car's parameters name the plugin it runs, and carry its parameters
    prm = replace(ctx.params, controller=type(controller).__name__ if name is None else name,
                  controller_params=controller.params)
    car = _car_in_pass(controller, cmap, replace(ctx, params=prm), memo)
    out = _step(car, ctx)
    st = car.state
    return Tick(out.u_mps2, out.p_m, out.v_mps, st.mode, st.reason, st.share, dict(st.counters), car.in_fallback)

