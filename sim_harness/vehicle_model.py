"""Typed access to ``vehicle_model.toml``, the one source of truth for the simulated car.

The simavr target gets these numbers as command-line arguments and the emulator as a C struct,
so every consumer reads the same file instead of re-typing constants.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

DEFAULT_PATH = Path(__file__).resolve().parent / "vehicle_model.toml"


@dataclass(frozen=True)
class MotorModel:
    """One wheel's first-order motor model (see the [motor] table for the equations)."""

    free_speed_mps: float
    time_constant_s: float
    stiction_mps: float
    nominal_battery_mv: float
    gain: float

    def __post_init__(self) -> None:
        if not 0.05 < self.free_speed_mps < 5.0:
            raise ValueError(f"free_speed_mps={self.free_speed_mps}: expected m/s (about 0.7), not mm/s")
        if not 0.0 < self.time_constant_s < 1.0:
            raise ValueError(f"time_constant_s={self.time_constant_s}: expected seconds (about 0.035), not ms")
        if not 1000.0 < self.nominal_battery_mv < 20000.0:
            raise ValueError(f"nominal_battery_mv={self.nominal_battery_mv}: expected millivolts (about 7400)")
        if not 0.5 < self.gain < 1.5:
            raise ValueError(f"gain={self.gain}: a per-wheel variation near 1.0")


@dataclass(frozen=True)
class VehicleModel:
    """The parts of vehicle_model.toml the firmware-in-the-loop targets need."""

    wheel_radius_m: float
    track_m: float
    counts_per_wheel_rev: float
    left: MotorModel
    right: MotorModel
    battery_mv: float
    body_length_m: float = 0.13  # the footprint (collisions are overlapping footprints)
    body_width_m: float = 0.105

    def __post_init__(self) -> None:
        if not 0.001 < self.wheel_radius_m < 0.2:
            raise ValueError(f"wheel_radius_m={self.wheel_radius_m}: expected metres (0.016), not mm")

    @property
    def metres_per_count(self) -> float:
        return 2.0 * math.pi * self.wheel_radius_m / self.counts_per_wheel_rev

    def sim_args(self) -> list[str]:
        """Command-line arguments of sim_harness/avr/build/zumo_sim for this model."""
        m = self.left
        return [
            "--free-speed", repr(m.free_speed_mps), "--tau", repr(m.time_constant_s),
            "--stiction", repr(m.stiction_mps), "--nominal-mv", repr(m.nominal_battery_mv),
            "--left-gain", repr(self.left.gain), "--right-gain", repr(self.right.gain),
            "--wheel-radius", repr(self.wheel_radius_m), "--counts-per-rev", repr(self.counts_per_wheel_rev),
            "--battery-mv", repr(self.battery_mv),
        ]


def load_vehicle_model(path: Path | str | None = None) -> VehicleModel:
    """Read vehicle_model.toml (the packaged one by default)."""
    data = tomllib.loads(Path(path or DEFAULT_PATH).read_text())
    g, m = data["geometry"], data["motor"]

    def motor(gain_key: str) -> MotorModel:
        return MotorModel(
            free_speed_mps=float(m["free_speed_mps"]),
            time_constant_s=float(m["time_constant_s"]),
            stiction_mps=float(m["stiction_mps"]),
            nominal_battery_mv=float(m["nominal_battery_mv"]),
            gain=float(m.get(gain_key, 1.0)),
        )

    return VehicleModel(
        wheel_radius_m=float(g["wheel_radius_m"]),
        track_m=float(g["track_m"]),
        counts_per_wheel_rev=float(g["counts_per_wheel_rev"]),
        left=motor("left_gain"),
        right=motor("right_gain"),
        battery_mv=float(m["nominal_battery_mv"]),
        body_length_m=float(g["body_length_m"]),
        body_width_m=float(g["body_width_m"]),
    )
