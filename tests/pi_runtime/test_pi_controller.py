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


def _queue(t: float, seq: int, *cars: str) -> z.QueueSnapshot:
    entries = tuple(z.QueueEntry(c, i + 1, 1, "main", t) for i, c in enumerate(cars))
    return z.QueueSnapshot("merge", t, seq, entries)


def test_that_a_snapshot_from_the_far_future_is_rejected_and_real_ones_keep_coming() -> None:
    car = CarController(CFG)
    car.tick(CarInputs(1.0, LINK, queues=[_queue(1.0, 5, "c1")]))
    forged = _queue(1e9, 10**9, "x9", "c1")  # one forged snapshot: seq 1e9 from the year 2001 + 31 years
    car.tick(CarInputs(1.02, LINK, queues=[forged]))
    assert car.queues["merge"].seq == 5 and car.counters["queue_from_future"] == 1
    car.tick(CarInputs(1.1, LINK, queues=[_queue(1.1, 6, "c1", "c2")]))
    assert [e.car_id for e in car.queues["merge"].entries] == ["c1", "c2"]


def test_that_a_restarted_mainframe_whose_seq_starts_again_is_followed() -> None:
    car = CarController(CFG)
    car.tick(CarInputs(5.0, LINK, queues=[_queue(5.0, 900, "c1")]))
    car.tick(CarInputs(5.5, LINK, queues=[_queue(5.5, 1, "c2", "c1")]))  # newer time, seq reset
    assert car.queues["merge"].seq == 1


def test_that_a_pose_and_an_info_set_from_the_future_are_rejected_so_staleness_still_works() -> None:
    car = CarController(CFG)
    t = 0.02
    car.tick(CarInputs(t, LINK, poses=[pose(t)], fleet=[z.FleetCommand("start", 0.0)]))
    assert car.state == "running"
    future = z.InfoSet("c2", 1e6, "secondary", 0, "merge", "control", 0.1, 0.2, 1, 2, 0.0, 0.0, 0.0)
    car.tick(CarInputs(t + 0.02, LINK, poses=[pose(1e9)], infos=[future]))  # a pose that would never age
    assert car.counters["pose_from_future"] == 1 and car.counters["info_from_future"] == 1
    for k in range(100):
        car.tick(CarInputs(t + 0.04 + 0.02 * k, LINK))
    assert car.state == "stopped" and car.stop_reason == "pose stale"


def test_that_telemetry_reports_the_compute_time_percentiles_of_the_last_500_ticks() -> None:
    clock = iter(range(10**6))
    times: list[float] = []

    def perf() -> float:  # each tick takes (k * 37 mod 1000) us: not in order, so the sort matters
        k = next(clock)
        if k % 2 == 0:
            times.append(((k // 2) * 37 % 1000) * 1e-6)
            return 0.0
        return times[-1]

    car = CarController(CFG, perf_counter=perf)
    for k in range(700):
        car.tick(CarInputs(0.02 * (k + 1), LINK))
    recent = sorted(times[-500:])
    tel = car.telemetry(14.0)
    assert tel.counters["tick_compute_us_p50"] == round(1e6 * recent[250])
    assert tel.counters["tick_compute_us_p99"] == round(1e6 * recent[495])
    assert list(car.compute_times_s) == times[-500:]
