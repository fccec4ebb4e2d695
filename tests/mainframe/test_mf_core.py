"""The mainframe's pure core: a motion-capture body handed over as fields is the same as its Pose."""

from __future__ import annotations

import dataclasses
import math
import random

from mainframe.config import config_from_dict
from mainframe.core import CarCommand, MainframeCore, _stamped
from protocol.citymap import load_map
from protocol.zenoh_v1 import Pose


def _core() -> MainframeCore:
    cfg = config_from_dict({"map": "merge", "clock": "sim", "router": {"listen": ["tcp/127.0.0.1:0"]},
                            "poses": {"source": "sim"},
                            "coordinator": {"seed": 1, "roads": {"m1": "main", "s1": "secondary"}}})
    return MainframeCore(cfg, load_map("merge"))


def test_that_a_body_handed_over_as_fields_publishes_what_its_pose_publishes() -> None:
    a, b = _core(), _core()
    rng = random.Random(3)
    t = 0.0
    for step in range(1, 60):
        t = round(step * 0.02, 9)
        for car, (x0, y0) in (("m1", (0.2, 0.1)), ("s1", (0.5, -0.3))):
            for tc in (t - 0.015, t - 0.005):
                # a plausible track, a jump every 17 steps, a heading past pi now and then
                x = x0 + 0.2 * tc + (1.0 if step % 17 == 0 else 0.0)
                yaw = rng.uniform(-math.pi, math.pi) + (2 * math.pi if step % 11 == 0 else 0.0)
                a.on_pose(Pose(car, tc, x, y0, yaw, t_publish_s=t))
                b.on_mocap(car, tc, x, y0, yaw)
        out_a, out_b = a.step(t), b.step(t)
        assert out_a == out_b
    assert a.counters == b.counters
    assert a.counters["poses_flagged"] > 0  # the jumps were flagged


def test_that_a_stamped_pose_is_the_pose_with_its_publish_time() -> None:
    p = Pose("m1", 1.25, 0.5, -0.25, 3.0, valid=False, flags=("jump",))
    got = _stamped(p, 1.5)
    assert got == dataclasses.replace(p, t_publish_s=1.5)
    assert type(got) is Pose and p.t_publish_s == 0.0


def test_that_a_steps_captures_handed_over_at_once_publish_what_each_body_publishes() -> None:
    # the in-process engine hands a step's motion capture over in one call (on_mocap_captures)
    a, b = _core(), _core()
    rng = random.Random(5)
    cars = ["m1", "s1"]
    for step in range(1, 60):
        t = round(step * 0.02, 9)
        captures = []
        for tc in (t - 0.015, t - 0.005):
            rows = [[0.2 + 0.2 * tc + (1.0 if step % 13 == 0 and k == 1 else 0.0), 0.1 - 0.4 * k,
                     rng.uniform(-math.pi, math.pi) + (2 * math.pi if step % 7 == 0 else 0.0)] for k in range(2)]
            if step == 30:
                rows[0][0] = math.nan  # a missing body
            captures.append((tc, rows))
            for car, (x, y, yaw) in zip(cars, rows, strict=True):
                a.on_mocap(car, tc, x, y, yaw)
        b.on_mocap_captures(cars, captures)
        assert a.step(t) == b.step(t)
    assert a.counters == b.counters
    assert a.counters["poses_flagged"] > 0 and a.counters["poses_in"] == 2 * 2 * 59


def _core_with(**safety: object) -> MainframeCore:
    cfg = config_from_dict({"map": "merge", "clock": "sim", "router": {"listen": ["tcp/127.0.0.1:0"]},
                            "poses": {"source": "sim"}, "safety": safety,
                            "coordinator": {"seed": 1, "roads": {"m1": "main", "m2": "main"}}})
    return MainframeCore(cfg, load_map("merge"))


def _commands_while_m2_drives_into_m1(core: MainframeCore) -> list[CarCommand]:
    out: list[CarCommand] = []
    for step in range(1, 40):
        t = round(step * 0.02, 9)
        core.on_pose(Pose("m1", t - 0.005, 1.0, 0.1, 0.0, t_publish_s=t))
        core.on_pose(Pose("m2", t - 0.005, 0.7 + 0.01 * step, 0.1, 0.0, t_publish_s=t))  # 1 cm a step
        out.extend(m for m in core.step(t) if isinstance(m, CarCommand))
    return out


def test_that_a_collision_and_a_near_miss_stop_both_cars_naming_the_other() -> None:
    got = _commands_while_m2_drives_into_m1(_core_with())
    by_car: dict[str, list[str]] = {}
    for c in got:
        assert c.command.cmd == "stop"
        by_car.setdefault(c.car_id, []).append(c.command.reason)
    # one episode: the near miss, then the collision, each stopping both cars once
    assert by_car == {"m1": ["near miss with m2 (mainframe safety stop)", "collision with m2 (mainframe safety stop)"],
                      "m2": ["near miss with m1 (mainframe safety stop)", "collision with m1 (mainframe safety stop)"]}
    assert len({c.command.seq for c in got}) == len(got)  # each its own command


def test_that_the_stops_follow_the_configured_events_only() -> None:
    only = _commands_while_m2_drives_into_m1(_core_with(stop_cars_on=["collision"]))
    assert {c.command.reason.split(" with ")[0] for c in only} == {"collision"} and len(only) == 2
    core = _core_with(stop_cars_on=[])
    assert _commands_while_m2_drives_into_m1(core) == [] and core.counters["safety_stops"] == 0
    assert any(e.kind == "collision" for e in core.safety.events)  # still seen and reported
