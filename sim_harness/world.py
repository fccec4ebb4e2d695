"""The world simulator: differential-drive bodies, a virtual motion capture, battery models.

The bodies are integrated at 1 kHz (or faster) from the wheel surface speeds of each car's
firmware target — the motor model inside the emulator or simavr — so the only way a car moves
is through its firmware. The virtual motion capture samples the bodies at its own rate with
Gaussian noise and a fixed latency, like a Vicon system seen through a network.
Everything random comes from one seeded ``numpy.random.Generator``: a seed fixes a run.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.citymap import wrap_angle

VEHICLE_MODEL = Path(__file__).resolve().parent / "vehicle_model.toml"


@dataclass
class Body:
    """Planar pose of one car; ``integrate`` is the exact unicycle step for constant wheel speeds."""

    x_m: float
    y_m: float
    yaw_rad: float
    v_mps: float = 0.0
    omega_radps: float = 0.0
    odometer_m: float = 0.0

    def integrate(self, v_left_mps: float, v_right_mps: float, track_m: float, dt_s: float) -> None:
        x, y, yaw, v, w = unicycle_step(self.x_m, self.y_m, self.yaw_rad, v_left_mps, v_right_mps, track_m, dt_s)
        self.x_m, self.y_m, self.yaw_rad = float(x), float(y), float(yaw)
        self.v_mps, self.omega_radps = float(v), float(w)
        self.odometer_m += abs(self.v_mps) * dt_s


def unicycle_step(x_m: Any, y_m: Any, yaw_rad: Any, v_left_mps: Any, v_right_mps: Any, track_m: float,
                  dt_s: float) -> tuple[Any, Any, Any, Any, Any]:
    """The exact unicycle step for constant wheel speeds, for one body (floats) or a fleet (arrays):
    the one kinematics of both engines (:func:`unicycle_steps` runs it for many substeps at once).
    Returns (x, y, yaw, v, omega)."""
    # kinematics with the track width (REFERENCE §1 erratum): v = (vR + vL)/2, w = (vR - vL)/d
    v = 0.5 * (np.asarray(v_left_mps) + v_right_mps)
    w = (np.asarray(v_right_mps) - v_left_mps) / track_m
    yaw1 = yaw_rad + w * dt_s
    s1, c1 = np.sin(yaw1), np.cos(yaw1)
    dx, dy = _unicycle_increments(v, w, np.sin(yaw_rad), np.cos(yaw_rad), s1, c1, dt_s)
    return x_m + dx, y_m + dy, np.arctan2(s1, c1), v, w


def unicycle_steps(x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray, v_left_mps: np.ndarray,
                   v_right_mps: np.ndarray, track_m: float, dt_s: float) -> tuple[np.ndarray, ...]:
    """K consecutive :func:`unicycle_step` calls for a fleet of n bodies, the wheel speeds given as
    (K, n) arrays; returns (x, y, yaw, v, omega), each (K, n): the state after every substep.

    The same arithmetic, elementwise and in the same order, so the results are bit-identical
    to the loop; only the heading recursion runs substep by substep, the rest is done for all
    K substeps in one numpy call each (the in-process engine integrates 20 substeps per step)."""
    v = 0.5 * (v_left_mps + v_right_mps)
    w = (v_right_mps - v_left_mps) / track_m
    wdt = w * dt_s
    yaw = np.empty((v.shape[0] + 1, *v.shape[1:]))
    yaw[0] = yaw_rad
    yaw1, s1, c1 = np.empty_like(v), np.empty_like(v), np.empty_like(v)
    for yaw_k, wdt_k, yaw1_k, s1_k, c1_k, yaw_next in zip(yaw[:-1], wdt, yaw1, s1, c1, yaw[1:], strict=True):
        np.add(yaw_k, wdt_k, out=yaw1_k)
        np.sin(yaw1_k, out=s1_k)
        np.cos(yaw1_k, out=c1_k)
        np.arctan2(s1_k, c1_k, out=yaw_next)
    dx, dy = _unicycle_increments(v, w, np.sin(yaw[:-1]), np.cos(yaw[:-1]), s1, c1, dt_s)
    # x_k+1 = x_k + dx_k: add.accumulate adds strictly in order (no pairwise summation)
    x = np.add.accumulate(np.concatenate([np.asarray(x_m, float)[None], dx]), axis=0)[1:]
    y = np.add.accumulate(np.concatenate([np.asarray(y_m, float)[None], dy]), axis=0)[1:]
    return x, y, yaw[1:], v, w


def _unicycle_increments(v: Any, w: Any, s0: Any, c0: Any, s1: Any, c1: Any, dt_s: float) -> tuple[Any, Any]:
    """(dx, dy) of one exact unicycle step from the sines/cosines of the headings before (s0, c0)
    and after (s1, c1): a straight line when |omega| is ~0, else the arc."""
    straight = np.abs(w) < 1e-9
    safe_w = np.where(straight, 1.0, w)
    dx = np.where(straight, v * dt_s * c0, v / safe_w * (s1 - s0))
    dy = np.where(straight, v * dt_s * s0, -(v / safe_w * (c1 - c0)))
    return dx, dy


@dataclass(frozen=True)
class BatteryParams:
    capacity_mah: float
    full_mv: float
    empty_mv: float
    electronics_current_a: float
    motor_free_current_a: float
    motor_stall_current_a: float
    internal_resistance_ohm: float
    free_speed_mps: float

    @classmethod
    def load(cls, path: Path = VEHICLE_MODEL) -> BatteryParams:
        data = tomllib.loads(path.read_text())
        b = data["battery"]
        return cls(float(b["capacity_mah"]), float(b["full_mv"]), float(b["empty_mv"]),
                   float(b["electronics_current_a"]), float(b["motor_free_current_a"]),
                   float(b["motor_stall_current_a"]), float(b["internal_resistance_ohm"]),
                   float(data["motor"]["free_speed_mps"]))


@dataclass
class Battery:
    """Coulomb-counting Li-Po model for the state-of-charge figures (seed §IV).

    A DC motor driven at duty fraction D while turning at speed v draws roughly
    I = D·(I_free + (I_stall − I_free)·max(0, 1 − |v|/(D·v_free))) — all stall current when
    held still (stop-and-go costs), only free-run current when cruising unloaded.
    """

    params: BatteryParams
    drawn_mah: float = 0.0
    current_a: float = 0.0

    def motor_current_a(self, duty: float, speed_mps: float) -> float:
        return float(motor_currents_a(self.params, np.asarray(duty, float), np.asarray(speed_mps, float)))

    def step(self, pwm: tuple[int, int], speeds_mps: tuple[float, float], dt_s: float) -> None:
        self.current_a = float(battery_current_a(self.params, np.asarray(pwm, float), np.asarray(speeds_mps, float)))
        self.drawn_mah += self.current_a * dt_s / 3.6

    @property
    def soc(self) -> float:
        return max(0.0, 1.0 - self.drawn_mah / self.params.capacity_mah)

    @property
    def voltage_mv(self) -> float:
        p = self.params
        return p.empty_mv + (p.full_mv - p.empty_mv) * self.soc - 1000.0 * self.current_a * p.internal_resistance_ohm


def motor_currents_a(p: BatteryParams, duty: np.ndarray, speed_mps: np.ndarray) -> np.ndarray:
    """Current of motors at duty (-400..400) turning at speed (see :class:`Battery`), elementwise."""
    d = np.minimum(np.abs(duty) / 400.0, 1.0)
    slip = np.maximum(0.0, 1.0 - np.abs(speed_mps) / np.maximum(d * p.free_speed_mps, 1e-12))
    return np.where(d > 0.0, d * (p.motor_free_current_a + (p.motor_stall_current_a - p.motor_free_current_a) * slip),
                    0.0)


def battery_current_a(p: BatteryParams, pwm: np.ndarray, speeds_mps: np.ndarray) -> np.ndarray:
    """A car's current: electronics plus both motors; ``pwm``/``speeds_mps`` are (..., 2) arrays."""
    return p.electronics_current_a + motor_currents_a(p, pwm, speeds_mps).sum(axis=-1)


def drawn_after_substeps(p: BatteryParams, drawn_mah: np.ndarray, pwm: np.ndarray, speeds_mps: np.ndarray,
                         dt_s: float) -> np.ndarray:
    """Charge drawn after K substeps of dt_s, ``pwm``/``speeds_mps`` (K, n, 2): the same sum as K calls
    of ``drawn += battery_current_a(...) * dt_s / 3.6`` (added in order), in a few numpy calls."""
    inc = battery_current_a(p, pwm, speeds_mps) * dt_s / 3.6
    return np.add.accumulate(np.concatenate([np.asarray(drawn_mah, float)[None], inc]), axis=0)[-1]


@dataclass(frozen=True)
class MocapParams:
    rate_hz: float = 100.0
    noise_pos_m: float = 0.001
    noise_yaw_rad: float = math.radians(0.5)
    latency_s: float = 0.005

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 1000.0:
            raise ValueError(f"mocap.rate_hz must be in [1, 1000], got {self.rate_hz}")
        if not 0.0 <= self.noise_pos_m < 0.1:
            raise ValueError(f"mocap.noise_pos_m={self.noise_pos_m}: metres (did you pass millimetres?)")
        if not 0.0 <= self.noise_yaw_rad < 0.5:
            raise ValueError(f"mocap.noise_yaw_rad={self.noise_yaw_rad}: radians (did you pass degrees?)")
        if not 0.0 <= self.latency_s < 1.0:
            raise ValueError(f"mocap.latency_s={self.latency_s}: seconds (did you pass milliseconds?)")


@dataclass(frozen=True)
class MocapFrame:
    car_index: int
    t_capture_s: float
    x_m: float
    y_m: float
    yaw_rad: float


@dataclass
class VirtualMocap:
    """Samples every body at ``rate_hz``; a frame captured at t is delivered at t + latency."""

    params: MocapParams
    rng: np.random.Generator
    _next_capture_s: float = 0.0
    _pending: list[MocapFrame] = field(default_factory=list)

    def due(self, t_s: float) -> bool:
        """A frame is to be captured at or before t_s (call :meth:`capture` then)."""
        return self._next_capture_s <= t_s + 1e-12

    def capture(self, t_s: float, bodies: list[Body]) -> None:
        """Call at every integration substep: takes the frames whose capture time has come."""
        pos, yaw = self.params.noise_pos_m, self.params.noise_yaw_rad
        while self._next_capture_s <= t_s + 1e-12:
            tc = self._next_capture_s
            # one draw for all bodies: the same stream as three normals per body, in body order
            noise = self.rng.normal(0.0, 1.0, (len(bodies), 3)).tolist()
            for i, (b, (nx, ny, nyaw)) in enumerate(zip(bodies, noise, strict=True)):
                self._pending.append(MocapFrame(i, tc, b.x_m + nx * pos, b.y_m + ny * pos,
                                                wrap_angle(b.yaw_rad + nyaw * yaw)))
            self._next_capture_s = round((tc + 1.0 / self.params.rate_hz) * 1e9) / 1e9

    def deliver(self, t_s: float) -> list[MocapFrame]:
        """Frames that have reached the mainframe by time t_s (capture + latency <= t_s)."""
        ready = [f for f in self._pending if f.t_capture_s + self.params.latency_s <= t_s + 1e-12]
        self._pending = [f for f in self._pending if f.t_capture_s + self.params.latency_s > t_s + 1e-12]
        return ready
