"""Pose gate (missing, jump) and the motion-capture adapter: a double and the real library."""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass

import pytest

from mainframe.config import MocapConfig, PosesConfig
from mainframe.poses import (
    MocapConnectError,
    MocapFrame,
    MocapPoseMapper,
    MocapStream,
    PoseGate,
    PoseGates,
    yaw_from_quaternion,
)
from protocol.zenoh_v1 import Pose

CFG = PosesConfig(max_speed_mps=1.0, jump_margin_m=0.05, jump_confirm_frames=3)


def test_that_a_jumping_rigid_body_is_flagged_with_the_last_good_pose() -> None:
    g = PoseGate("car1", CFG)
    assert g.observe(0.00, 0.0, 0.0, 0.0).valid
    assert g.observe(0.01, 0.005, 0.0, 0.0).valid
    jumped = g.observe(0.02, 1.5, 0.0, 0.0)  # 1.5 m in 10 ms
    assert not jumped.valid and jumped.flags == ("jump",)
    assert (jumped.x_m, jumped.y_m) == (0.005, 0.0)
    assert g.observe(0.03, 0.015, 0.0, 0.0).valid  # back on track: a glitch, not a move


def test_that_a_body_that_really_moved_is_accepted_after_consistent_frames() -> None:
    g = PoseGate("car1", CFG)
    g.observe(0.0, 0.0, 0.0, 0.0)
    out = [g.observe(0.01 * k, 1.0 + 0.001 * k, 0.0, 0.0) for k in range(1, 4)]
    assert [p.valid for p in out] == [False, False, True]
    assert out[-1].x_m == pytest.approx(1.003)


def test_that_a_missing_or_nan_body_is_flagged_missing() -> None:
    g = PoseGate("car1", CFG)
    g.observe(0.0, 0.2, 0.3, 0.1)
    p = g.observe(0.01, math.nan, 0.3, 0.1)
    assert (p.valid, p.flags, p.x_m, p.y_m) == (False, ("missing",), 0.2, 0.3)
    assert g.missing(0.02).flags == ("missing",)


def test_that_a_source_gone_quiet_is_reported_stale() -> None:
    gates = PoseGates(PosesConfig(missing_timeout_s=0.1))
    gates.from_input(Pose("a", 1.0, 0.0, 0.0, 0.0))
    assert gates.stale(1.05) == []
    (p,) = gates.stale(1.2)
    assert p.car_id == "a" and not p.valid and p.flags == ("missing",)


def test_that_a_car_quiet_for_longer_than_forget_after_s_is_no_longer_published_until_seen_again() -> None:
    gates = PoseGates(PosesConfig(missing_timeout_s=0.1, forget_after_s=5.0))
    gates.from_input(Pose("a", 1.0, 0.0, 0.0, 0.0))
    assert len(gates.stale(5.9)) == 1  # missing, still published
    assert gates.stale(6.1) == [] and gates.stale(60.0) == []  # gone: bounded
    gates.from_input(Pose("a", 61.0, 0.0, 0.0, 0.0))  # back on the mat
    assert gates.stale(61.05) == [] and len(gates.stale(61.2)) == 1


def test_that_yaw_comes_from_the_quaternion_about_z() -> None:
    for yaw in (-3.0, -1.0, 0.0, 0.5, 2.9):
        w, z = math.cos(yaw / 2), math.sin(yaw / 2)
        assert yaw_from_quaternion(w, 0.0, 0.0, z) == pytest.approx(yaw)


# ---------------------------------------------------------------------------- a double of libmotioncapture


@dataclass
class Quat:
    w: float
    x: float
    y: float
    z: float


@dataclass
class Body:
    name: str
    position: tuple[float, float, float]
    rotation: Quat


class FakeMocap:
    """What ``motioncapture.connect`` returns: waitForNextFrame() then rigidBodies."""

    def __init__(self, frames: list[dict[str, Body]]) -> None:
        self._frames = list(frames)
        self.rigidBodies: dict[str, Body] = {}
        self.done = threading.Event()

    def waitForNextFrame(self) -> None:  # noqa: N802 (the library's name)
        if not self._frames:
            self.done.set()
            threading.Event().wait()  # the real library blocks until the next frame
        self.rigidBodies = self._frames.pop(0)


def body(name: str, x: float, y: float, yaw: float = 0.0) -> Body:
    return Body(name, (x, y, 0.03), Quat(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)))


def test_that_the_adapter_maps_bodies_to_cars_and_flags_missing_and_jumping_ones() -> None:
    frames = [
        {"zumo1": body("zumo1", 0.0, 0.0, 0.3), "zumo2": body("zumo2", 1.0, 1.0), "wand": body("wand", 5, 5)},
        {"zumo1": body("zumo1", 0.005, 0.0, 0.3)},                            # zumo2 occluded
        {"zumo1": body("zumo1", 0.9, 0.0, 0.3), "zumo2": body("zumo2", 1.0, 1.005)},  # zumo1 jumps
    ]
    fake = FakeMocap(frames)
    calls = []

    def connect(kind: str, params: dict[str, str]) -> FakeMocap:
        calls.append((kind, params))
        return fake

    mocap = MocapConfig(type="vicon", hostname="10.0.0.5", bodies={"zumo1": "car1", "zumo2": "car2"})
    mapper = MocapPoseMapper(mocap, PoseGates(CFG))
    got: list[MocapFrame] = []
    stream = MocapStream(mocap, got.append, connect=connect, clock=iter([0.0, 0.01, 0.02]).__next__).start()
    try:
        assert fake.done.wait(5.0)
    finally:
        stream.close()
    assert calls == [("vicon", {"hostname": "10.0.0.5"})]
    poses = [mapper.poses(f) for f in got]
    by = [{p.car_id: p for p in ps} for ps in poses]
    assert by[0]["car1"].valid and by[0]["car1"].yaw_rad == pytest.approx(0.3)
    assert by[1]["car2"].flags == ("missing",) and by[1]["car1"].valid
    assert by[2]["car1"].flags == ("jump",) and by[2]["car2"].valid
    assert mapper.unknown_bodies == {"wand"}


class DroppingMocap(FakeMocap):
    """A server that sends its frames and then drops the connection (the library raises)."""

    def waitForNextFrame(self) -> None:  # noqa: N802 (the library's name)
        if not self._frames:
            raise RuntimeError("connection reset by peer")
        self.rigidBodies = self._frames.pop(0)


def test_that_the_stream_reconnects_when_the_server_drops_it() -> None:
    servers = [DroppingMocap([{"b": body("b", 0.0, 0.0)}] * 3), FakeMocap([{"b": body("b", 0.1, 0.0)}] * 2)]
    calls = []

    def connect(kind: str, params: dict[str, str]) -> FakeMocap:
        calls.append(kind)
        if len(calls) == 2:
            raise RuntimeError("connection refused")  # the server is still restarting
        return servers.pop(0)

    got: list[MocapFrame] = []
    last = servers[1]
    stream = MocapStream(MocapConfig(bodies={"b": "car1"}, reconnect_period_s=0.05), got.append,
                         connect=connect).start()
    try:
        assert last.done.wait(10.0)
    finally:
        stream.close()
    assert len(calls) == 3 and stream.reconnects == 1
    assert [f.bodies["b"][0] for f in got] == [0.0, 0.0, 0.0, 0.1, 0.1]


def test_that_the_adapter_applies_the_mocap_to_map_transform() -> None:
    mocap = MocapConfig(bodies={"b": "car1"}, offset_x_m=1.0, offset_y_m=-0.5, offset_yaw_rad=math.pi / 2)
    (p,) = MocapPoseMapper(mocap, PoseGates(CFG)).poses(MocapFrame(0.0, {"b": (1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)}))
    assert (p.x_m, p.y_m, p.yaw_rad) == (pytest.approx(1.0), pytest.approx(0.5), pytest.approx(math.pi / 2))


def test_that_a_double_whose_connect_blocks_raises_a_typed_timeout() -> None:
    release = threading.Event()

    def connect(kind: str, params: dict[str, str]) -> FakeMocap:
        release.wait()
        return FakeMocap([])

    stream = MocapStream(MocapConfig(connect_timeout_s=0.2), lambda f: None, connect=connect)
    t0 = time.monotonic()
    with pytest.raises(MocapConnectError, match=r"did not answer within 0\.2 s"):
        stream.start()
    assert time.monotonic() - t0 < 1.0
    release.set()


def test_that_a_library_error_at_connect_is_typed() -> None:
    def connect(kind: str, params: dict[str, str]) -> FakeMocap:
        raise RuntimeError("Error connecting QTM on address: 127.0.0.1:22222")

    with pytest.raises(MocapConnectError, match="QTM"):
        MocapStream(MocapConfig(type="qualisys"), lambda f: None, connect=connect).start()


# ---------------------------------------------------------------------------- the real library


@pytest.mark.parametrize("kind", ["vrpn", "vicon"])
def test_that_the_real_library_without_a_server_times_out_and_leaves_no_process(kind: str) -> None:
    # libmotioncapture's connect holds the GIL while it blocks (vicon: forever; vrpn: ~1 s here,
    # forever elsewhere), so only a child process can be timed out; check it is gone afterwards
    stream = MocapStream(MocapConfig(type=kind, hostname="127.0.0.1", connect_timeout_s=0.3), lambda f: None)
    ticks = []
    ticker_stop = threading.Event()

    def ticker() -> None:  # proves this process keeps running Python while the library blocks
        while not ticker_stop.wait(0.05):
            ticks.append(time.monotonic())

    threading.Thread(target=ticker, daemon=True).start()
    t0 = time.monotonic()
    with pytest.raises(MocapConnectError, match=rf"{kind}.*did not answer within 0.3 s"):
        stream.start()
    elapsed = time.monotonic() - t0
    ticker_stop.set()
    assert elapsed < 30.0
    assert len([t for t in ticks if t > t0]) >= 3
    assert stream.last_child_pid is not None
    with pytest.raises(ProcessLookupError):
        os.kill(stream.last_child_pid, 0)  # terminated and reaped


def test_that_the_real_library_reports_a_refused_connection_as_a_typed_error() -> None:
    stream = MocapStream(MocapConfig(type="qualisys", hostname="127.0.0.1", connect_timeout_s=5.0), lambda f: None)
    with pytest.raises(MocapConnectError, match="QTM"):
        stream.start()


def test_that_a_passed_pose_is_the_pose_of_the_observation() -> None:
    # the gate fills the Pose it passes without its __init__: the same Pose, field for field
    g = PoseGate("car1", CFG)
    got = g.observe(0.5, 0.25, -0.5, 3.0)
    assert got == Pose("car1", 0.5, 0.25, -0.5, 3.0)
    assert type(got) is Pose and got.valid and got.flags == () and got.t_publish_s == 0.0
    assert vars(got).keys() == vars(Pose("car1", 0.0, 0.0, 0.0, 0.0)).keys()
