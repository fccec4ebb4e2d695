"""``EmulatedFirmware``: the firmware's own core logic on a pseudo-terminal, cheap enough for a fleet.

The control logic is not re-implemented: ``libzumo_core.so`` (``make -C firmware_zumo host``) is
the same C the AVR runs, loaded with ctypes; ``libzumo_emu.so`` (``make -C sim_harness/avr``) adds
the motor/encoder model (motor_model.c, shared with the simavr target) and runs many 0.5 ms ticks
per call, so Python only works once per step, not once per tick.
"""

from __future__ import annotations

import ctypes
import math
import os
import select
import threading
import time
import tty
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType

import numpy as np

from protocol.serial_messages import MAX_ENCODED_FRAME_BYTES
from sim_harness.target import ZUMO_CORE_SO, ZUMO_EMU_SO, GroundTruth, TargetError
from sim_harness.vehicle_model import MotorModel, VehicleModel, load_vehicle_model

__all__ = ["EmulatedFirmware", "EmulatedFleet", "HostLines", "WorldParams"]

TICK_HZ = 2000
_CORE_FUNCS = (
    "zumo_core_state_size", "zumo_core_init", "zumo_core_rx_byte", "zumo_core_note_rx_overflow",
    "zumo_core_tick", "zumo_core_tx_pop", "zumo_core_pwm", "zumo_core_bootloader_requested", "zumo_core_time_ms",
)


class _MotorParams(ctypes.Structure):
    _fields_ = [(n, ctypes.c_double) for n in (
        "free_speed_mps", "time_constant_s", "stiction_mps", "nominal_battery_mv", "gain",
        "wheel_radius_m", "counts_per_rev")]


class WorldParams(ctypes.Structure):
    """avr/world.h ``world_params_t``: the kinematics' track and substep, and the battery model
    (:class:`sim_harness.world.BatteryParams`, from vehicle_model.toml)."""

    _fields_ = [(n, ctypes.c_double) for n in (
        "track_m", "substep_s", "capacity_mah", "full_mv", "empty_mv", "electronics_current_a",
        "motor_free_current_a", "motor_stall_current_a", "internal_resistance_ohm", "free_speed_mps")]


class _CoreApi(ctypes.Structure):
    _fields_ = [(n, ctypes.c_void_p) for n in _CORE_FUNCS]


def _motor_params(model: VehicleModel, m: MotorModel) -> _MotorParams:
    return _MotorParams(m.free_speed_mps, m.time_constant_s, m.stiction_mps, m.nominal_battery_mv, m.gain,
                        model.wheel_radius_m, model.counts_per_wheel_rev)


_LIBS: dict[tuple[str, str], tuple[ctypes.CDLL, ctypes.CDLL, _CoreApi]] = {}
_LIBS_LOCK = threading.Lock()


def _load(core_so: Path, emu_so: Path) -> tuple[ctypes.CDLL, ctypes.CDLL, _CoreApi]:
    """Load both libraries once per process (the core keeps no globals, so cars can share it)."""
    key = (str(core_so), str(emu_so))
    with _LIBS_LOCK:
        if key not in _LIBS:
            for path, hint in ((core_so, "make -C firmware_zumo host"), (emu_so, "make -C sim_harness/avr")):
                if not path.exists():
                    raise FileNotFoundError(f"{path} does not exist: run `{hint}`")
            core = ctypes.CDLL(str(core_so))
            emu = ctypes.CDLL(str(emu_so))
            api = _CoreApi(*(ctypes.cast(getattr(core, n), ctypes.c_void_p).value for n in _CORE_FUNCS))
            emu.emu_new.restype = ctypes.c_void_p
            emu.emu_new.argtypes = [ctypes.POINTER(_CoreApi), ctypes.POINTER(_MotorParams),
                                    ctypes.POINTER(_MotorParams), ctypes.c_double, ctypes.c_uint32]
            emu.emu_free.argtypes = [ctypes.c_void_p]
            emu.emu_set_battery.argtypes = [ctypes.c_void_p, ctypes.c_double]
            emu.emu_feed.restype = ctypes.c_uint32
            emu.emu_feed.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_uint32]
            emu.emu_step.restype = ctypes.c_uint32
            emu.emu_step.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_void_p, ctypes.c_uint32]
            emu.emu_ground_truth.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_double)]
            emu.emu_ground_truth_len.restype = ctypes.c_uint32
            _LIBS[key] = (core, emu, api)
        return _LIBS[key]


class EmulatedFirmware:
    """One emulated car: lockstep ``step(dt_s)`` (default) or a real-time thread."""

    def __init__(
        self,
        *,
        realtime: bool = False,
        model: VehicleModel | None = None,
        core_so: Path | str = ZUMO_CORE_SO,
        emu_so: Path | str = ZUMO_EMU_SO,
        build_id: int = 0,
        realtime_period_s: float = 0.005,
        pty: bool = True,
    ) -> None:
        self.realtime = realtime
        self.use_pty = pty  # False: bytes in through feed(), out through EmulatedFleet (in-process engine)
        self.model = model or load_vehicle_model()
        self._core_so, self._emu_so = Path(core_so), Path(emu_so)
        self.build_id = build_id
        self._period = realtime_period_s
        self._emu: int | None = None
        self._lib: ctypes.CDLL | None = None
        self._master = self._slave = -1
        self._port = ""
        self._rx_total = 0
        self._tx_written = 0
        self._pending = bytearray()
        self._tick_frac = 0.0
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._gt_buf: ctypes.Array[ctypes.c_double] | None = None
        self._tx_buf = ctypes.create_string_buffer(16384)

    # -------------------------------------------------------------- lifecycle
    def start(self) -> str:
        """Create the pseudo-terminal and the emulated core; returns the port path."""
        _, lib, api = _load(self._core_so, self._emu_so)
        self._lib = lib
        left, right = _motor_params(self.model, self.model.left), _motor_params(self.model, self.model.right)
        self._emu = lib.emu_new(ctypes.byref(api), ctypes.byref(left), ctypes.byref(right),
                                self.model.battery_mv, self.build_id)
        if not self._emu:
            raise TargetError("emu_new failed")
        self._gt_buf = (ctypes.c_double * lib.emu_ground_truth_len())()
        if not self.use_pty:
            return ""
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # the slave stays open here: no EIO on the master when a host closes
        os.set_blocking(self._master, False)
        self._port = os.ttyname(self._slave)
        if self.realtime:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run_realtime, name=f"emu {self._port}", daemon=True)
            self._thread.start()
        return self._port

    def stop(self) -> None:
        """Stop the real-time thread and free the core and the pseudo-terminal."""
        self._stop.set()
        if self._thread:
            self._thread.join()
            self._thread = None
        with self._lock:
            if self._emu and self._lib:
                self._lib.emu_free(self._emu)
            self._emu = None
            for fd in (self._master, self._slave):
                if fd >= 0:
                    os.close(fd)
            self._master = self._slave = -1

    def __enter__(self) -> EmulatedFirmware:
        self.start()
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()

    # -------------------------------------------------------------- target API
    @property
    def port(self) -> str:
        return self._port

    @property
    def lockstep(self) -> bool:
        return not self.realtime

    def step(self, dt_s: float, *, host_bytes: int | None = None) -> GroundTruth:
        """Run round(dt_s * 2 kHz) ticks once host_bytes written bytes have arrived."""
        if self.realtime:
            raise TargetError("step() needs a lockstep target (realtime=False)")
        if host_bytes is not None:
            self._wait_rx(host_bytes)
        gt = self._advance(dt_s)
        assert gt is not None
        return gt

    def ground_truth(self) -> GroundTruth:
        with self._lock:
            self._check()
            assert self._lib and self._gt_buf is not None
            self._lib.emu_ground_truth(self._emu, self._gt_buf)
            g = list(self._gt_buf)
        return GroundTruth(
            t_s=g[0], angle_rad=(g[1], g[2]), speed_mps=(g[3], g[4]), pwm=(int(g[5]), int(g[6])),
            counts=(int(g[7]), int(g[8])), rx_bytes=int(g[9]), tx_bytes=self._tx_written, resets=int(g[11]),
            wdt_resets=int(g[12]), key_writes=int(g[13]), battery_mv=g[14],
        )

    def set_battery_mv(self, mv: float) -> None:
        with self._lock:
            self._check()
            assert self._lib
            self._lib.emu_set_battery(self._emu, mv)

    # -------------------------------------------------------------- internals
    def _check(self) -> None:
        if not self._emu:
            raise TargetError("the emulator is not running (call start())")

    @property
    def rx_total(self) -> int:
        """Host bytes received so far (a restarted car's byte counts start after these)."""
        return self._rx_total

    def feed(self, data: bytes) -> None:
        """Host bytes straight into the core's receive queue (no pty; the core still takes them
        at line rate, one byte time each)."""
        with self._lock:
            self._check()
            assert self._lib
            self._rx_total += len(data)
            if data and self._lib.emu_feed(self._emu, data, len(data)) != len(data):
                raise TargetError("emulator receive queue overflowed (64 KiB)")

    def take_host_bytes(self, at_least: int | None = None, timeout_s: float = 5.0) -> None:
        """Move what the host wrote to the pty into the core's receive queue; with ``at_least``,
        first wait until that many bytes have arrived in all (lockstep: what the car said it sent).
        For a fleet stepped by :class:`EmulatedFleet`, which does not read the ptys itself."""
        if at_least is not None:
            self._wait_rx(at_least, timeout_s)
            return
        with self._lock:
            self._check()
            self._pull()

    def send_to_host(self, data: bytes) -> None:
        """Bytes the core sent while an :class:`EmulatedFleet` stepped it, out through the pty."""
        with self._lock:
            self._pending += data
            self._flush()

    def _pull(self) -> None:
        assert self._lib
        if not self.use_pty:
            return
        while True:
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                return
            if not data:
                return
            self._rx_total += len(data)
            if self._lib.emu_feed(self._emu, data, len(data)) != len(data):
                raise TargetError("emulator receive queue overflowed (64 KiB)")

    def _wait_rx(self, host_bytes: int, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        with self._lock:
            self._check()
            self._pull()
            while self._rx_total < host_bytes:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TargetError(f"only {self._rx_total} of {host_bytes} host bytes arrived")
                select.select([self._master], [], [], left)
                self._pull()

    def _advance(self, dt_s: float, truth: bool = True) -> GroundTruth | None:
        with self._lock:
            self._check()
            assert self._lib
            self._pull()
            ticks_f = dt_s * TICK_HZ + self._tick_frac
            ticks = math.floor(ticks_f + 1e-9)
            self._tick_frac = ticks_f - ticks
            while ticks > 0:
                n = min(ticks, 1000)  # 13 bytes per tick at most: fits the 16 KiB buffer
                got = self._lib.emu_step(self._emu, n, self._tx_buf, len(self._tx_buf))
                if got:
                    self._pending += self._tx_buf[:got]  # (.raw would copy the whole 16 KiB buffer)
                ticks -= n
            self._flush()
        return self.ground_truth() if truth else None

    def _flush(self) -> None:
        while self.use_pty and self._pending:
            try:
                n = os.write(self._master, self._pending)
            except BlockingIOError:
                return
            self._tx_written += n
            del self._pending[:n]

    def _run_realtime(self) -> None:
        t0 = time.monotonic()
        done = 0
        while not self._stop.wait(self._period):
            due = math.floor((time.monotonic() - t0) * TICK_HZ) - done
            if due > 0:
                self._advance(due / TICK_HZ)
                done += due


class EmulatedFleet:
    """Several lockstep :class:`EmulatedFirmware` stepped together: one C call per substep for the
    whole fleet (``emu_step_fleet``), the wheels as one (cars, 4) array [v_left, v_right, pwm_left,
    pwm_right] for the world's vectorized kinematics, and each car's output bytes per step. With
    ptys the caller moves the bytes (``take_host_bytes`` before a step, ``send_to_host`` after)."""

    TX_STRIDE = 16384

    def __init__(self, firmwares: list[EmulatedFirmware]) -> None:
        if not firmwares or any(f.realtime or not f._emu for f in firmwares):
            raise TargetError("EmulatedFleet needs started lockstep emulators")
        self.firmwares = firmwares
        lib = firmwares[0]._lib
        assert lib is not None
        self._lib = lib
        n = len(firmwares)
        lib.emu_step_fleet.restype = None
        lib.emu_step_fleet.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.c_uint32, ctypes.c_uint32,
                                       ctypes.c_void_p, ctypes.c_uint32, ctypes.c_void_p, ctypes.c_void_p]
        lib.emu_step_fleet_substeps.restype = None
        lib.emu_step_fleet_substeps.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.c_uint32, ctypes.c_uint32,
                                                ctypes.c_uint32, ctypes.c_void_p, ctypes.c_uint32, ctypes.c_void_p,
                                                ctypes.c_void_p]
        self._emus = (ctypes.c_void_p * n)(*[f._emu for f in firmwares])
        self._tx = (ctypes.c_uint8 * (n * self.TX_STRIDE))()
        # each car's output bytes since take_*: a ctypes array (read and cleared every step, where a
        # numpy call costs more than the C work), seen by numpy too
        self._tx_len_c = (ctypes.c_uint32 * n)()
        self._tx_len = np.ctypeslib.as_array(self._tx_len_c)
        self.wheels = np.zeros((n, 4), np.float64)
        self._n = n
        # addresses taken once (``.ctypes.data`` makes a helper object per call) and a view of the
        # output buffer to copy each car's bytes from (the arrays are never reallocated)
        self._tx_len_ptr = ctypes.addressof(self._tx_len_c)
        self._tx_view = memoryview(self._tx).cast("B")
        self._host: HostLines | None = None  # the host side of each line (take_for_host)
        self._rx_len = (ctypes.c_uint32 * n)()
        lib.emu_feed_fleet.restype = ctypes.c_uint32
        lib.emu_feed_fleet.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.c_uint32, ctypes.c_char_p,
                                       ctypes.c_void_p]
        lib.emu_step_world.restype = ctypes.c_uint32
        lib.emu_step_world.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.c_uint32, ctypes.c_uint32,
                                       ctypes.c_uint32, ctypes.c_void_p, ctypes.c_uint32, ctypes.c_void_p,
                                       ctypes.POINTER(WorldParams), ctypes.c_void_p, ctypes.c_void_p,
                                       ctypes.c_void_p, ctypes.c_void_p]

    def step(self, dt_s: float) -> None:
        """Advance every emulator by dt_s (a whole number of 0.5 ms ticks); updates ``wheels``."""
        ticks = round(dt_s * TICK_HZ)
        if abs(ticks - dt_s * TICK_HZ) > 1e-9:
            raise TargetError(f"fleet substep {dt_s} s is not a whole number of firmware ticks")
        if int(self._tx_len.max(initial=0)) > self.TX_STRIDE - 64 * ticks:
            raise TargetError("fleet output buffer full: call take_outputs() every step")
        self._lib.emu_step_fleet(self._emus, self._n, ticks, self._tx, self.TX_STRIDE,
                                 self._tx_len.ctypes.data, self.wheels.ctypes.data)

    def step_substeps(self, dt_s: float, substeps: int) -> np.ndarray:
        """``substeps`` calls of :meth:`step` in one C call: the wheels after each, a (substeps, cars, 4)
        array (a new one each call; ``wheels`` is left as after the last). The firmware never reads the
        world, so the world can integrate the step afterwards."""
        ticks = round(dt_s * TICK_HZ)
        if abs(ticks - dt_s * TICK_HZ) > 1e-9:
            raise TargetError(f"fleet substep {dt_s} s is not a whole number of firmware ticks")
        if max(self._tx_len.tolist()) > self.TX_STRIDE - 64 * ticks * substeps:
            raise TargetError("fleet output buffer full: call take_outputs() every step")
        out = np.empty((substeps, self._n, 4), np.float64)
        self._lib.emu_step_fleet_substeps(self._emus, self._n, ticks, substeps, self._tx, self.TX_STRIDE,
                                          self._tx_len_ptr, out.ctypes.data)
        self.wheels[:] = out[-1]
        return out

    def feed(self, chunks: list[bytes]) -> None:
        """Each emulator's host bytes (``chunks[i]`` for firmware i, in car order) into its receive queue
        in one C call: :meth:`EmulatedFirmware.feed` for the fleet (no pty), one call a step instead of
        one per frame."""
        lens = [len(c) for c in chunks]
        if len(lens) != self._n:
            raise TargetError(f"{len(lens)} byte chunks for {self._n} emulators")
        if not any(lens):
            return
        self._rx_len[:] = lens
        bad = self._lib.emu_feed_fleet(self._emus, self._n, b"".join(chunks), self._rx_len)
        for fw, n in zip(self.firmwares, lens, strict=True):
            fw._rx_total += n
        if bad:
            raise TargetError(f"emulator {bad - 1}: receive queue overflowed (64 KiB)")

    def world_stepper(self, dt_s: float, substeps: int, params: WorldParams, state: np.ndarray, wheels: np.ndarray,
                      poses: np.ndarray, wrapped: np.ndarray) -> Callable[[], int]:
        """A control step of firmware, bodies and batteries in one C call (``emu_step_world``, avr/world.c),
        its arrays checked and its arguments bound once (the fleet steps fifty times a simulated second):
        :meth:`step_substeps`, then each substep's unicycle step and battery drain for every car (the
        arithmetic of :mod:`sim_harness.world`, bit for bit), then each core's battery ADC set to its
        battery's voltage. ``state`` (cars, 8) is each car's [x, y, yaw, v, omega, odometer, drawn_mah,
        current_a], read and written; ``wheels`` (substeps, cars, 4) and ``poses`` (substeps, cars, 3: x,
        y, yaw) are filled (``self.wheels`` is not). A body whose heading leaves [-pi, pi] is left as it was
        with ``wrapped[i]`` 1 (numpy's arctan2, which wraps it, rounds unlike libm's): the returned function
        returns how many, for the caller."""
        ticks = round(dt_s * TICK_HZ)
        if abs(ticks - dt_s * TICK_HZ) > 1e-9:
            raise TargetError(f"fleet substep {dt_s} s is not a whole number of firmware ticks")
        n = self._n
        for a, shape, dtype in ((state, (n, 8), np.float64), (wheels, (substeps, n, 4), np.float64),
                                (poses, (substeps, n, 3), np.float64), (wrapped, (n,), np.uint8)):
            if a.shape != shape or a.dtype != dtype or not a.flags.c_contiguous:
                raise ValueError(f"world_stepper: an array of shape {a.shape} and {a.dtype}, want {shape} {dtype}")
        arrays = (params, state, wheels, poses, wrapped)  # kept alive with the function
        args = (self._emus, n, ticks, substeps, self._tx, self.TX_STRIDE, self._tx_len_ptr, ctypes.byref(params),
                state.ctypes.data, wheels.ctypes.data, poses.ctypes.data, wrapped.ctypes.data)
        room = self.TX_STRIDE - 64 * ticks * substeps
        step_world, tx_len = self._lib.emu_step_world, self._tx_len_c

        def step() -> int:
            if max(tx_len) > room:
                raise TargetError("fleet output buffer full: call take_outputs() every step")
            return step_world(*args) if arrays else 0

        return step

    def set_battery_fn(self) -> Callable[[int | None, float], None]:
        """``emu_set_battery(core, mv)`` itself, for a stepper that sets the whole fleet's battery every
        step (the cores are the fleet's ``_emu`` handles; no per-car lock: the fleet is lockstep)."""
        return self._lib.emu_set_battery

    def take_for_host(self, take_ack: Sequence[bool]) -> list[tuple[bytes, list[int] | None, int]]:
        """:meth:`take_outputs` for hosts in this process, through :class:`HostLines` (telemetry, and acks
        where ``take_ack[i]``, decoded in C). Use one of the two methods for a fleet, not both: the
        lines track where each host's decoder stands."""
        if self._host is None:
            self._host = HostLines(self._n, self._lib)
        out = self._host.split(ctypes.addressof(self._tx), self.TX_STRIDE, self._tx_len_ptr, take_ack)
        for fw, n in zip(self.firmwares, self._tx_len_c, strict=True):
            if not fw.use_pty:
                fw._tx_written += n
        ctypes.memset(self._tx_len_c, 0, ctypes.sizeof(self._tx_len_c))
        return out

    def take_outputs(self) -> list[bytes]:
        """Each car's bytes sent since the last call (in car order)."""
        out = []
        view, stride = self._tx_view, self.TX_STRIDE
        for i, (fw, n) in enumerate(zip(self.firmwares, self._tx_len.tolist(), strict=True)):
            out.append(view[i * stride:i * stride + n].tobytes() if n else b"")
            if not fw.use_pty:  # (a pty counts what it wrote, in send_to_host)
                fw._tx_written += n
        self._tx_len[:] = 0
        return out


class HostLines:
    """The host's end of ``n`` serial lines in this process (the in-process engine's links), in C
    (``emu_host_rx_fleet``, avr/host_rx.c): each line's bytes split at the delimiters, and every frame
    the Python decoder would turn into a Telemetry (and, where asked, an Ack) taken there, with the
    generated header's layout and ranges. The rest -- other messages, bad frames, oversize bytes -- is
    handed on in order for the line's :class:`protocol.serial.StreamDecoder`; a frame still incomplete
    at the end of a chunk is held until it is whole (at most one frame's bytes)."""

    def __init__(self, n: int, lib: ctypes.CDLL | None = None, stride: int = EmulatedFleet.TX_STRIDE) -> None:
        if lib is None:
            _, lib, _ = _load(Path(ZUMO_CORE_SO), Path(ZUMO_EMU_SO))
        self._lib, self._n, self._stride = lib, n, stride
        carry = MAX_ENCODED_FRAME_BYTES - 1  # a frame's bytes before its 0x00, at most
        self._rest_stride = stride + carry
        self._rest = (ctypes.c_uint8 * (n * self._rest_stride))()
        self._rest_view = memoryview(self._rest).cast("B")
        # ctypes arrays: read and written every step, where a numpy call costs more than the C work
        self._rest_len = (ctypes.c_uint32 * n)()
        self._carry = (ctypes.c_uint8 * (n * carry))()
        self._carry_len = (ctypes.c_uint32 * n)()
        self._pending = (ctypes.c_uint8 * n)()
        self._take_ack = (ctypes.c_uint8 * n)()
        self._telemetry = (ctypes.c_int64 * (n * 20))()
        self._taken = (ctypes.c_uint32 * (2 * n))()
        lib.emu_host_rx_fleet.restype = None
        lib.emu_host_rx_fleet.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_void_p, ctypes.c_uint32,
                                          ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                          ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_uint32,
                                          ctypes.c_void_p]
        self._args = (n, self._carry, self._carry_len, self._pending, self._take_ack, self._telemetry,
                      self._taken, self._rest, self._rest_stride, self._rest_len)

    def split(self, data: int, stride: int, lens: int,
              take_ack: Sequence[bool]) -> list[tuple[bytes, list[int] | None, int]]:
        """Line i's new bytes at address ``data + i * stride`` (their count: the uint32 at ``lens + 4 i``,
        at most the lines' stride); per line: (the bytes for its decoder, in order -- feed them first;
        the wire values of the newest telemetry taken, or None; how many frames were taken)."""
        if stride > self._stride:
            raise ValueError(f"a stride of {stride} bytes, the lines take {self._stride}")
        self._take_ack[:] = take_ack
        self._lib.emu_host_rx_fleet(data, stride, lens, *self._args)
        view, rs = self._rest_view, self._rest_stride
        tel, taken = self._telemetry, self._taken
        return [(view[i * rs:i * rs + r].tobytes() if r else b"", tel[20 * i:20 * i + 20] if taken[2 * i] else None,
                 taken[2 * i] + taken[2 * i + 1]) for i, r in enumerate(self._rest_len)]

    def split_bytes(self, chunks: Sequence[bytes],
                    take_ack: Sequence[bool]) -> list[tuple[bytes, list[int] | None, int]]:
        """:meth:`split` of one chunk of bytes per line (each at most the stride)."""
        if len(chunks) != self._n or any(len(c) > self._stride for c in chunks):
            raise ValueError(f"one chunk of at most {self._stride} bytes per line ({self._n} lines)")
        buf = ctypes.create_string_buffer(b"".join(c.ljust(self._stride, b"\x00") for c in chunks),
                                          self._n * self._stride)
        lens = (ctypes.c_uint32 * self._n)(*(len(c) for c in chunks))
        return self.split(ctypes.addressof(buf), self._stride, ctypes.addressof(lens), take_ack)
