"""The whole core (ctypes) closing the wheel loop around the motor model of
sim_harness/vehicle_model.toml: first-order, tau 35 ms, 0.72 m/s at duty 400 and 7.4 V,
stiction 15 mm/s, per-wheel gains 1.00 / 0.97, an ideal quadrature encoder.

The model's stiction wording ("|v_ss| below stiction gives no motion") is read two ways: as a
dead band, and as Coulomb friction that also subtracts 15 mm/s above it; the loop must meet
the spec with both.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

from protocol import serial
from protocol import serial_messages as sm

MODEL = tomllib.loads((Path(__file__).resolve().parents[2] / "sim_harness/vehicle_model.toml").read_text())
GEOM, MOTOR = MODEL["geometry"], MODEL["motor"]
MM_PER_COUNT = 2 * math.pi * GEOM["wheel_radius_m"] * 1000 / GEOM["counts_per_wheel_rev"]
DT = 1 / 2000


@dataclass
class Wheel:
    gain: float
    battery_mv: float
    coulomb: bool
    v: float = 0.0  # mm/s
    pos: float = 0.0  # mm

    def step(self, duty: int) -> int:
        vss = duty / 400 * self.battery_mv / MOTOR["nominal_battery_mv"] * MOTOR["free_speed_mps"] * 1000 * self.gain
        stiction = MOTOR["stiction_mps"] * 1000
        if abs(vss) < stiction:
            vss = 0.0
        elif self.coulomb:
            vss -= math.copysign(stiction, vss)
        sub = 10
        for _ in range(sub):
            self.v += (vss - self.v) / MOTOR["time_constant_s"] * (DT / sub)
            self.pos += self.v * (DT / sub)
        return math.floor(self.pos / MM_PER_COUNT)


def speeds_frame(seq: int, left: int, right: int) -> bytes:
    return serial.encode_frame(sm.SetWheelSpeeds(left_mmps=left, right_mmps=right), seq & 0xFF)


def run(core, target: tuple[int, int], seconds: float, wheels: tuple[Wheel, Wheel], log: list) -> None:
    """Command `target` every 100 ms (inside the 200 ms watchdog) and run the loop."""
    seq = 0
    for k in range(int(seconds * 2000)):
        if k % 200 == 0:
            core.send(speeds_frame(seq, *target))
            seq += 1
        left, right = core.pwm()
        core.enc_left = wheels[0].step(left)
        core.enc_right = wheels[1].step(right)
        core.battery_mv = int(wheels[0].battery_mv)
        core.tick()
        for d in core.frames():
            if d.msg.NAME == "telemetry":
                log.append(d.msg)
        log_v = (k * DT, wheels[0].v, wheels[1].v)
        log.append(log_v)


def step_numbers(log: list, target: float, index: int) -> dict[str, float]:
    samples = [(t, w[index]) for t, *w in (x for x in log if isinstance(x, tuple))]
    peak = max(v for _, v in samples)
    after = [v for t, v in samples if t >= 0.3]
    steady = [v for t, v in samples if t >= 0.6]
    return {
        "overshoot_pct": (peak - target) / target * 100,
        "worst_after_300ms_pct": max(abs(v - target) for v in after) / target * 100,
        "steady_error_pct": (sum(steady) / len(steady) - target) / target * 100,
    }


@pytest.mark.parametrize("coulomb", [False, True], ids=["deadband", "coulomb"])
@pytest.mark.parametrize("battery_mv", [7400, 8200, 6600])
def test_that_both_wheels_step_to_300_mmps_within_spec(make_core, battery_mv, coulomb) -> None:
    core = make_core()
    wheels = (Wheel(MOTOR["left_gain"], battery_mv, coulomb), Wheel(MOTOR["right_gain"], battery_mv, coulomb))
    log: list = []

    run(core, (300, 300), 1.2, wheels, log)

    for index in (0, 1):
        n = step_numbers(log, 300, index)
        print(f"battery {battery_mv} mV, {'coulomb' if coulomb else 'deadband'}, wheel {index}: {n}")
        assert n["overshoot_pct"] < 15
        assert n["worst_after_300ms_pct"] < 5
        assert abs(n["steady_error_pct"]) < 2


def test_that_telemetry_speed_averages_to_the_target(make_core) -> None:
    core = make_core()
    wheels = (Wheel(MOTOR["left_gain"], 7400, False), Wheel(MOTOR["right_gain"], 7400, False))
    log: list = []

    run(core, (300, -300), 2.0, wheels, log)

    tele = [m for m in log if not isinstance(m, tuple) and m.fw_time_ms >= 600]
    mean_left = sum(m.speed_left_mmps for m in tele) / len(tele)
    mean_right = sum(m.speed_right_mmps for m in tele) / len(tele)
    assert len(tele) >= 60  # 50 Hz for 1.4 s
    assert abs(mean_left - 300) < 6
    assert abs(mean_right + 300) < 6
    assert all(m.target_left_mmps == 300 and m.target_right_mmps == -300 for m in tele)
    assert all(m.status_flags & 0x0002 for m in tele)  # motors_enabled
    assert abs(tele[-1].enc_left - wheels[0].pos / MM_PER_COUNT) <= 1


def test_that_saturation_does_not_wind_up_through_the_core(make_core) -> None:
    core = make_core()
    wheels = (Wheel(MOTOR["left_gain"], 7400, False), Wheel(MOTOR["right_gain"], 7400, False))
    log: list = []
    run(core, (800, 800), 2.0, wheels, log)
    saturated = core.pwm()
    log.clear()

    run(core, (300, 300), 1.0, wheels, log)

    assert saturated == (400, 400)
    for index in (0, 1):
        samples = [x[1 + index] for x in log if isinstance(x, tuple)]
        late = [x[1 + index] for x in log if isinstance(x, tuple) and x[0] >= 0.3]
        assert min(samples) > 300 * 0.85
        assert max(abs(v - 300) for v in late) < 300 * 0.05
