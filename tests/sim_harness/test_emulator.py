"""The ctypes emulator and both targets' real-time mode, agreement with simavr, and its cost per car."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import serial

from protocol import serial as ps
from protocol import serial_messages as sm
from sim_harness.firmware import EmulatedFirmware, EmulatedFleet
from sim_harness.link import FrameLink
from sim_harness.simavr import SimavrTarget
from sim_harness.target import FirmwareTarget, GroundTruth
from sim_harness.vehicle_model import MotorModel, load_vehicle_model


def _wait_frame(ser: serial.Serial, cls: type, timeout_s: float = 5.0) -> object:
    dec = ps.StreamDecoder()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for d in dec.feed(ser.read(64)):
            if isinstance(d.msg, cls):
                return d.msg
    raise AssertionError(f"no {cls.__name__}")


def _check_realtime(t: FirmwareTarget) -> None:
    with serial.Serial(t.port, 250_000, timeout=0.2) as ser:
        t0 = time.monotonic()
        g0 = t.ground_truth()
        first = _wait_frame(ser, sm.Telemetry)
        last = first
        while last.fw_time_ms < first.fw_time_ms + 300:  # type: ignore[attr-defined]
            last = _wait_frame(ser, sm.Telemetry)
        wall = time.monotonic() - t0
        sim = t.ground_truth().t_s - g0.t_s
    # paced: never ahead of the wall clock (an unpaced target runs ahead whenever the CPU is free). Keeping
    # up is a speed, which depends on the machine's load: bench/simulation.py measures it, not a test
    assert 0.25 < sim < 1.5 * wall + 0.05, (sim, wall)


def test_that_simavr_runs_in_real_time() -> None:
    with SimavrTarget(realtime=True) as t:
        assert not t.lockstep
        _check_realtime(t)


def test_that_both_targets_satisfy_the_protocol() -> None:
    assert isinstance(EmulatedFirmware(), FirmwareTarget)
    assert isinstance(SimavrTarget(), FirmwareTarget)


def test_that_the_emulator_runs_in_real_time() -> None:
    with EmulatedFirmware(realtime=True) as t:
        _check_realtime(t)


def _drive(t: FirmwareTarget, left: int, right: int, seconds: float) -> GroundTruth:
    with FrameLink(t) as link:
        link.step(0.01)
        for _ in range(int(seconds / 0.05)):
            link.send(sm.SetWheelSpeeds(left, right))
            link.step(0.05)
        assert link.gt is not None
        return link.gt


def test_that_emulator_and_simavr_agree_on_the_motion() -> None:
    with EmulatedFirmware() as emu, SimavrTarget() as avr:
        a, b = _drive(emu, 250, -150, 1.0), _drive(avr, 250, -150, 1.0)
    assert a.speed_mps == pytest.approx(b.speed_mps, abs=0.01)
    assert a.angle_rad == pytest.approx(b.angle_rad, rel=0.03)


def test_that_35_emulated_cars_cost_little() -> None:
    cars = [EmulatedFirmware() for _ in range(35)]
    links = []
    try:
        for c in cars:
            c.start()
            links.append(FrameLink(c))
        t0 = time.process_time()
        sim_s = 2.0
        for _ in range(int(sim_s / 0.05)):  # the mainframe's 20 Hz loop
            for lk in links:
                lk.send(sm.SetWheelSpeeds(300, 300))
                lk.step(0.05)
        cost = (time.process_time() - t0) / (sim_s * len(cars))
        assert all(lk.gt is not None and lk.gt.speed_mps[0] > 0.25 for lk in links)
    finally:
        for lk in links:
            lk.close()
        for c in cars:
            c.stop()
    print(f"\nemulator: {cost * 1e3:.2f} ms CPU per car-second (35 cars in real time need < {2 / 35 * 1e3:.0f} ms)")
    assert cost < 0.010


def test_that_unit_mistakes_in_the_vehicle_model_are_caught() -> None:
    m = load_vehicle_model().left
    with pytest.raises(ValueError, match="mm/s"):
        MotorModel(720.0, m.time_constant_s, m.stiction_mps, m.nominal_battery_mv, m.gain)
    with pytest.raises(ValueError, match="ms"):
        MotorModel(m.free_speed_mps, 35.0, m.stiction_mps, m.nominal_battery_mv, m.gain)


def _fleet(n: int) -> tuple[list[EmulatedFirmware], EmulatedFleet]:
    fws = [EmulatedFirmware(pty=False) for _ in range(n)]
    for fw in fws:
        fw.start()
        fw.feed(ps.encode_frame(sm.RequestHello(), 1))
    return fws, EmulatedFleet(fws)


def test_that_a_fleet_step_of_many_substeps_is_the_substeps_one_by_one() -> None:
    # the in-process engine runs a control step's 20 firmware substeps in one C call
    (fws_a, a), (fws_b, b) = _fleet(3), _fleet(3)
    try:
        for k, fw in enumerate(fws_a + fws_b):
            fw.feed(ps.encode_frame(sm.SetWheelSpeeds(100 + 50 * (k % 3), 250 - 40 * (k % 3)), 2))
        for _ in range(10):
            wheels = a.step_substeps(0.001, 20)
            for k in range(20):
                b.step(0.001)
                assert np.array_equal(wheels[k], b.wheels)
            assert np.array_equal(a.wheels, b.wheels)
            assert a.take_outputs() == b.take_outputs()
        assert wheels[-1, 0, 0] > 0.05  # the wheels did turn
    finally:
        for fw in fws_a + fws_b:
            fw.stop()


def test_that_the_fleet_stepper_moves_bodies_batteries_and_pty_bytes_as_the_per_car_loop() -> None:
    """The full-stack engine's world: FleetStepper (one C call, array kinematics) against each
    car's emulator, body and battery stepped substep by substep, over real pseudo-terminals."""
    import os

    from sim_harness.stepper import FleetStepper
    from sim_harness.world import Battery, BatteryParams, Body, MocapParams, VirtualMocap

    track_m, substeps = load_vehicle_model().track_m, 20

    def world(n: int) -> tuple[list[EmulatedFirmware], list[Body], list[Battery], VirtualMocap]:
        fws = [EmulatedFirmware() for _ in range(n)]
        for k, fw in enumerate(fws):
            fw.start()
            # what a car writes: request_hello, then wheel targets (the host side of the pty)
            host = os.open(fw.port, os.O_RDWR | os.O_NOCTTY)
            os.write(host, ps.encode_frame(sm.RequestHello(), 1)
                     + ps.encode_frame(sm.SetWheelSpeeds(100 + 50 * k, 250 - 40 * k), 2))
            os.close(host)
        return (fws, [Body(0.1 * k, 0.0, 0.3 * k) for k in range(n)], [Battery(BatteryParams.load()) for _ in fws],
                VirtualMocap(MocapParams(), np.random.default_rng(7)))

    fws_a, bodies_a, bat_a, mocap_a = world(3)
    fws_b, bodies_b, bat_b, mocap_b = world(3)
    stepper = FleetStepper(fws_a, bodies_a, bat_a, track_m, 0.001)
    try:
        for step in range(15):
            for fw in fws_a:
                fw.take_host_bytes(fw.rx_total)
            for fw, data in zip(fws_a, stepper.step(step * 0.02, substeps, mocap_a), strict=True):
                fw.send_to_host(data)
            for k in range(substeps):
                for fw, body, bat in zip(fws_b, bodies_b, bat_b, strict=True):
                    gt = fw.step(0.001)
                    body.integrate(gt.speed_mps[0], gt.speed_mps[1], track_m, 0.001)
                    bat.step(gt.pwm, gt.speed_mps, 0.001)
                mocap_b.capture(step * 0.02 + (k + 1) * 0.001, bodies_b)
            for fw, bat in zip(fws_b, bat_b, strict=True):
                fw.set_battery_mv(bat.voltage_mv)
        assert bodies_a == bodies_b and bodies_a[2].odometer_m > 0.01  # bit for bit, and they did move
        assert [(b.drawn_mah, b.current_a) for b in bat_a] == [(b.drawn_mah, b.current_a) for b in bat_b]
        assert mocap_a.deliver(1.0) == mocap_b.deliver(1.0)
        assert [fw.ground_truth().tx_bytes for fw in fws_a] == [fw.ground_truth().tx_bytes for fw in fws_b]
        assert all(fw.ground_truth().rx_bytes > 0 for fw in fws_a)
        assert [fw.ground_truth().battery_mv for fw in fws_a] == [b.voltage_mv for b in bat_a]
    finally:
        for fw in fws_a + fws_b:
            fw.stop()


def test_that_the_firmware_reads_the_world_battery_and_flags_it_low() -> None:
    """Battery in the loop: the charge the world drew and its sag under load are what the
    firmware's ADC reads; a nearly empty battery sags below LOW_BATTERY (6400 mV) while the
    motors pull away, which the firmware flags in its telemetry; a fresh one never does."""
    from sim_harness.stepper import FleetStepper
    from sim_harness.world import Battery, BatteryParams, Body

    params = BatteryParams.load()
    fws = [EmulatedFirmware(pty=False) for _ in range(2)]
    full, low = Battery(params), Battery(params, drawn_mah=0.97 * params.capacity_mah)
    try:
        for fw in fws:
            fw.start()
            fw.feed(ps.encode_frame(sm.RequestHello(), 1))
        stepper = FleetStepper(fws, [Body(0.0, 0.0, 0.0), Body(1.0, 0.0, 0.0)], [full, low],
                               load_vehicle_model().track_m, 0.001)
        decoders = [ps.StreamDecoder() for _ in fws]
        flags: list[set[int]] = [set(), set()]
        lowest_mv = [math.inf, math.inf]
        for step in range(50):
            for fw in fws:  # full speed ahead, re-armed every step (the command watchdog)
                fw.feed(ps.encode_frame(sm.SetWheelSpeeds(600, 600), 2 + step))
            for k, data in enumerate(stepper.step(step * 0.02, 20)):
                lowest_mv[k] = min(lowest_mv[k], fws[k].ground_truth().battery_mv)
                for frame in decoders[k].feed(data):
                    if isinstance(frame.msg, sm.Telemetry):
                        flags[k].add(frame.msg.status_flags & sm.STATUS_LOW_BATTERY)
            assert [fw.ground_truth().battery_mv for fw in fws] == [full.voltage_mv, low.voltage_mv]
        assert lowest_mv[0] > 7500 and lowest_mv[1] < 6400
        assert flags[0] == {0} and sm.STATUS_LOW_BATTERY in flags[1]
    finally:
        for fw in fws:
            fw.stop()
