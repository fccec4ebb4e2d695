"""Pose sources and the gate that keeps a wild pose off the network.

Every source ends in the same :class:`PoseGate` per car: a rigid body that is absent (or NaN)
becomes ``Pose(valid=False, flags=("missing",))``; one that moved farther than the car can
(``max_speed · dt + margin``) becomes ``Pose(valid=False, flags=("jump",))`` carrying the last
good pose, until ``jump_confirm_frames`` consistent frames show the car really is there.

Sources:

* motion capture through libmotioncapture (:class:`MocapStream` + :class:`MocapPoseMapper`).
  The library's ``connect`` and ``waitForNextFrame`` hold the GIL while they block (measured:
  ``connect("vicon", …)`` with no server freezes every Python thread), so the real library runs
  in a child process and a connect that does not return in time raises :class:`MocapConnectError`.
  A test double (any object with ``waitForNextFrame()`` and ``rigidBodies``) runs in a thread.
* ``sim``: Pose payloads on ``udssc/v1/sim/mocap/<car>`` (wired in :mod:`mainframe.app`).
* ``replay``: poses read back from a recording (:func:`mainframe.recorder.iter_recorded_poses`).
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from mypy_extensions import mypyc_attr

from mainframe.config import MocapConfig, PosesConfig
from protocol.zenoh_v1 import Pose
from udssc.accel import pickle_frozen_dataclasses

log = logging.getLogger(__name__)


def yaw_from_quaternion(w: float, x: float, y: float, z: float) -> float:
    """Heading about the vertical axis of a (w, x, y, z) quaternion, in (-π, π]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class PoseGate:
    """Per-car plausibility gate (pure: observation times come in as arguments)."""

    def __init__(self, car_id: str, config: PosesConfig) -> None:
        self.car_id = car_id
        self._cfg = config
        self._good: tuple[float, float, float, float] | None = None  # t, x, y, yaw
        self._candidates: list[tuple[float, float, float, float]] = []
        self.last_observation_s: float | None = None
        self.jumps = 0
        self.missing_count = 0
        self.forgotten = False  # quiet for longer than forget_after_s: no longer published

    @property
    def last_good(self) -> tuple[float, float, float, float] | None:
        return self._good

    def _plausible(self, a: tuple[float, float, float, float], t: float, x: float, y: float) -> bool:
        dt = max(t - a[0], 0.0)
        return math.hypot(x - a[1], y - a[2]) <= self._cfg.max_speed_mps * dt + self._cfg.jump_margin_m

    def observe(self, t_s: float, x: float, y: float, yaw: float) -> Pose:
        """Judge one observation; returns the Pose to publish (valid or flagged)."""
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            return self.missing(t_s)
        self.last_observation_s = t_s
        self.forgotten = False
        if not -math.pi <= yaw <= math.pi:  # (atan2's range: a heading already in it is kept as it is)
            yaw = math.atan2(math.sin(yaw), math.cos(yaw))
        good = self._good
        if good is None or math.hypot(x - good[1], y - good[2]) <= (
                self._cfg.max_speed_mps * max(t_s - good[0], 0.0) + self._cfg.jump_margin_m):  # _plausible
            self._good = (t_s, x, y, yaw)
            self._candidates.clear()
            return _valid_pose(self.car_id, t_s, x, y, yaw)
        # a jump: collect it as a candidate track; accept once it stays consistent
        if self._candidates and not self._plausible(self._candidates[-1], t_s, x, y):
            self._candidates.clear()
        self._candidates.append((t_s, x, y, yaw))
        if len(self._candidates) >= self._cfg.jump_confirm_frames:
            log.warning("%s: accepting a moved rigid body after %d consistent frames", self.car_id,
                        len(self._candidates))
            self._good = (t_s, x, y, yaw)
            self._candidates.clear()
            return Pose(self.car_id, t_s, x, y, yaw)
        self.jumps += 1
        _, gx, gy, gyaw = good  # (self._good: not changed since it was read)
        return Pose(self.car_id, t_s, gx, gy, gyaw, valid=False, flags=("jump",))

    def missing(self, t_s: float, flags: tuple[str, ...] = ("missing",)) -> Pose:
        """The rigid body was not seen: a flagged pose carrying the last good one (zeros if none)."""
        self.missing_count += 1
        gx, gy, gyaw = (self._good[1], self._good[2], self._good[3]) if self._good else (0.0, 0.0, 0.0)
        return Pose(self.car_id, t_s, gx, gy, gyaw, valid=False, flags=flags or ("missing",))

    def stale(self, now_s: float) -> bool:
        """No observation for longer than ``missing_timeout_s`` (a source went quiet)."""
        return self.last_observation_s is not None and now_s - self.last_observation_s > self._cfg.missing_timeout_s


def _valid_pose(car_id: str, t_s: float, x: float, y: float, yaw: float) -> Pose:
    """``Pose(car_id, t_s, x, y, yaw)`` filled without its frozen ``__init__`` (a setattr per field: the
    gate passes every body of every frame), as the protocol's decoder fills the payloads it has checked."""
    pose = object.__new__(Pose)
    pose.__dict__.update(car_id=car_id, t_capture_s=t_s, x_m=x, y_m=y, yaw_rad=yaw, valid=True, flags=(),
                         t_publish_s=0.0)
    return pose


class PoseGates:
    """One gate per car, created on first sight."""

    def __init__(self, config: PosesConfig) -> None:
        self._cfg = config
        self.gates: dict[str, PoseGate] = {}

    def gate(self, car_id: str) -> PoseGate:
        g = self.gates.get(car_id)
        if g is None:
            g = self.gates[car_id] = PoseGate(car_id, self._cfg)
        return g

    def from_input(self, pose: Pose) -> Pose:
        """A pose from the simulated motion capture (or a replay) through the gate."""
        g = self.gate(pose.car_id)
        if not pose.valid:
            return g.missing(pose.t_capture_s, pose.flags)
        return g.observe(pose.t_capture_s, pose.x_m, pose.y_m, pose.yaw_rad)

    def stale(self, now_s: float) -> list[Pose]:
        """Missing poses for cars whose source went quiet; each reported once per call, and no more
        once quiet for ``forget_after_s`` (a car taken off the mat is not "missing" for ever)."""
        out = []
        for g in self.gates.values():
            if g.stale(now_s) and g.last_observation_s is not None:
                if now_s - g.last_observation_s > self._cfg.forget_after_s:
                    if not g.forgotten:
                        g.forgotten = True
                        log.info("%s: no observation for %.0f s, no longer published", g.car_id,
                                 now_s - g.last_observation_s)
                    continue
                out.append(g.missing(now_s))
        return out


# ---------------------------------------------------------------------------- motion capture


class RigidBodyLike(Protocol):
    position: Any  # sequence of 3 floats, metres
    rotation: Any  # quaternion with attributes w, x, y, z


class MotionCaptureLike(Protocol):
    """The slice of ``motioncapture.MotionCapture`` the mainframe uses."""

    rigidBodies: Any  # noqa: N815 (the library's name) mapping name → RigidBodyLike

    def waitForNextFrame(self) -> None: ...  # noqa: N802 (the library's name)


@mypyc_attr(native_class=False)  # (mypyc compiles subclasses of a few builtin exceptions only)
class MocapConnectError(RuntimeError):
    """The motion-capture system could not be reached (timeout or library error)."""


@dataclass(frozen=True)
class MocapFrame:
    """One frame: capture time (mainframe clock when the frame arrived) and rigid bodies.

    ``bodies`` maps rigid-body name → (x, y, z, qw, qx, qy, qz) in the mocap world frame.
    """

    t_s: float
    bodies: dict[str, tuple[float, float, float, float, float, float, float]]


def frame_from_backend(mc: MotionCaptureLike, t_s: float) -> MocapFrame:
    """Copy the library's rigid bodies into plain tuples (the library reuses its objects)."""
    bodies = {}
    for name, rb in dict(mc.rigidBodies).items():
        p, q = rb.position, rb.rotation
        bodies[str(name)] = (float(p[0]), float(p[1]), float(p[2]), float(q.w), float(q.x), float(q.y), float(q.z))
    return MocapFrame(t_s, bodies)


class MocapPoseMapper:
    """Maps configured rigid bodies to car poses in the map frame, each through its gate (pure)."""

    def __init__(self, mocap: MocapConfig, gates: PoseGates) -> None:
        self._cfg = mocap
        self._gates = gates
        self.unknown_bodies: set[str] = set()
        c, s = math.cos(mocap.offset_yaw_rad), math.sin(mocap.offset_yaw_rad)
        self._rot = (c, s)

    def poses(self, frame: MocapFrame) -> list[Pose]:
        """One Pose per configured rigid body: valid, or flagged missing/jump."""
        out = []
        for name in frame.bodies:
            if name not in self._cfg.bodies and name not in self.unknown_bodies:
                self.unknown_bodies.add(name)
                log.info("ignoring rigid body %r (not in poses.mocap.bodies)", name)
        c, s = self._rot
        for body, car in self._cfg.bodies.items():
            gate = self._gates.gate(car)
            b = frame.bodies.get(body)
            if b is None:
                out.append(gate.missing(frame.t_s))
                continue
            x, y, _z, qw, qx, qy, qz = b
            if not all(math.isfinite(v) for v in b):
                out.append(gate.missing(frame.t_s))
                continue
            mx = c * x - s * y + self._cfg.offset_x_m
            my = s * x + c * y + self._cfg.offset_y_m
            yaw = yaw_from_quaternion(qw, qx, qy, qz) + self._cfg.offset_yaw_rad
            out.append(gate.observe(frame.t_s, mx, my, yaw))
        return out


def _connect_in_thread(connect: Callable[[str, dict[str, str]], Any], kind: str, params: dict[str, str],
                       timeout_s: float) -> Any:
    """Call ``connect`` on a daemon thread; a double that blocks (and releases the GIL) times out."""
    result: dict[str, Any] = {}
    done = threading.Event()

    def run() -> None:
        try:
            result["mc"] = connect(kind, params)
        except Exception as exc:  # the library raises RuntimeError with a message; keep it
            result["error"] = exc
        done.set()

    threading.Thread(target=run, name="mocap-connect", daemon=True).start()
    if not done.wait(timeout_s):
        raise MocapConnectError(f"motion capture {kind!r} at {params.get('hostname')!r} did not answer "
                                f"within {timeout_s} s (poses.mocap.connect_timeout_s)")
    if "error" in result:
        raise MocapConnectError(f"motion capture {kind!r} at {params.get('hostname')!r}: {result['error']}")
    return result["mc"]


def _mocap_child(conn: Any, kind: str, hostname: str) -> None:
    """Child process: connect with the real library, then stream frames through the pipe."""
    try:
        import motioncapture

        conn.send(("connecting",))
        mc = motioncapture.connect(kind, {"hostname": hostname})
    except Exception as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("connected",))
    try:
        while True:
            mc.waitForNextFrame()
            frame = frame_from_backend(mc, time.time())
            conn.send(("frame", frame.t_s, frame.bodies))
    except (BrokenPipeError, EOFError, OSError):
        return


@mypyc_attr(native_class=False)  # (not hot; as a native class, mypyc 2.4 names _thread's C field __thread, a C keyword)
class MocapStream:
    """Frames from a motion-capture system, delivered to ``on_frame`` on a reader thread.

    ``connect=None`` uses the real library in a child process (its calls hold the GIL while
    blocking); a callable ``connect(kind, params)`` (a test double) runs in this process.
    """

    STARTUP_TIMEOUT_S = 60.0  # spawning the child and importing the library, before connect starts

    def __init__(self, config: MocapConfig, on_frame: Callable[[MocapFrame], None], *,
                 connect: Callable[[str, dict[str, str]], Any] | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self._cfg = config
        self._on_frame = on_frame
        self._connect = connect
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._proc: Any = None
        self._conn: Any = None
        self.frames = 0
        self.reconnects = 0
        self.last_child_pid: int | None = None

    def start(self) -> MocapStream:
        """Connect (raising MocapConnectError on timeout or failure) and start reading frames."""
        params = {"hostname": self._cfg.hostname}
        if self._connect is not None:
            mc = _connect_in_thread(self._connect, self._cfg.type, params, self._cfg.connect_timeout_s)
            self._thread = threading.Thread(target=self._read_backend, args=(mc,), name="mocap", daemon=True)
        else:
            self._start_child()
            self._thread = threading.Thread(target=self._read_child, name="mocap", daemon=True)
        self._thread.start()
        return self

    def _start_child(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # never fork a process that runs Zenoh threads
        parent, child = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_mocap_child, args=(child, self._cfg.type, self._cfg.hostname),
                                 name="udssc-mocap", daemon=True)
        self._proc.start()
        self.last_child_pid = self._proc.pid
        child.close()
        self._conn = parent
        where = f"motion capture {self._cfg.type!r} at {self._cfg.hostname!r}"
        try:
            for phase, timeout in (("connecting", self.STARTUP_TIMEOUT_S), ("connected", self._cfg.connect_timeout_s)):
                if not parent.poll(timeout):
                    raise MocapConnectError(
                        f"{where} did not answer within {timeout} s (poses.mocap.connect_timeout_s)"
                        if phase == "connected" else f"{where}: the reader process did not start")
                msg = parent.recv()
                if msg[0] == "error":
                    raise MocapConnectError(f"{where}: {msg[1]}")
        except (EOFError, OSError) as exc:
            self._end_child()
            raise MocapConnectError(f"{where}: the reader process died ({exc})") from None
        except MocapConnectError:
            self._end_child()
            raise

    def _reconnect(self, why: str) -> Any:
        """The server dropped us (or the child died): connect again every ``reconnect_period_s``
        until it answers or we are closed; the gates flag the cars missing meanwhile. Returns the
        new backend (double) or None (child), or None when closed."""
        self.reconnects += 1
        log.error("motion capture lost (%s): reconnecting every %.1f s", why, self._cfg.reconnect_period_s)
        while not self._stop.wait(self._cfg.reconnect_period_s):
            try:
                if self._connect is not None:
                    mc = _connect_in_thread(self._connect, self._cfg.type, {"hostname": self._cfg.hostname},
                                            self._cfg.connect_timeout_s)
                else:
                    self._start_child()
                    mc = None
            except MocapConnectError as exc:
                log.warning("motion capture still unreachable: %s", exc)
                continue
            log.info("motion capture reconnected")
            return mc
        return None

    def _read_backend(self, mc: MotionCaptureLike) -> None:
        while not self._stop.is_set():
            try:
                mc.waitForNextFrame()
                frame = frame_from_backend(mc, self._clock())
            except Exception as exc:
                if self._stop.is_set():
                    return
                new = self._reconnect(f"{type(exc).__name__}: {exc}")
                if new is None:
                    return
                mc = new
                continue
            self.frames += 1
            self._on_frame(frame)

    def _read_child(self) -> None:
        while not self._stop.is_set() and self._conn is not None:
            try:
                if not self._conn.poll(0.2):
                    continue
                msg = self._conn.recv()
            except (EOFError, OSError):
                if self._stop.is_set():
                    return
                self._end_child()
                self._reconnect("the reader process ended")
                continue
            if msg[0] == "frame":
                self.frames += 1
                self._on_frame(MocapFrame(msg[1], msg[2]))

    def _end_child(self) -> None:
        if self._proc is not None:
            self._proc.terminate()
            self._proc.join(2.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(2.0)
            self._proc = None
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def close(self) -> None:
        """Stop reading; the child process is terminated (then killed) so none is left behind."""
        self._stop.set()
        self._end_child()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(1.0)

    @property
    def child_pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None


pickle_frozen_dataclasses(globals())  # (compiled by mypyc: see udssc/accel.py; pure Python: nothing)
