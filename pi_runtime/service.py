"""The car's fixed-rate loop: inputs -> estimator -> safety -> merging -> virtual robot -> tracking -> wheels.

:meth:`Service.tick` is one step at an injected time and is what tests call. Inputs arrive on
Zenoh callbacks (decoded with :class:`DecodeStats`, never blocking) into small buffers; outputs
go through a ``publish(key, bytes)`` function. Two clock modes:

* ``wall``: :meth:`Service.run_wall` ticks at ``rate_hz`` on ``time.time()`` (the motion-capture
  timestamps share that time base: chrony/NTP-synced Unix time).
* ``sim``: :meth:`Service.run_sim` does nothing on its own; per SimClock it waits for firmware
  telemetry with fw_time_ms >= round(t_s * 1000) - one telemetry period (the frame stamped t_s
  is still on the simulated UART at t_s), ticks at t_s, writes its serial command, publishes,
  and answers SimReady (with the serial bytes written so far).

Safety: a stale pose, a lost firmware link or a stop/estop command brakes the virtual robot at
u_min, then sends Stop; the reason is in CarTelemetry.stop_reason; only a ``start`` command
with a fresh pose and link resumes.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pi_runtime.config import CarConfig
from pi_runtime.estimator import Estimate, PoseEstimator
from pi_runtime.lane import Lane, LaneFieldParams, VirtualRobot, lane_follow
from pi_runtime.link import FirmwareLink, LinkError
from pi_runtime.merging import Bounds, IdmParams, MergeController, MergeParams, zone_pos
from pi_runtime.sdnotify import notify, watchdog_period_s
from pi_runtime.tracking import Pose2D, TrackingGains, track, wheel_command_mmps
from protocol import zenoh_v1 as z
from protocol.citymap import CityMap, load_map
from protocol.serial_messages import SetWheelSpeeds, Stop

log = logging.getLogger("udssc.car")


def _sw_version() -> str:
    try:
        from importlib.metadata import version

        return version("udssc")
    except Exception:  # not installed (running from a checkout)
        return "0+unknown"


SW_VERSION = _sw_version()

Publish = Callable[[str, bytes], None]


@dataclass(frozen=True)
class TickResult:
    state: str
    wheels_mmps: tuple[int, int] | None  # the command written this tick (None: nothing written)
    compute_s: float  # estimator + merging + tracking time of this tick
    tracking_error_m: float


class Service:
    """One car. Construct with a config, a link (or None) and a publish function; feed inputs; tick."""

    def __init__(self, cfg: CarConfig, link: FirmwareLink | None, *, publish: Publish | None = None,
                 cmap: CityMap | None = None, clock: Callable[[], float] = time.time) -> None:
        self.cfg = cfg
        self.link = link
        self.clock = clock
        self._publish = publish or (lambda _k, _b: None)
        self.cmap = cmap or load_map(cfg.map.name)
        self.road = self.cmap.road(cfg.map.road)
        self.lane = Lane(self.road, cfg.map.lane)
        self.estimator = PoseEstimator(cfg.estimator)
        self.vr = VirtualRobot(self.lane, cfg.map.start_station_m, 0.0)
        lim = cfg.limits
        self.bounds = Bounds(lim.u_min_mps2, lim.u_max_mps2, lim.v_min_mps, lim.v_max_mps)
        i = cfg.idm
        self.merge = MergeController(cfg.id, self.cmap, cfg.map.road, cfg.map.lane, MergeParams(
            v_srz_mps=lim.v_srz_mps, v_cruise_mps=lim.v_cruise_mps, delta_m=lim.delta_m, bounds=self.bounds,
            idm=IdmParams(i.a_max_mps2, i.b_mps2, i.headway_s, i.s0_m), car_length_m=cfg.vehicle.length_m,
            controller=cfg.service.controller, gap_margin_s=i.gap_margin_s,
            separation_margin_s=lim.separation_margin_s))
        t = cfg.tracking
        self.gains = TrackingGains(t.zeta, t.a_radps, t.v_floor_mps)
        self.field = LaneFieldParams(t.lane_gain_1pm)
        self.state = "idle"
        self.stop_reason = "waiting for a start command"
        self.counters: Counter[str] = Counter()
        self.stats = {name: z.DecodeStats() for name in ("pose", "queue", "info", "fleet", "clock")}
        self._poses: deque[z.Pose] = deque(maxlen=64)
        self._fleet: deque[z.FleetCommand] = deque(maxlen=16)
        self.queues: dict[str, z.QueueSnapshot] = {}
        self.infos: dict[str, z.InfoSet] = {}
        self._older_infos: dict[str, z.InfoSet | None] = {}
        self._infos_lock = threading.Lock()
        self.sim_clocks: queue.Queue[z.SimClock] = queue.Queue()
        self._last_t: float | None = None
        self._last_info_t = -math.inf
        self._last_info_region = ""
        self._last_tel_t = -math.inf
        self._last_ping_t = -math.inf
        self._sim_link_fresh = True
        self._u_ref = 0.0
        self.compute_times_s: deque[float] = deque(maxlen=5000)
        self.last_estimate: Estimate | None = None
        if cfg.service.autostart:
            self._fleet.append(z.FleetCommand("start", 0.0, "autostart"))

    # ------------------------------------------------------------------ inputs (Zenoh callbacks: never block)

    def on_pose(self, payload: Any) -> None:
        pose = self.stats["pose"].decode(z.Pose, payload)
        if pose is None:
            return
        if pose.car_id != self.cfg.id:
            self.stats["pose"].rejected["wrong_car"] += 1
            return
        self._poses.append(pose)

    def on_queue(self, payload: Any) -> None:
        q = self.stats["queue"].decode(z.QueueSnapshot, payload)
        if q is None:
            return
        old = self.queues.get(q.zone_id)
        if old is not None and q.seq < old.seq and q.t_s <= old.t_s:
            self.counters["queue_out_of_order"] += 1
            return
        self.queues[q.zone_id] = q

    def on_info(self, payload: Any) -> None:
        info = self.stats["info"].decode(z.InfoSet, payload)
        if info is None or info.car_id == self.cfg.id:
            return
        with self._infos_lock:
            # keep the newest two: a tick at t uses the newest one published before t (see _fresh_infos)
            prev = self.infos.get(info.car_id)
            self._older_infos[info.car_id] = prev if prev is not None and prev.t_s < info.t_s else None
            self.infos[info.car_id] = info

    def on_fleet(self, payload: Any) -> None:
        cmd = self.stats["fleet"].decode(z.FleetCommand, payload)
        if cmd is not None:
            self._fleet.append(cmd)

    def on_sim_clock(self, payload: Any) -> None:
        clk = self.stats["clock"].decode(z.SimClock, payload)
        if clk is not None:
            self.sim_clocks.put(clk)

    # ------------------------------------------------------------------ the tick

    def tick(self, now_s: float) -> TickResult:
        """One control step at time ``now_s`` (wall or simulated)."""
        t_start = time.perf_counter()
        dt = 0.0 if self._last_t is None else min(max(now_s - self._last_t, 0.0), 0.1)
        self._last_t = now_s
        self.counters["ticks"] += 1
        while self._poses:
            p = self._poses.popleft()
            if not p.valid:
                self.counters["pose_invalid"] += 1
                continue
            self.counters[f"pose_{self.estimator.add_pose(p.t_capture_s, p.x_m, p.y_m, p.yaw_rad, now_s)}"] += 1
        tel = self.link.telemetry if self.link is not None else None
        if tel is not None:
            v, w = _odometry(tel.speed_left_mmps, tel.speed_right_mmps, self.cfg.vehicle.track_m)
            self.estimator.add_odometry(now_s, v, w)
        est = self.estimator.estimate(now_s)
        self.last_estimate = est
        pose_fresh = est.initialized and not est.stale
        link_ok = self.link_ok()
        if self.link is not None and self.link.state == "incompatible" and self.state != "fault":
            self._fault(self.link.incompatible_message)
        self._handle_fleet(pose_fresh, link_ok)

        if self.state in ("running", "stopping") and not link_ok:
            self._enter_stopped("firmware link lost")
        elif self.state == "running" and not pose_fresh:
            self._begin_stop("pose stale" if est.initialized else "no pose")

        wheels: tuple[int, int] | None = None
        send_stop = False
        s_est = self._station_of(est)
        if self.state == "running":
            pos = zone_pos(self.cmap, self.cfg.map.road, self.vr.s_m)
            pos_est = zone_pos(self.cmap, self.cfg.map.road, s_est)
            p_est = _p(pos_est)
            with self._infos_lock:
                infos = self._fresh_infos(now_s)
            zone_queue = self.queues.get(pos.zone.id) if pos else None
            lc = self.merge.step(now_s, pos, self.vr.v_mps, p_est, est.v_mps, zone_queue, infos)
            if lc.p_m is not None and pos is not None:
                self.vr.set_state(max(lc.p_m - pos.p_m, 0.0), max(lc.v_mps or 0.0, 0.0))
            else:
                self.vr.step(dt, lc.u_mps2, 0.0, max(self.bounds.v_max_mps, self.cfg.limits.v_srz_mps))
            self._u_ref = lc.u_mps2
            wheels = self._track(est)
        elif self.state == "stopping":
            self._u_ref = self.bounds.u_min_mps2
            self.vr.step(dt, self.bounds.u_min_mps2, 0.0)
            wheels = self._track(est)
            if self.vr.v_mps <= 0.0:
                send_stop = True
                self._enter_stopped(self.stop_reason, send=False)
                wheels = None
        else:
            # not driving: keep the virtual robot on the car so a start begins where the car is
            self._u_ref = 0.0
            if est.initialized:
                self.vr.s_m, self.vr.v_mps = s_est, 0.0
        ref = self.vr.reference()
        err = math.hypot(ref.x_m - est.x_m, ref.y_m - est.y_m) if est.initialized else 0.0
        compute_s = time.perf_counter() - t_start
        self.compute_times_s.append(compute_s)

        # outputs
        if self.link is not None and self.link.connected:
            try:
                if wheels is not None:
                    self.link.send(SetWheelSpeeds(*wheels))
                elif send_stop:
                    self.link.send(Stop())
                if now_s - self._last_ping_t >= self.cfg.service.ping_period_s:
                    self._last_ping_t = now_s
                    self.link.send_ping()
            except LinkError:
                self.counters["tx_failed"] += 1
        self._publish_outputs(now_s, est, err, pose_fresh, link_ok, s_est)
        return TickResult(self.state, wheels, compute_s, err)

    # ------------------------------------------------------------------ pieces of the tick

    def link_ok(self) -> bool:
        if self.link is None or not self.link.connected:
            return False
        if self.cfg.service.clock == "sim":
            return self._sim_link_fresh
        return self.link.telemetry_age_s() <= self.cfg.serial.link_timeout_s

    def _station_of(self, est: Estimate) -> float:
        if not est.initialized:
            return self.vr.s_m
        s, _, _ = self.lane.project(est.x_m, est.y_m, est.theta_rad, near_s_m=self.vr.s_m)
        return s

    def _fresh_infos(self, now_s: float) -> dict[str, z.InfoSet]:
        """The other cars' newest information sets published strictly before ``now_s``.

        In lockstep every car ticks at the same t_k in parallel: a faster car's Y(t_k) may or may
        not have arrived yet, so using it would make the run depend on process scheduling. Y(t_k-1)
        has always arrived (it was published before that car's SimReady of step k-1)."""
        for cid in [c for c, i in self.infos.items() if now_s - i.t_s > 1.0]:
            del self.infos[cid]
            self._older_infos.pop(cid, None)
        out = {}
        for cid, info in self.infos.items():
            if info.t_s < now_s - 1e-9:
                out[cid] = info
            elif (older := self._older_infos.get(cid)) is not None:
                out[cid] = older
        return out

    def _track(self, est: Estimate) -> tuple[int, int]:
        pose = Pose2D(est.x_m, est.y_m, est.theta_rad)
        ref = self.vr.reference()
        if math.hypot(ref.x_m - pose.x_m, ref.y_m - pose.y_m) > self.cfg.tracking.recover_distance_m:
            # far from the reference: steer back with the lane's potential field, re-seat the virtual robot
            self.counters["lane_recovery"] += 1
            self.vr.s_m = self._station_of(est)
            self.merge.state.plan = None
            v, w = lane_follow(pose, min(self.vr.v_mps, self.cfg.limits.v_cruise_mps), self.lane, self.field,
                               near_s_m=self.vr.s_m)
        else:
            v, w = track(pose, ref, self.gains)
        return wheel_command_mmps(v, w, self.cfg.vehicle.track_m, self.cfg.vehicle.max_wheel_speed_mps)

    def _handle_fleet(self, pose_fresh: bool, link_ok: bool) -> None:
        while self._fleet:
            cmd = self._fleet.popleft()
            self.counters[f"fleet_{cmd.cmd}"] += 1
            if cmd.cmd in ("stop", "estop"):
                if self.state in ("running", "stopping"):
                    self._begin_stop(f"{cmd.cmd}: {cmd.reason}" if cmd.reason else cmd.cmd)
                elif self.state in ("idle", "stopped"):
                    self.stop_reason = f"{cmd.cmd}: {cmd.reason}" if cmd.reason else cmd.cmd
            elif cmd.cmd == "start":
                if self.state == "fault":
                    self.counters["start_refused"] += 1
                elif self.state in ("idle", "stopped"):
                    if pose_fresh and link_ok:
                        self.state, self.stop_reason = "running", ""
                        self.vr.v_mps = 0.0
                        self.merge.state.plan = None
                        log.info("started")
                    else:
                        self.counters["start_refused"] += 1
                        checks = (("no fresh pose", pose_fresh), ("firmware link down", link_ok))
                        why = [w for w, ok in checks if not ok]
                        self.stop_reason = "start refused: " + ", ".join(why)

    def _begin_stop(self, reason: str) -> None:
        if self.state == "running":
            log.warning("stopping: %s", reason)
            self.state, self.stop_reason = "stopping", reason
            self.counters["stops"] += 1

    def _enter_stopped(self, reason: str, send: bool = True) -> None:
        if self.state != "stopped":
            log.warning("stopped: %s", reason)
        self.state, self.stop_reason = "stopped", reason
        self.vr.v_mps = 0.0
        if send and self.link is not None and self.link.connected:
            try:
                self.link.send(Stop())
            except LinkError:
                self.counters["tx_failed"] += 1

    def _fault(self, reason: str) -> None:
        log.error("fault: %s", reason)
        self.state, self.stop_reason = "fault", reason
        self.vr.v_mps = 0.0
        if self.link is not None and self.link.connected:
            with contextlib.suppress(LinkError):
                self.link.send(Stop())

    def _publish_outputs(self, now_s: float, est: Estimate, err_m: float, pose_fresh: bool, link_ok: bool,
                         s_est: float) -> None:
        cfg = self.cfg
        pos_est = zone_pos(self.cmap, cfg.map.road, s_est)
        pos_ref = zone_pos(self.cmap, cfg.map.road, self.vr.s_m)
        in_zone = pos_est is not None and pos_est.region in ("control", "merge")
        period = 0.0 if in_zone else 1.0 / cfg.service.info_outside_hz
        region = pos_est.region if pos_est else ""
        if now_s - self._last_info_t >= period - 1e-9 or region != self._last_info_region:
            # 50 Hz in the zone, 1 Hz outside, and at once on every region change (leaving the zone)
            self._last_info_t, self._last_info_region = now_s, region
            info = self.merge.info(now_s, pos_est, _p(pos_est), est.v_mps)
            p_ref = _p(pos_ref)
            info = _replace_info(info, p_ref_m=_clip(p_ref, 1e3), v_ref_mps=_clip(self.vr.v_mps, 2.0),
                                 u_ref_mps2=_clip(self._u_ref, 20.0), controller=cfg.service.controller)
            self._put(z.key_info(cfg.id), info)
        if now_s - self._last_tel_t >= 1.0 / cfg.service.telemetry_pub_hz - 1e-9:
            self._last_tel_t = now_s
            self._put(z.key_telemetry(cfg.id), self.telemetry(now_s, est, err_m, pose_fresh, link_ok))

    def telemetry(self, now_s: float, est: Estimate, err_m: float, pose_fresh: bool, link_ok: bool) -> z.CarTelemetry:
        tel = self.link.telemetry if self.link else None
        counters: dict[str, int] = {k: int(v) for k, v in self.counters.items()}
        counters.update({f"est_{k}": int(v) for k, v in self.estimator.counters.items()})
        counters.update({f"merge_{k}": int(v) for k, v in self.merge.state.counters.items()})
        for name, st in self.stats.items():
            counters[f"zenoh_{name}_ok"] = st.ok
            for kind, n in st.rejected.items():
                counters[f"zenoh_{name}_rejected_{kind}"] = int(n)
        if self.link is not None:
            counters.update(self.link.stats())
        if tel is not None:
            counters["fw_watchdog_trips"] = tel.watchdog_trips
        if self.compute_times_s:
            # compute time of one tick (estimator + merging + tracking) over the last 500 ticks
            recent = sorted(list(self.compute_times_s)[-500:])
            counters["tick_compute_us_p50"] = round(1e6 * recent[len(recent) // 2])
            counters["tick_compute_us_p99"] = round(1e6 * recent[min(len(recent) - 1, int(0.99 * len(recent)))])
        return z.CarTelemetry(
            car_id=self.cfg.id, t_s=max(now_s, 0.0), state=self.state,  # type: ignore[arg-type]
            stop_reason=self.stop_reason[:256], x_m=_clip(est.x_m, 100.0), y_m=_clip(est.y_m, 100.0),
            yaw_rad=_clip(est.theta_rad, 4.0), v_mps=_clip(est.v_mps, 2.0), pose_fresh=pose_fresh, link_ok=link_ok,
            battery_mv=tel.battery_mv if tel else 0, fw_version=self.link.fw_version if self.link else "",
            sw_version=SW_VERSION, tracking_error_m=min(err_m, 100.0), counters=counters)

    def _put(self, key: str, payload: Any) -> None:
        try:
            self._publish(key, z.encode(payload))
        except Exception as exc:  # a publishing failure must not stop the control loop
            self.counters["publish_failed"] += 1
            log.debug("publish %s failed: %s", key, exc)

    # ------------------------------------------------------------------ loops

    def run_wall(self, stop: threading.Event) -> None:
        """Tick at rate_hz on the injected clock until ``stop`` is set (pings the systemd watchdog)."""
        period = 1.0 / self.cfg.service.rate_hz
        wd = watchdog_period_s()
        last_wd = -math.inf
        next_t = time.monotonic()
        notify("READY=1\nSTATUS=running")
        while not stop.is_set():
            self.tick(self.clock())
            mono = time.monotonic()
            if wd is not None and mono - last_wd >= wd:
                notify("WATCHDOG=1")
                last_wd = mono
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:
                self.counters["overruns"] += 1
                next_t = time.monotonic()
            else:
                stop.wait(delay)

    def run_sim(self, stop: threading.Event, publish_ready: Callable[[z.SimReady], None]) -> None:
        """Lockstep: one tick per SimClock on KEY_SIM_CLOCK_CARS, answered by SimReady."""
        cfg = self.cfg
        wd = watchdog_period_s()
        last_wd = -math.inf
        last_step = -1
        joined_t = -math.inf
        notify("READY=1\nSTATUS=lockstep")
        while not stop.is_set():
            mono = time.monotonic()
            if wd is not None and mono - last_wd >= wd:
                notify("WATCHDOG=1")
                last_wd = mono
            if last_step < 0 and mono - joined_t > 0.5 and self._ready_to_join():
                publish_ready(z.SimReady(cfg.id, 0, 0.0, self._bytes_written()))  # step 0: "I have joined"
                joined_t = mono
            try:
                clk = self.sim_clocks.get(timeout=0.1)
            except queue.Empty:
                continue
            if not clk.running:
                log.info("simulation ended at step %d", clk.step)
                break
            if clk.step <= last_step:
                self.counters["sim_clock_duplicate"] += 1
                continue
            last_step = clk.step
            # The telemetry stamped t itself is still in the UART at t (a 48-byte frame takes ~2 ms at
            # 250 kbaud, and the firmware only advances inside the world's step), so the newest frame that
            # can have arrived is the one of the previous telemetry period: wait for that one.
            target_ms = round(clk.t_s * 1000) - math.ceil(1000 / cfg.serial.telemetry_hz)
            ok = True
            if self.link is not None and target_ms > 0:
                ok = self.link.wait_fw_time(target_ms, cfg.service.sim_timeout_s) is not None
            self._sim_link_fresh = ok
            if not ok and self.state != "fault":
                self._fault(f"firmware time did not reach {target_ms} ms within {cfg.service.sim_timeout_s} s")
            self.tick(clk.t_s)
            publish_ready(z.SimReady(cfg.id, clk.step, clk.t_s, self._bytes_written()))

    def _ready_to_join(self) -> bool:
        """Lockstep: join only once the port is open and request_hello is written. Opening a port
        flushes what it holds, so a port opened after the first step would lose the firmware's
        first frames and the car would wait for telemetry that never comes; and the request's bytes
        are then counted in the join, so the simulator delivers them before it steps the firmware."""
        if self.link is None:
            return True
        return self.link.state in ("handshake", "connected") and self.link.bytes_written > 0

    def _bytes_written(self) -> int:
        return self.link.bytes_written if self.link is not None else 0

    def shutdown(self, timeout_s: float = 0.3) -> bool:
        """Motors stopped before exit: Stop sent and acked (True) or timed out (False)."""
        acked = self.link.stop_motors(timeout_s) if self.link is not None and self.link.connected else False
        self.state = "stopped"
        self.stop_reason = "shutdown"
        log.info("shutdown: stop %s", "acked" if acked else "not acked (the firmware watchdog stops the motors)")
        return acked


# ---------------------------------------------------------------------- small helpers


def _odometry(left_mmps: int, right_mmps: int, track_m: float) -> tuple[float, float]:
    """Wheel surface speeds -> (v, omega) with the track width (REFERENCE §1 erratum)."""
    left, right = left_mmps / 1000.0, right_mmps / 1000.0
    return 0.5 * (left + right), (right - left) / track_m


def _p(pos: Any) -> float:
    """p (from the control-zone entry) of a ZonePos, 0 off every zone."""
    return 0.0 if pos is None else float(pos.p_m)


def _clip(v: float, lim: float) -> float:
    return max(-lim, min(lim, v)) if math.isfinite(v) else 0.0


def _replace_info(info: z.InfoSet, **kw: Any) -> z.InfoSet:
    from dataclasses import fields, replace

    names = {f.name for f in fields(z.InfoSet)}
    return replace(info, **{k: v for k, v in kw.items() if k in names})


class ZenohIO:
    """The car's Zenoh edge: one client session, subscribers feeding a Service, publishers, liveliness."""

    def __init__(self, cfg: CarConfig, session: Any) -> None:
        self.cfg = cfg
        self.session = session
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self.token: Any = None

    def publish(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key)
        pub.put(payload)

    def attach(self, svc: Service) -> None:
        cfg = self.cfg

        def sub(key: str, fn: Callable[[Any], None]) -> None:
            # ordered(): in arrival order across subscribers, so a SimClock never overtakes the pose,
            # queue and information sets published before it (protocol/zenoh_v1.py, lockstep)
            self._subs.append(self.session.declare_subscriber(key, z.ordered(lambda s: fn(s.payload.to_bytes()))))

        sub(z.key_pose(cfg.id), svc.on_pose)
        for zone in svc.cmap.merging_zones:
            if zone.entry_for(cfg.map.road) is not None:
                sub(z.key_queue(zone.id), svc.on_queue)
        sub(z.KEY_ALL_INFO, svc.on_info)
        sub(z.key_fleet_cmd(cfg.id), svc.on_fleet)
        sub(z.key_fleet_cmd(None), svc.on_fleet)
        if cfg.service.clock == "sim":
            sub(z.KEY_SIM_CLOCK_CARS, svc.on_sim_clock)
        self.token = self.session.liveliness().declare_token(z.key_liveliness(cfg.id))

    def publish_ready(self, ready: z.SimReady) -> None:
        self.publish(z.key_sim_ready(self.cfg.id), z.encode(ready))

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        if self.token is not None:
            with contextlib.suppress(Exception):
                self.token.undeclare()
        for p in self._pubs.values():
            with contextlib.suppress(Exception):
                p.undeclare()
