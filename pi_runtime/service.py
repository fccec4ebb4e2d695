"""The car's I/O and fixed-rate loop around its :class:`pi_runtime.controller.CarController`.

The decision (estimator -> safety -> merging -> virtual robot -> tracking) is the controller's;
this module only feeds it and acts on its outputs, so the in-process simulation engine runs the
very same decision. :meth:`Service.tick` is one step at an injected time. Inputs go through the
``on_*`` handlers (decoded with :class:`DecodeStats`, never blocking) into small buffers: on the
wall clock :class:`ZenohIO` hands them the samples at the start of each tick (ring channels,
polled on the tick's thread), in lockstep Zenoh's callbacks do; outputs go through a
``publish(key, bytes)`` function. Two clock modes:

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
from dataclasses import dataclass, replace
from typing import Any, Protocol

from pi_runtime.config import CarConfig
from pi_runtime.controller import CarController, CarInputs, FirmwareStatus
from pi_runtime.estimator import Estimate
from pi_runtime.lane import VirtualRobot
from pi_runtime.link import LinkError
from pi_runtime.merging import MergeController
from pi_runtime.sdnotify import notify, watchdog_period_s
from protocol import zenoh_v1 as z
from protocol.citymap import CityMap
from protocol.serial_messages import Telemetry

log = logging.getLogger("udssc.car")


def _sw_version() -> str:
    try:
        from importlib.metadata import version

        return version("udssc")
    except Exception:  # not installed (running from a checkout)
        return "0+unknown"


SW_VERSION = _sw_version()

Publish = Callable[[str, bytes], None]


def build_id_of(fw_version: str) -> int | None:
    """The build id in a firmware version string ("0.1.0+23805b92", FirmwareLink.fw_version), or None."""
    head, plus, tail = fw_version.rpartition("+")
    if not plus or not head:
        return None
    try:
        return int(tail, 16)
    except ValueError:
        return None


@dataclass(frozen=True)
class TickResult:
    state: str
    wheels_mmps: tuple[int, int] | None  # the command written this tick (None: nothing)
    compute_s: float  # estimator + merging + tracking time of this tick
    tracking_error_m: float


class FirmwareLinkLike(Protocol):
    """What the service needs of its firmware link (:class:`pi_runtime.link.FirmwareLink`)."""

    state: str
    incompatible_message: str
    telemetry: Telemetry | None
    bytes_written: int

    @property
    def connected(self) -> bool: ...

    @property
    def fw_version(self) -> str: ...

    def telemetry_age_s(self) -> float: ...

    def reply_overdue_s(self) -> float: ...

    def send(self, msg: Any) -> int: ...

    def send_ping(self) -> int: ...

    def stop_motors(self, timeout_s: float = 0.2) -> bool: ...

    def stats(self) -> dict[str, int]: ...


class TickCpu:
    """The loop thread's CPU time in each part of the tick (``service.profile_cpu``), summed since the
    start: ``wait`` is the time between two ticks (the wake-up: the loop sleeps there), ``poll``
    taking the samples received since the last tick (and on the wall clock the firmware's frames),
    ``decode`` the information sets the controller wants, ``controller`` its tick (and the
    subscriptions it asks for), ``link`` the serial writes,
    ``publish`` the car's Y_i, ``telemetry`` its telemetry. A car's tick runs cold (bench:
    runtime_wakeups), so only the car's own loop can say what each part costs it; a profiler's
    samples are too few at 2 % of a core."""

    PARTS = ("wait", "poll", "decode", "controller", "link", "publish", "telemetry")

    def __init__(self, clock_ns: Callable[[], int] = time.thread_time_ns) -> None:
        self._clock_ns = clock_ns
        self._ns = dict.fromkeys(self.PARTS, 0)
        self.ticks = 0
        self._t = 0
        self._end: int | None = None

    def start(self) -> None:
        self._t = self._clock_ns()
        if self._end is not None:
            self._ns["wait"] += self._t - self._end

    def mark(self, part: str) -> None:
        """The time since the last mark (or the start) was spent in ``part``."""
        t = self._clock_ns()
        self._ns[part] += t - self._t
        self._t = t

    def end(self) -> None:
        self.ticks += 1
        self._end = self._t

    def counters(self) -> dict[str, int]:
        return {"cpu_ticks": self.ticks, **{f"cpu_us_{k}": v // 1000 for k, v in self._ns.items()}}


class Service:
    """One car's I/O around its :class:`CarController`: Zenoh inputs decoded into small buffers,
    the firmware link, publishing. Construct with a config, a link (or None) and a publish function."""

    def __init__(self, cfg: CarConfig, link: FirmwareLinkLike | None, *, publish: Publish | None = None,
                 cmap: CityMap | None = None, clock: Callable[[], float] = time.time,
                 expected_build_id: int | None = None, firmware_hex: str = "", firmware_note: str = "") -> None:
        self.cfg = cfg
        self.link = link
        # the build id of the .hex this Pi holds (None: unknown, nothing is compared), that file, and
        # what firmware.auto_flash did about a mismatch (added to the refusal)
        self.expected_build_id = expected_build_id
        self.firmware_hex = firmware_hex
        self.firmware_note = firmware_note
        self._build_checked: tuple[str, str] = ("", "")  # (fw_version, verdict) of the last comparison
        self.clock = clock
        self._publish = publish or (lambda _k, _b: None)
        self.controller = CarController(cfg, cmap)
        self.cmap = self.controller.cmap
        self.stats = {name: z.DecodeStats() for name in ("pose", "queue", "info", "digest", "observed", "fleet",
                                                          "clock")}
        self._lock = threading.Lock()  # the buffers below are filled on Zenoh threads
        self._poses: deque[z.Pose] = deque(maxlen=64)
        self._fleet: deque[z.FleetCommand] = deque(maxlen=16)
        self._queues: list[z.QueueSnapshot] = []
        self._infos: list[z.InfoSet] = []
        # information sets as they arrived, per car (from the key), the newest two, decoded only at the
        # tick and only for the controller's info_interest: [payload, decoded already]
        self._raw_infos: dict[str, deque[list[Any]]] = {}
        self._digests: list[z.InfoDigest] = []
        self._observed: list[z.Observed] = []
        # called with the controller's new info_interest when it changes (ZenohIO, wall clock: what
        # the car subscribes to); None: nobody follows it
        self.on_interest: Callable[[frozenset[str] | None], None] | None = None
        self._interest_told: frozenset[str] | bool | None = False
        # called at the start of every tick, on the tick's thread, before the buffers are taken (ZenohIO,
        # wall clock: hands over the samples received since the last tick; None: inputs come by callbacks)
        self.poll: Callable[[], None] | None = None
        # the link's pump (FirmwareLink.pump): on the wall clock the tick reads the serial port itself
        # (run_wall sets it when the link has one; in lockstep the link's reader thread reads it)
        self.pump_link: Callable[[], None] | None = None
        self.sim_clocks: queue.Queue[z.SimClock] = queue.Queue()
        self._last_ping_t = -math.inf
        self._sim_link_fresh = True
        self._one_way = False  # commands unanswered although telemetry arrives (logged once)
        self.counters: Counter[str] = Counter()  # the I/O's own (publish and serial write failures)
        self.tick_cpu = TickCpu() if cfg.service.profile_cpu else None

    # the controller's state, for tests and tools
    @property
    def state(self) -> str:
        return self.controller.state

    @property
    def stop_reason(self) -> str:
        return self.controller.stop_reason

    @property
    def merge(self) -> MergeController:
        return self.controller.merge

    @property
    def vr(self) -> VirtualRobot:
        return self.controller.vr

    @property
    def compute_times_s(self) -> deque[float]:
        return self.controller.compute_times_s

    @property
    def last_estimate(self) -> Estimate | None:
        return self.controller.last_estimate

    # ------------------------------------------------------------------ inputs (Zenoh callbacks: never block)

    def on_pose(self, payload: Any) -> None:
        pose = self.stats["pose"].decode(z.Pose, payload)
        if pose is None:
            return
        if pose.car_id != self.cfg.id:
            self.stats["pose"].rejected["wrong_car"] += 1
            return
        with self._lock:
            self._poses.append(pose)

    def on_queue(self, payload: Any) -> None:
        q = self.stats["queue"].decode(z.QueueSnapshot, payload)
        if q is not None:
            with self._lock:
                self._queues.append(q)

    def on_info(self, payload: Any, key: str | None = None) -> None:
        """An information set; with its ``key`` (car/<id>/info) it is kept undecoded until a tick
        wants it (most of a 35-car fleet's 50 Hz stream is never decoded), without it decoded now."""
        if key is None:
            info = self.stats["info"].decode(z.InfoSet, payload)
            if info is not None and info.car_id != self.cfg.id:
                with self._lock:
                    self._infos.append(info)
            return
        parts = key.split("/")
        car_id = parts[-2] if len(parts) >= 3 and parts[-1] == "info" else ""
        if not z.valid_car_id(car_id):
            self.stats["info"].rejected["key"] += 1
            return
        if car_id == self.cfg.id:
            return
        with self._lock:
            raw = self._raw_infos.get(car_id)
            if raw is None:
                raw = self._raw_infos[car_id] = deque(maxlen=2)
            raw.append([payload, False])

    def on_digest(self, payload: Any) -> None:
        digest = self.stats["digest"].decode(z.InfoDigest, payload)
        if digest is not None:
            with self._lock:
                self._digests.append(digest)

    def on_observed(self, payload: Any) -> None:
        obs = self.stats["observed"].decode(z.Observed, payload)
        if obs is None:
            return
        if obs.car_id != self.cfg.id:
            self.stats["observed"].rejected["wrong_car"] += 1
            return
        with self._lock:
            self._observed.append(obs)

    def on_fleet(self, payload: Any) -> None:
        cmd = self.stats["fleet"].decode(z.FleetCommand, payload)
        if cmd is not None:
            with self._lock:
                self._fleet.append(cmd)

    def on_sim_clock(self, payload: Any) -> None:
        clk = self.stats["clock"].decode(z.SimClock, payload)
        if clk is not None:
            self.sim_clocks.put(clk)

    # ------------------------------------------------------------------ the tick

    def firmware_status(self) -> FirmwareStatus:
        link = self.link
        if link is None:
            return FirmwareStatus()
        incompatible = link.incompatible_message if link.state == "incompatible" else self.build_mismatch()
        return FirmwareStatus(link.telemetry, self.link_ok(), incompatible, link.fw_version)

    def build_mismatch(self) -> str:
        """Why the firmware must not be driven because its build is not the .hex this Pi holds ("" if
        it is, or if either build id is unknown). A firmware built outside git (and the emulator) says
        build id 0: driven with a warning unless ``firmware.allow_unversioned`` is false."""
        link = self.link
        fw_version = link.fw_version if link is not None else ""
        if self.expected_build_id is None or not fw_version:
            return ""
        if self._build_checked[0] == fw_version:
            return self._build_checked[1]
        got = build_id_of(fw_version)
        verdict = ""
        if got == 0 and self.cfg.firmware.allow_unversioned:
            self.counters["fw_build_unversioned"] += 1
            log.warning("firmware %s carries no build id (built outside git?): not compared with %08x of %s",
                        fw_version, self.expected_build_id, self.firmware_hex or "the .hex")
        elif got != self.expected_build_id:
            where = self.firmware_hex or "the .hex"
            got_text = f"{got:08x}" if got is not None else f"of {fw_version!r}"
            remedy = (self.firmware_note or f"flash it (udssc flash --via-link {self.cfg.serial.port} --hex <that "
                      "file>) or set firmware.auto_flash = true")
            # the reason first: CarTelemetry.stop_reason carries 256 characters
            verdict = (f"refusing to drive: firmware build {got_text} is not the build "
                       f"{self.expected_build_id:08x} of {where}; {remedy}")
        self._build_checked = (fw_version, verdict)
        return verdict

    def tick(self, now_s: float) -> TickResult:
        """One control step at time ``now_s`` (wall or simulated): inputs -> controller -> outputs."""
        cpu = self.tick_cpu
        if cpu is not None:
            cpu.start()
        if self.pump_link is not None:
            self.pump_link()
        if self.poll is not None:
            try:
                self.poll()
            except Exception as exc:  # a receive failure must not stop the loop (the inputs go stale instead)
                self.counters["poll_failed"] += 1
                log.debug("taking the received samples failed: %s", exc)
        with self._lock:
            poses, self._poses = list(self._poses), deque(maxlen=64)
            fleet, self._fleet = list(self._fleet), deque(maxlen=16)
            queues, self._queues = self._queues, []
            infos, self._infos = self._infos, []
            digests, self._digests = self._digests, []
            observed, self._observed = self._observed[-1:], []  # (the newest is what the shield uses)
            wanted = self._take_raw_infos(self.controller.info_interest)
        if cpu is not None:
            cpu.mark("poll")
        infos.extend(self._decode_infos(wanted))
        if cpu is not None:
            cpu.mark("decode")
        before = self.controller.state
        out = self.controller.tick(CarInputs(now_s, self.firmware_status(), poses, infos, queues, fleet, digests,
                                             observed))
        interest = self.controller.info_interest
        if self.on_interest is not None and interest != self._interest_told:
            try:
                self.on_interest(interest)
                self._interest_told = interest
            except Exception as exc:  # a failed (un)subscription must not stop the loop: tried again next tick
                self.counters["interest_update_failed"] += 1
                log.debug("subscribing to the information sets of %s failed: %s", interest, exc)
        if out.state != before:
            log.log(logging.INFO if out.state == "running" else logging.WARNING, "%s -> %s%s", before, out.state,
                    f": {self.controller.stop_reason}" if self.controller.stop_reason else "")
        if cpu is not None:
            cpu.mark("controller")
        if self.link is not None and self.link.connected:
            try:
                if out.command is not None:
                    self.link.send(out.command)
                if now_s - self._last_ping_t >= self.cfg.service.ping_period_s:
                    self._last_ping_t = now_s
                    self.link.send_ping()
            except LinkError:
                self.counters["tx_failed"] += 1
        if cpu is not None:
            cpu.mark("link")
        if out.info is not None:
            self._put(z.key_info(self.cfg.id), out.info)
        if cpu is not None:
            cpu.mark("publish")
        if out.telemetry_due:
            self.publish_telemetry(now_s)
        if cpu is not None:
            cpu.mark("telemetry")
            cpu.end()
        return TickResult(out.state, out.wheels_mmps, out.compute_s, out.tracking_error_m)

    def _take_raw_infos(self, interest: frozenset[str] | None) -> list[tuple[str, Any]]:
        """(car, payload) of the buffered information sets the controller wants and has not had
        (called under the lock; the decoding happens outside it)."""
        out = []
        for car_id, raw in self._raw_infos.items():
            if interest is not None and car_id not in interest:
                continue
            for entry in raw:
                if not entry[1]:
                    entry[1] = True
                    out.append((car_id, entry[0]))
        return out

    def _decode_infos(self, raws: list[tuple[str, Any]]) -> list[z.InfoSet]:
        stats = self.stats["info"]
        out = []
        for car_id, payload in raws:
            info = stats.decode(z.InfoSet, payload)
            if info is None:
                continue
            if info.car_id != car_id:  # published on another car's key: forged, or a broken car
                stats.ok -= 1
                stats.rejected["key_mismatch"] += 1
                continue
            out.append(info)
        return out

    def link_ok(self) -> bool:
        if self.link is None or not self.link.connected:
            return False
        if self.cfg.service.clock == "sim":
            return self._sim_link_fresh
        timeout_s = self.cfg.serial.link_timeout_s
        if self.link.reply_overdue_s() > timeout_s:
            # telemetry may still flow, but the firmware answers none of our commands: one-way failure
            if not self._one_way:
                self._one_way = True
                self.counters["link_one_way"] += 1
                log.warning("firmware answers no command for %.2f s: treating the link as lost", timeout_s)
            return False
        self._one_way = False
        return self.link.telemetry_age_s() <= timeout_s

    def _fault(self, reason: str) -> None:
        log.error("fault: %s", reason)
        stop = self.controller.fault(reason)
        if self.link is not None and self.link.connected:
            with contextlib.suppress(LinkError):
                self.link.send(stop)

    def telemetry(self, now_s: float) -> z.CarTelemetry:
        counters: dict[str, int] = {k: int(v) for k, v in self.counters.items()}
        for name, st in self.stats.items():
            counters[f"zenoh_{name}_ok"] = st.ok
            for kind, n in st.rejected.items():
                counters[f"zenoh_{name}_rejected_{kind}"] = int(n)
        if self.link is not None:
            counters.update(self.link.stats())
        if self.tick_cpu is not None:
            counters.update(self.tick_cpu.counters())
        tel = self.controller.telemetry(now_s, counters, SW_VERSION)
        if self.expected_build_id is None:
            return tel
        return replace(tel, fw_expected_build_id=f"{self.expected_build_id:08x}")

    def publish_telemetry(self, now_s: float) -> None:
        self._put(z.key_telemetry(self.cfg.id), self.telemetry(now_s))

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
        # the tick reads the firmware's frames itself (a link without a pump reads on its own thread)
        self.pump_link = getattr(self.link, "pump", None)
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
                # a sleep, not stop.wait(delay): a car's CPU is mostly wake-ups, and an Event's wait
                # cost 76 us of CPU a tick against 45 for a sleep (bench: runtime_wakeups); a stop set meanwhile
                # (a signal, another thread) is seen at most one period later
                time.sleep(delay)
        self.pump_link = None  # (the shutdown's stop_motors waits on the link's own reader)

    def run_sim(self, stop: threading.Event, publish_ready: Callable[[z.SimReady], None]) -> None:
        """Lockstep: one tick per SimClock on KEY_SIM_CLOCK_CARS, answered by SimReady."""
        cfg = self.cfg
        wd = watchdog_period_s()
        last_wd = -math.inf
        last_step = -1
        joined_t = -math.inf
        delivered = 0  # our bytes the simulator delivers before the next step (the last SimReady's)
        notify("READY=1\nSTATUS=lockstep")
        while not stop.is_set():
            mono = time.monotonic()
            if wd is not None and mono - last_wd >= wd:
                notify("WATCHDOG=1")
                last_wd = mono
            if last_step < 0 and mono - joined_t > 0.5 and self._ready_to_join():
                delivered = self._bytes_written()
                publish_ready(z.SimReady(cfg.id, 0, 0.0, delivered))  # step 0: "I have joined"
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
            why = ""
            grace_s = cfg.service.sim_telemetry_grace_s
            if log.isEnabledFor(logging.DEBUG):
                log.debug("step %d: waiting for firmware time %d ms", clk.step, target_ms)
            if self.link is not None and target_ms > 0 and self.link.wait_fw_time(
                    target_ms, grace_s or cfg.service.sim_timeout_s) is None:
                tel = self.link.telemetry
                # a lost frame (bit errors) is tolerated while the newest one is younger than the link timeout
                newest_ms = tel.fw_time_ms if tel is not None else -1
                if grace_s and newest_ms >= target_ms - 1000 * cfg.serial.link_timeout_s:
                    self.counters["sim_telemetry_lost"] += 1
                else:
                    why = f"firmware time did not reach {target_ms} ms within {cfg.service.sim_timeout_s} s"
            if self.link is not None and not why and not self.link.wait_handshake_settled(
                    delivered, grace_s or cfg.service.sim_timeout_s):
                # (the handshake's writes must land in a fixed step, whatever the threads' timing)
                if grace_s:  # a noisy line lost a hello or an ack: the link asks again, the car waits idle
                    self.counters["sim_handshake_retry"] += 1
                else:
                    why = f"the firmware handshake did not progress within {cfg.service.sim_timeout_s} s"
            if why and stop.is_set():  # the waits ended for the stop (link.halt()), not for the firmware
                break
            self._sim_link_fresh = not why
            if why and self.state != "fault":
                self._fault(why)
            self.tick(clk.t_s)
            delivered = self._bytes_written()
            publish_ready(z.SimReady(cfg.id, clk.step, clk.t_s, delivered))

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
        self.controller.shutdown()
        log.info("shutdown: stop %s", "acked" if acked else "not acked (the firmware watchdog stops the motors)")
        return acked


# Zenoh's runtimes in a car process (the ZENOH_RUNTIME environment variable, read when the first session
# opens: for `udssc car` to set, unless it is set, before it opens one): every pool handed over to the
# application pool, of one worker thread. A car's session carries a few hundred small samples a second,
# and every thread woken costs CPU on its own: with the default pools every sample woke threads of two
# pools on two cores (a subscriber of 286 samples a second: 0.032 of a core, 0.020 with one worker per
# pool); with one thread for all, the car's Zenoh threads used 0.015-0.016 of a core against 0.017-0.020
# with one worker per pool, among 35 cars (sim_harness.car_in_loop)
CAR_ZENOH_RUNTIME = ("(rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app), "
                     "app: (worker_threads: 1))")

# what a polled subscription (wall clock) keeps between two ticks: what the Service's buffers keep
# (poses 64, fleet commands 16, the newest two information sets of one car); every car's information
# sets (before the first digest: 35 cars at 50 Hz) and queue snapshots are cut at several ticks' worth
RING_POSES = 64
RING_QUEUES = 64
RING_DIGESTS = 8
RING_OBSERVED = 4
RING_FLEET = 16
RING_INFO_ONE_CAR = 2
RING_INFO_ALL_CARS = 512


class ZenohIO:
    """The car's Zenoh edge: one client session, subscribers feeding a Service, publishers, liveliness.

    On the wall clock every subscriber is a ring channel that :meth:`poll` empties at the start of
    each tick, on the tick's thread: no Python runs on Zenoh's receive threads, and the car takes
    the GIL once per tick instead of once per sample (with callbacks, 100 poses and ~150 information
    sets a second kept Zenoh's receive threads at 0.04 of a core among 35 cars: twice the polled
    cost, measured with sim_harness.car_in_loop). In lockstep (``sim``) the
    subscribers are :func:`protocol.zenoh_v1.ordered` callbacks: the SimClock must not overtake
    the samples published before it."""

    def __init__(self, cfg: CarConfig, session: Any) -> None:
        self.cfg = cfg
        self.session = session
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._polled: list[tuple[Any, Callable[[Any], None]]] = []  # (ring-channel subscriber, handler)
        self._info_subs: dict[str, Any] = {}  # key expression -> subscriber (information sets)
        self._svc: Service | None = None
        self.token: Any = None

    @property
    def polled(self) -> bool:
        return self.cfg.service.clock == "wall"

    def publish(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key)
        pub.put(payload)

    def _declare(self, key: str, fn: Callable[[Any], None], ring: int) -> Any:
        """A subscriber handing each sample to ``fn``: polled from a ring of ``ring`` samples on the
        wall clock, else an ordered() callback (in arrival order across subscribers)."""
        if self.polled:
            import zenoh

            return self.session.declare_subscriber(key, zenoh.handlers.RingChannel(ring))
        return self.session.declare_subscriber(key, z.ordered(fn))

    def attach(self, svc: Service) -> None:
        cfg = self.cfg

        def sub(key: str, fn: Callable[[Any], None], ring: int) -> None:
            s = self._declare(key, lambda sample: fn(sample.payload.to_bytes()), ring)
            self._subs.append(s)
            if self.polled:
                self._polled.append((s, fn))

        self._svc = svc
        sub(z.key_pose(cfg.id), svc.on_pose, RING_POSES)
        # every zone the car's route passes (one queue per zone)
        for zone_id in sorted({zp.zone.id for zp in svc.cmap.zone_passes(svc.controller.route)}):
            sub(z.key_queue(zone_id), svc.on_queue, RING_QUEUES)
        sub(z.KEY_INFO_DIGEST, svc.on_digest, RING_DIGESTS)
        sub(z.key_observed(cfg.id), svc.on_observed, RING_OBSERVED)
        self.set_info_interest(None)
        if cfg.service.clock == "wall":
            # on the wall clock the car subscribes to the information sets it wants; in lockstep it
            # takes every car's (the choice of what to decode is made at the tick, the same in every
            # engine: a subscription declared during a step would race the samples of that step)
            svc.on_interest = self.set_info_interest
            svc.poll = self.poll
        sub(z.key_fleet_cmd(cfg.id), svc.on_fleet, RING_FLEET)
        sub(z.key_fleet_cmd(None), svc.on_fleet, RING_FLEET)
        if cfg.service.clock == "sim":
            sub(z.KEY_SIM_CLOCK_CARS, svc.on_sim_clock, 1)
        self.token = self.session.liveliness().declare_token(z.key_liveliness(cfg.id))

    def poll(self) -> None:
        """Wall clock: hand the samples received since the last tick to the service, in order per
        subscriber (the tick takes all of them at once: the order across subscribers does not matter)."""
        for s, fn in self._polled:
            while (sample := s.try_recv()) is not None:
                fn(sample.payload.to_bytes())
        for s in self._info_subs.values():
            self._drain_infos(s)

    def _drain_infos(self, s: Any) -> None:
        svc = self._svc
        assert svc is not None
        while (sample := s.try_recv()) is not None:
            svc.on_info(sample.payload.to_bytes(), str(sample.key_expr))

    def set_info_interest(self, cars: frozenset[str] | None) -> None:
        """Subscribe to the information sets of ``cars`` (None: of every car), and to no other."""
        svc = self._svc
        assert svc is not None, "attach() first"
        keys = {z.KEY_ALL_INFO} if cars is None else {z.key_info(c) for c in cars}
        for key in [k for k in self._info_subs if k not in keys]:
            s = self._info_subs.pop(key)
            with contextlib.suppress(Exception):
                if self.polled:  # what it received before is kept, as a callback would have kept it
                    self._drain_infos(s)
                s.undeclare()
        for key in sorted(keys - set(self._info_subs)):
            ring = RING_INFO_ALL_CARS if cars is None else RING_INFO_ONE_CAR
            self._info_subs[key] = self._declare(
                key, lambda s: svc.on_info(s.payload.to_bytes(), str(s.key_expr)), ring)

    def publish_ready(self, ready: z.SimReady) -> None:
        self.publish(z.key_sim_ready(self.cfg.id), z.encode(ready))

    def close(self) -> None:
        for s in [*self._subs, *self._info_subs.values()]:
            with contextlib.suppress(Exception):
                s.undeclare()
        if self.token is not None:
            with contextlib.suppress(Exception):
                self.token.undeclare()
        for p in self._pubs.values():
            with contextlib.suppress(Exception):
                p.undeclare()
