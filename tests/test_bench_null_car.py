"""bench.null_car: the floor the runtime_floor benchmark measures is a car's I/O at the contract's rates."""

from __future__ import annotations

import pytest

from bench.null_car import RATE_HZ, run_floor


@pytest.mark.timeout(60)
def test_that_the_null_car_takes_a_cars_samples_and_serial_frames_and_reports_its_cpu() -> None:
    r = run_floor(duration_s=2.0, warmup_s=1.0)
    # a tick of 50: 2 poses, the queue, 5 information sets (and the digest at 2 Hz) -> ~400 samples a second
    assert 300 <= r["samples_per_s"] <= 480
    # the firmware's telemetry and ack, every tick, read by the null car
    assert r["serial_bytes_per_s"] > 0.5 * RATE_HZ * 40
    assert r["ticks"] >= 0.8 * RATE_HZ * 2.0
    assert r["cpu_per_wall_s"] > 0 and r["wakeups_per_s_by_thread"]["main"] >= 0.8 * RATE_HZ
    assert set(r["cpu_per_wall_s_by_thread"]) == {"main", "zenoh", "other"}
