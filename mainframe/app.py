"""The mainframe process: router + pose pipeline + coordinator + safety monitor + fleet view.

Threads: Zenoh callbacks and pose-source readers only decode and enqueue; one loop thread owns
all state (gates, coordinator, safety, fleet) and does all publishing, so nothing is shared and
no callback ever blocks or calls Zenoh.

Clock: ``clock = "wall"`` processes poses as they come and republishes queues at
``queue_rate_hz``; ``clock = "sim"`` follows the lockstep of ``protocol.zenoh_v1``: the mocap
poses of step k arrive before SimClock(k) (same publisher session, in order), so on SimClock(k)
the loop processes what it has, runs coordinator and safety at t_k, publishes poses and
queues, then SimReady("mainframe", k, t_k).
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from mainframe.config import MainframeConfig
from mainframe.coordinator import Coordinator
from mainframe.fleet import FleetTracker
from mainframe.poses import MocapFrame, MocapPoseMapper, MocapStream, PoseGates
from mainframe.recorder import Pacer, iter_recorded_poses
from mainframe.router import open_router
from mainframe.safety import SafetyMonitor
from protocol.citymap import CityMap, load_map
from protocol.zenoh_v1 import (
    KEY_ALL_INFO,
    KEY_ALL_LIVELINESS,
    KEY_ALL_SIM_MOCAP,
    KEY_ALL_TELEMETRY,
    KEY_FLEET_STATUS,
    KEY_SAFETY_EVENTS,
    KEY_SIM_CLOCK_MAINFRAME,
    CarTelemetry,
    DecodeStats,
    InfoSet,
    PayloadError,
    Pose,
    QueueSnapshot,
    SimClock,
    SimReady,
    car_id_from_key,
    encode,
    key_pose,
    key_queue,
    key_sim_ready,
    ordered,
)

log = logging.getLogger(__name__)

PARTICIPANT = "mainframe"
KEY_ALL_SIM = "udssc/v1/sim/**"
_SIM_MOCAP_PREFIX = KEY_ALL_SIM_MOCAP.removesuffix("*")


class Mainframe:
    """One running mainframe. ``start()`` opens the router (unless a session is given) and the
    loop thread; ``stop()`` ends both. Tests run it in-process on a free loopback port."""

    def __init__(self, config: MainframeConfig, *, session: Any = None, city: CityMap | None = None,
                 mocap_connect: Callable[[str, dict[str, str]], Any] | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.config = config
        self.city = city or load_map(config.map)
        self.coordinator = Coordinator(self.city, config.coordinator)
        self.safety = SafetyMonitor(config.safety)
        self.fleet = FleetTracker()
        self.gates = PoseGates(config.poses)
        self.decode_stats = DecodeStats()
        self.counters: Counter[str] = Counter()
        self._session = session
        self._owns_session = session is None
        self._mocap_connect = mocap_connect
        self._wall = clock
        self._q: queue.SimpleQueue[tuple] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._subs: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._mocap: MocapStream | None = None
        self._mapper = MocapPoseMapper(config.poses.mocap, self.gates) if config.poses.source == "mocap" else None
        self._pending_poses: list[Pose] = []  # lockstep: inputs of the current step
        self._changed: set[str] = set()
        self._latest: dict[str, Pose] = {}
        self._t_sim = 0.0
        self._next_queue = 0.0
        self._next_fleet = 0.0
        self.step_count = 0

    # ------------------------------------------------------------------ lifecycle

    @property
    def session(self) -> Any:
        return self._session

    def now(self) -> float:
        """Mainframe time: simulated time in lockstep mode, the injected wall clock otherwise."""
        return self._t_sim if self.config.clock == "sim" else self._wall()

    def start(self) -> Mainframe:
        if self._session is None:
            self._session = open_router(self.config.router)
        s = self._session
        # ordered(): every callback on the session's receive thread, in arrival order (zenoh_v1.ordered)
        self._subs.append(s.declare_subscriber(KEY_ALL_INFO, ordered(self._on_info)))
        self._subs.append(s.declare_subscriber(KEY_ALL_TELEMETRY, ordered(self._on_telemetry)))
        self._subs.append(s.liveliness().declare_subscriber(KEY_ALL_LIVELINESS, self._on_liveliness, history=True))
        if self.config.poses.source == "sim" or self.config.clock == "sim":
            # one subscriber for mocap poses and the clock, and ordered(): zenoh-python runs default
            # callbacks of different subscribers on different threads (measured: all 40 poses were
            # delivered before the first of 20 interleaved clocks)
            self._subs.append(s.declare_subscriber(KEY_ALL_SIM, ordered(self._on_sim)))
        if self.config.poses.source == "mocap":
            self._mocap = MocapStream(self.config.poses.mocap, lambda f: self._q.put(("frame", f)),
                                      connect=self._mocap_connect, clock=self._wall)
            try:
                self._mocap.start()
            except Exception:
                self.stop()
                raise
        elif self.config.poses.source == "replay":
            self._spawn(self._replay_source, "mainframe-replay")
        self._spawn(self._loop, "mainframe")
        log.info("mainframe up: listen=%s map=%s poses=%s clock=%s", list(self.config.router.listen),
                 self.city.name, self.config.poses.source, self.config.clock)
        return self

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        self._threads.append(t)
        t.start()

    def stop(self) -> None:
        self._stop.set()
        self._q.put(("wake",))
        if self._mocap is not None:
            self._mocap.close()
        for t in self._threads:
            t.join(5.0)
        for sub in self._subs:
            with contextlib.suppress(Exception):  # the session may already be closed
                sub.undeclare()
        self._subs.clear()
        for pub in self._pubs.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._pubs.clear()
        if self._owns_session and self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> Mainframe:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until stop() (signal handlers call it); True if stopped."""
        return self._stop.wait(timeout)

    # ------------------------------------------------------------------ callbacks (decode + enqueue only)

    def _key_car(self, key: Any) -> str | None:
        try:
            return car_id_from_key(str(key))
        except PayloadError:
            self.decode_stats.rejected["key"] += 1
            return None

    def _on_sim(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if key == KEY_SIM_CLOCK_MAINFRAME:
            if self.config.clock == "sim":
                self._on_clock(sample)
        elif key.startswith(_SIM_MOCAP_PREFIX) and self.config.poses.source == "sim":
            self._on_sim_pose(sample)

    def _on_sim_pose(self, sample: Any) -> None:
        pose = self.decode_stats.decode(Pose, sample.payload.to_bytes())
        if pose is None:
            return
        if self._key_car(sample.key_expr) != pose.car_id:
            self.decode_stats.rejected["key"] += 1
            return
        self._q.put(("pose", pose))

    def _on_clock(self, sample: Any) -> None:
        clk = self.decode_stats.decode(SimClock, sample.payload.to_bytes())
        if clk is not None:
            self._q.put(("clock", clk))

    def _on_info(self, sample: Any) -> None:
        info = self.decode_stats.decode(InfoSet, sample.payload.to_bytes())
        if info is not None and self._key_car(sample.key_expr) == info.car_id:
            self._q.put(("info", info))

    def _on_telemetry(self, sample: Any) -> None:
        tel = self.decode_stats.decode(CarTelemetry, sample.payload.to_bytes())
        if tel is not None and self._key_car(sample.key_expr) == tel.car_id:
            self._q.put(("telemetry", tel))

    def _on_liveliness(self, sample: Any) -> None:
        import zenoh

        car = self._key_car(sample.key_expr)
        if car is not None:
            self._q.put(("alive", car, sample.kind == zenoh.SampleKind.PUT))

    # ------------------------------------------------------------------ pose sources on threads

    def _replay_source(self) -> None:
        cfg = self.config.poses.replay
        pacer = Pacer(cfg.speed, self._stop)
        first: float | None = None
        start = 0.0
        for log_ns, pose in iter_recorded_poses(cfg.path, self.decode_stats):
            if not pacer.wait_until(log_ns):
                return
            if first is None:
                first, start = pose.t_capture_s, self._wall()
            t = start + (pose.t_capture_s - first) / cfg.speed
            self._q.put(("pose", Pose(pose.car_id, t, pose.x_m, pose.y_m, pose.yaw_rad, pose.valid, pose.flags)))
        log.info("replay source: end of %s", cfg.path)

    # ------------------------------------------------------------------ the loop

    def _loop(self) -> None:
        try:
            self._run()
        except Exception:
            log.exception("mainframe loop crashed")
            self._stop.set()
            raise

    def _run(self) -> None:
        period = 1.0 / self.config.coordinator.queue_rate_hz
        wall = self.config.clock == "wall"
        while not self._stop.is_set():
            timeout = max(self._next_queue - self.now(), 0.0) if wall else 0.2
            try:
                batch = [self._q.get(timeout=min(timeout, period))]
            except queue.Empty:
                batch = []
            while True:
                try:
                    batch.append(self._q.get_nowait())
                except queue.Empty:
                    break
            for ev in batch:
                self._handle(ev)
            if wall:
                now = self.now()
                self._process_poses(now)
                self._step(now)
                self._periodic(now)

    def _handle(self, ev: tuple) -> None:
        kind = ev[0]
        if kind == "pose":
            self.counters["poses_in"] += 1
            self._pending_poses.append(self.gates.from_input(ev[1]))
        elif kind == "frame":
            frame: MocapFrame = ev[1]
            self.counters["frames_in"] += 1
            assert self._mapper is not None
            self._pending_poses.extend(self._mapper.poses(frame))
        elif kind == "clock":
            self._lockstep(ev[1])
        elif kind == "info":
            info: InfoSet = ev[1]
            self.coordinator.set_info_road(info.car_id, info.road)
        elif kind == "telemetry":
            self.fleet.on_telemetry(ev[1], self.now())
        elif kind == "alive":
            _, car, alive = ev
            self.counters["liveliness_" + ("up" if alive else "down")] += 1
            self.fleet.on_liveliness(car, alive, self.now())
            self._changed.update(self.coordinator.set_alive(car, alive))
            if not alive:
                log.info("car %s lost liveliness", car)

    def _lockstep(self, clk: SimClock) -> None:
        self._t_sim = clk.t_s
        self._process_poses(clk.t_s)
        self._step(clk.t_s)
        self._periodic(clk.t_s)
        self._put(key_sim_ready(PARTICIPANT), SimReady(PARTICIPANT, clk.step, clk.t_s))
        self.counters["sim_steps"] += 1

    def _process_poses(self, now: float) -> None:
        poses, self._pending_poses = self._pending_poses, []
        for pose in poses:
            out = Pose(pose.car_id, pose.t_capture_s, pose.x_m, pose.y_m, pose.yaw_rad, pose.valid, pose.flags,
                       max(now, 0.0))
            self._put(key_pose(pose.car_id), out)
            self.counters["poses_out"] += 1
            if pose.valid:
                self._latest[pose.car_id] = pose
                self.coordinator.update_pose(pose.car_id, pose.x_m, pose.y_m, pose.yaw_rad)
            else:
                self.counters["poses_flagged"] += 1

    def _step(self, now: float) -> None:
        self._changed.update(self.coordinator.step(now))
        self.step_count += 1
        fresh = {c: (p.x_m, p.y_m) for c, p in self._latest.items()
                 if not self.gates.gate(c).stale(now)}
        for ev in self.safety.step(now, fresh):
            self._put(KEY_SAFETY_EVENTS, ev)
        if self._changed:
            for snap in self.coordinator.snapshots(now, sorted(self._changed)):
                self._publish_queue(snap)
            self._changed.clear()

    def _periodic(self, now: float) -> None:
        if now >= self._next_queue:
            period = 1.0 / self.config.coordinator.queue_rate_hz
            self._next_queue = max(self._next_queue + period, now) if self._next_queue else now + period
            for snap in self.coordinator.snapshots(now):
                self._publish_queue(snap)
            for pose in self.gates.stale(now):
                self._put(key_pose(pose.car_id), pose)
                self.counters["poses_flagged"] += 1
        if now >= self._next_fleet:
            period = 1.0 / self.config.fleet.status_rate_hz
            self._next_fleet = max(self._next_fleet + period, now) if self._next_fleet else now + period
            self._put(KEY_FLEET_STATUS, self.fleet.status(max(now, 0.0)))

    def _publish_queue(self, snap: QueueSnapshot) -> None:
        self._put(key_queue(snap.zone_id), snap)
        self.counters["queue_snapshots"] += 1

    def _put(self, key: str, payload: Any) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self._session.declare_publisher(key)
        pub.put(encode(payload))
