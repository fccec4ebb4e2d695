"""CarController alone: typed inputs in, typed outputs out, no I/O (what both engines run)."""

from __future__ import annotations

import math

from pi_runtime.config import config_from_dict
from pi_runtime.controller import CarController, CarInputs, FirmwareStatus
from protocol import zenoh_v1 as z
from protocol.citymap import load_map
from protocol.serial_messages import SetWheelSpeeds, Stop, Telemetry

CFG = config_from_dict({"id": "c1", "map": {"road": "main", "start_station_m": 0.0}})
LINK = FirmwareStatus(Telemetry(fw_time_ms=0, battery_mv=7400), link_ok=True, fw_version="0.1.0")


def pose(t: float, s: float = 0.0) -> z.Pose:
    p = load_map("merge").road("main").point_at(s)
    return z.Pose("c1", t, p.x_m, p.y_m, math.atan2(math.sin(p.heading_rad), math.cos(p.heading_rad)))


def test_that_a_start_needs_a_fresh_pose_and_link_and_then_commands_the_wheels() -> None:
    car = CarController(CFG)
    out = car.tick(CarInputs(0.02, FirmwareStatus(), poses=[pose(0.02)], fleet=[z.FleetCommand("start", 0.0)]))
    assert out.state == "idle" and out.command is None and "firmware link down" in car.stop_reason
    assert out.info is not None and out.info.car_id == "c1"  # Y_i is an output (1 Hz outside a zone)
    out = car.tick(CarInputs(0.04, LINK, poses=[pose(0.04)], fleet=[z.FleetCommand("start", 0.0)]))
    assert out.state == "running" and isinstance(out.command, SetWheelSpeeds)


def test_that_a_stale_pose_brakes_to_a_stop_and_the_output_is_stop() -> None:
    car = CarController(CFG)
    t = 0.02
    car.tick(CarInputs(t, LINK, poses=[pose(t)], fleet=[z.FleetCommand("start", 0.0)]))
    commands = []
    for _ in range(100):  # no more poses: stale after 0.2 s, then the virtual robot brakes at u_min
        t += 0.02
        commands.append(car.tick(CarInputs(t, LINK)).command)
    assert car.state == "stopped" and car.stop_reason == "pose stale"
    assert isinstance(commands[-1], Stop) or any(isinstance(c, Stop) for c in commands)


def test_that_an_incompatible_firmware_is_a_fault_no_start_clears() -> None:
    car = CarController(CFG)
    bad = FirmwareStatus(None, link_ok=False, incompatible="incompatible firmware: serial protocol v9")
    out = car.tick(CarInputs(0.02, bad, poses=[pose(0.02)]))
    assert out.state == "fault" and isinstance(out.command, Stop)
    out = car.tick(CarInputs(0.04, LINK, poses=[pose(0.04)], fleet=[z.FleetCommand("start", 0.0)]))
    assert out.state == "fault" and car.counters["start_refused"] == 1
