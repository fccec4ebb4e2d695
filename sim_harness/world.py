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
    the one kinematics of both engines. Returns (x, y, yaw, v, omega)."""
    # kinematics with the track width (REFERENCE §1 erratum): v = (vR + vL)/2, w = (vR - vL)/d
    v = 0.5 * (np.asarray(v_left_mps) + v_right_mps)
    w = (np.asarray(v_right_mps) - v_left_mps) / track_m
    yaw1 = yaw_rad + w * dt_s
    straight = np.abs(w) < 1e-9
    safe_w = np.where(straight, 1.0, w)
    x = np.where(straight, x_m + v * dt_s * np.cos(yaw_rad), x_m + v / safe_w * (np.sin(yaw1) - np.sin(yaw_rad)))
    y = np.where(straight, y_m + v * dt_s * np.sin(yaw_rad), y_m - v / safe_w * (np.cos(yaw1) - np.cos(yaw_rad)))
    yaw = np.arctan2(np.sin(yaw1), np.cos(yaw1))
    return x, y, yaw, v, w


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
        while self._next_capture_s <= t_s + 1e-12:
            tc = self._next_capture_s
            for i, b in enumerate(bodies):
                nx, ny, nyaw = self.rng.normal(0.0, 1.0, 3)
                self._pending.append(MocapFrame(
                    i, tc, b.x_m + nx * self.params.noise_pos_m, b.y_m + ny * self.params.noise_pos_m,
                    wrap_angle(b.yaw_rad + nyaw * self.params.noise_yaw_rad)))
            self._next_capture_s = round((tc + 1.0 / self.params.rate_hz) * 1e9) / 1e9

    def deliver(self, t_s: float) -> list[MocapFrame]:
        """Frames that have reached the mainframe by time t_s (capture + latency <= t_s)."""
        ready = [f for f in self._pending if f.t_capture_s + self.params.latency_s <= t_s + 1e-12]
        self._pending = [f for f in self._pending if f.t_capture_s + self.params.latency_s > t_s + 1e-12]
        return ready
