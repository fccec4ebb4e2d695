"""The mainframe on a real Zenoh router on loopback, with real client sessions."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from mf_helpers import (
    ZONE,
    Collector,
    free_port,
    open_client,
    share_info,
    wait_matching,
    wait_router_sees_subscriber,
    zone_pose,
)

from mainframe.cli import estop_main
from mainframe.cli import main as mainframe_main
from mainframe.config import MainframeConfig, PosesConfig, load_config
from mainframe.router import client_config, open_router
from protocol.zenoh_v1 import (
    KEY_ALL,
    KEY_ALL_POSES,
    KEY_FLEET_STATUS,
    KEY_SIM_CLOCK_MAINFRAME,
    KEY_SIM_MOCAP,
    CarTelemetry,
    FleetCommand,
    FleetStatus,
    Pose,
    PoseBatch,
    QueueSnapshot,
    SimClock,
    SimReady,
    decode,
    encode,
    key_fleet_cmd,
    key_liveliness,
    key_pose,
    key_queue,
    key_sim_pose_input,
    key_telemetry,
)

CONFIGS = Path(__file__).resolve().parents[2] / "mainframe" / "configs"
def test_that_the_documented_wifi_config_opens_a_router_a_client_can_use() -> None:
    cfg = load_config(CONFIGS / "lan-wifi.toml")
    assert (cfg.router.lease_ms, cfg.router.keep_alive) == (2000, 4)
    ep = f"tcp/127.0.0.1:{free_port()}"  # the LAN address of the file is not on this machine
    router_cfg = replace(cfg.router, listen=(ep,))
    with open_router(router_cfg) as router:
        got = Collector()
        router.declare_subscriber("udssc/v1/**", got)
        conf = client_config([ep], lease_ms=cfg.router.lease_ms, keep_alive=cfg.router.keep_alive)
        with zenoh.open(conf) as pi:
            pub = pi.declare_publisher("udssc/v1/car/car01/telemetry")
            assert wait_matching(pub)
            pub.put(b"hello")
            assert got.wait_for(lambda items: items == [b"hello"])


def test_that_sim_poses_are_republished_per_car_with_capture_times_and_jumps_flagged(start_mainframe, endpoint):
    mf = start_mainframe(MainframeConfig(poses=PosesConfig(source="sim")))
    with open_client(endpoint) as c:
        poses = Collector(Pose)
        c.declare_subscriber(KEY_ALL_POSES, poses)
        pub = c.declare_publisher(key_sim_pose_input("car1"))
        assert wait_matching(pub)
        assert wait_router_sees_subscriber(mf.session, key_pose("car1"))
        t0 = time.time() - 0.1  # captured a moment ago
        pub.put(encode(Pose("car1", t0, 0.10, 0.20, 0.3)))
        pub.put(encode(Pose("car1", t0 + 0.01, 0.105, 0.20, 0.3)))
        pub.put(encode(Pose("car1", t0 + 0.02, 2.0, 0.20, 0.3)))  # 1.9 m in 10 ms
        assert poses.wait_for(lambda ps: len([p for p in ps if p.valid or "jump" in p.flags]) >= 3)
        ps = [p for p in poses.snapshot() if p.valid or "jump" in p.flags]
        assert [p.t_capture_s for p in ps[:3]] == [t0, t0 + 0.01, t0 + 0.02]
        assert [p.valid for p in ps[:3]] == [True, True, False]
        assert ps[2].flags == ("jump",) and ps[2].x_m == 0.105
        assert all(p.t_publish_s >= p.t_capture_s for p in ps)
        assert set(poses.keys) == {key_pose("car1")}


def test_that_a_malformed_payload_is_rejected_and_counted_and_the_router_keeps_serving(start_mainframe, endpoint):
    mf = start_mainframe(MainframeConfig(poses=PosesConfig(source="sim")))
    with open_client(endpoint) as c:
        poses = Collector(Pose)
        c.declare_subscriber(KEY_ALL_POSES, poses)
        pub = c.declare_publisher(key_sim_pose_input("car2"))
        assert wait_matching(pub)
        assert wait_router_sees_subscriber(mf.session, key_pose("car2"))
        bad = [
            b"\xff\xfe not json",
            b'{"schema": "udssc.pose/1", "car_id": "car2"}',  # missing fields
            b'{"schema": "udssc.pose/9", "car_id": "car2"}',  # unknown version
            encode(Pose("car2", 1.0, 0.0, 0.0, 0.0)).replace(b'"x_m":0.0', b'"x_m":NaN'),
            encode(Pose("other", 1.0, 0.0, 0.0, 0.0)),  # car id does not match the key
        ]
        for b in bad:
            pub.put(b)
        pub.put(encode(Pose("car2", 2.0, 0.3, 0.4, 0.0)))
        assert poses.wait_for(lambda ps: any(p.valid and p.x_m == 0.3 for p in ps))
        assert dict(mf.decode_stats.rejected) == {"json": 1, "missing_field": 1, "schema": 1, "not_finite": 1,
                                                  "key": 1}


def test_that_queue_snapshots_come_on_change_and_at_10_hz_at_least(start_mainframe, endpoint):
    mf = start_mainframe(MainframeConfig(poses=PosesConfig(source="sim")))
    with open_client(endpoint) as c:
        snaps = Collector(QueueSnapshot)
        c.declare_subscriber(key_queue(ZONE.id), snaps)
        assert snaps.wait_for(lambda s: len(s) >= 1)  # periodic ones flow: our subscription is in place
        assert share_info(c, mf, "m1", "main")
        token = c.liveliness().declare_token(key_liveliness("m1"))
        pub = c.declare_publisher(key_sim_pose_input("m1"))
        assert wait_matching(pub)
        # the token travels separately from the pose: resend the pose until the car is queued
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not snaps.wait_for(
                lambda s: any(e.car_id == "m1" for e in s[-1].entries), 0.05):
            pub.put(encode(zone_pose("m1", "main", 0.2, time.time())))
        last = snaps.snapshot()[-1]
        assert [(e.car_id, e.i, e.j, e.road) for e in last.entries] == [("m1", 1, 1, "main")]
        n = len(snaps.snapshot())
        assert snaps.wait_for(lambda s: len(s) >= n + 11, 3.0)
        window = snaps.snapshot()[n:n + 11]
        mean_interval = (window[-1].t_s - window[0].t_s) / 10
        assert mean_interval <= 0.105, mean_interval
        seqs = [s.seq for s in snaps.snapshot()]
        assert seqs == sorted(seqs)
        token.undeclare()


def test_that_a_pose_batch_is_relayed_per_car_in_order_and_a_bad_car_id_in_it_is_counted(start_mainframe,
                                                                                          endpoint):
    """The simulator's input: one PoseBatch a step on sim/mocap, each body through its car's gate."""
    mf = start_mainframe(MainframeConfig(poses=PosesConfig(source="sim")))
    with open_client(endpoint) as c:
        poses = Collector(Pose)
        c.declare_subscriber(KEY_ALL_POSES, poses)
        pub = c.declare_publisher(KEY_SIM_MOCAP)
        assert wait_matching(pub)
        assert wait_router_sees_subscriber(mf.session, key_pose("m1"))
        t0 = time.time() - 0.05
        batch = PoseBatch(t0 + 0.01, (Pose("m1", t0, 0.1, 0.2, 0.0), Pose("s1", t0, 0.5, 0.6, 0.0),
                                      Pose("bad/id", t0, 0.0, 0.0, 0.0), Pose("m1", t0 + 0.01, 0.102, 0.2, 0.0)))
        # the rejects first: the mainframe handles one publisher's samples in order, so once the
        # good batch's poses arrive, both have been counted
        pub.put(b'{"schema": "udssc.pose_batch/1", "t_s": 1.0, "poses": [{"car_id": "m1"}]}')
        pub.put(encode(PoseBatch(t0, ())))  # an empty step: nothing to relay, nothing rejected
        pub.put(encode(batch))
        assert poses.wait_for(lambda ps: len(ps) >= 3)
        got = [(p.car_id, p.t_capture_s, p.x_m) for p in poses.snapshot() if p.valid]
        assert got[:3] == [("m1", t0, 0.1), ("s1", t0, 0.5), ("m1", t0 + 0.01, 0.102)]
        assert poses.keys[:3] == [key_pose("m1"), key_pose("s1"), key_pose("m1")]
        assert dict(mf.decode_stats.rejected) == {"key": 1, "missing_field": 1}


@pytest.mark.parametrize("feed", ["batch", "per-body"])
def test_that_in_lockstep_poses_and_queues_precede_sim_ready(start_mainframe, endpoint, feed):
    mf = start_mainframe(MainframeConfig(clock="sim", poses=PosesConfig(source="sim")))
    with open_client(endpoint) as world:
        everything = Collector()
        world.declare_subscriber(KEY_ALL, everything)
        tokens = [world.liveliness().declare_token(key_liveliness(c)) for c in ("m1", "s1")]  # keep them alive
        clock = world.declare_publisher(KEY_SIM_CLOCK_MAINFRAME)
        mocap = {car: world.declare_publisher(key_sim_pose_input(car)) for car in ("m1", "s1")}
        frames = world.declare_publisher(KEY_SIM_MOCAP)
        assert all(wait_matching(p) for p in (clock, frames, *mocap.values()))
        assert wait_router_sees_subscriber(mf.session, key_pose("m1"))  # what the mainframe publishes reaches us
        assert share_info(world, mf, "m1", "main") and share_info(world, mf, "s1", "secondary")
        dt = 0.05
        for k in range(6):
            t = 10.0 + k * dt
            step_poses = (zone_pose("m1", "main", -0.1 + 0.05 * k, t),
                          zone_pose("s1", "secondary", -0.12 + 0.05 * k, t))
            if feed == "batch":
                frames.put(encode(PoseBatch(t, step_poses)))
            else:
                for pose in step_poses:
                    mocap[pose.car_id].put(encode(pose))
            n_before = len(everything.snapshot())
            clock.put(encode(SimClock(k, t, dt)))
            assert everything.wait_for(lambda items, k=k, n=n_before: any(
                b'"udssc.sim_ready/1"' in i and f'"step":{k},'.encode() in i for i in items[n:]))
            step_items = everything.snapshot()[n_before:]
            keys = everything.keys[n_before:n_before + len(step_items)]
            ready_at = next(i for i, b in enumerate(step_items) if b'"udssc.sim_ready/1"' in b)
            ready = decode(SimReady, step_items[ready_at])
            assert (ready.participant, ready.step, ready.t_s) == ("mainframe", k, t)
            pose_keys = {keys[i] for i in range(ready_at) if keys[i].startswith("udssc/v1/pose/")}
            assert pose_keys == {key_pose("m1"), key_pose("s1")}
            for i in range(ready_at):
                if keys[i].startswith("udssc/v1/pose/"):
                    assert decode(Pose, step_items[i]).t_publish_s == t
        assert mf.counters["sim_steps"] == 6
        queues = [decode(QueueSnapshot, b) for b, key in zip(everything.snapshot(), everything.keys, strict=False)
                  if key == key_queue(ZONE.id)]
        assert {q.t_s for q in queues} <= {10.0 + k * dt for k in range(6)}  # stamped with simulated time
        final = queues[-1]
        assert {e.car_id for e in final.entries} == {"m1", "s1"}
        assert sorted(e.j for e in final.entries) == [1, 2]  # one per road: the second has the other road
        assert len(tokens) == 2


def test_that_estop_reaches_a_subscriber_for_all_cars_and_for_one(start_mainframe, endpoint):
    mf = start_mainframe(MainframeConfig(poses=PosesConfig(source="none")))
    with open_client(endpoint) as car:
        cmds = Collector(FleetCommand)
        car.declare_subscriber("udssc/v1/fleet/cmd/*", cmds)
        for key in (key_fleet_cmd(None), key_fleet_cmd("car7")):
            assert wait_router_sees_subscriber(mf.session, key)
        t0 = time.monotonic()
        assert estop_main(["--connect", endpoint]) == 0
        assert cmds.wait_for(lambda cs: len(cs) >= 1, 2.0)
        latency = time.monotonic() - t0
        assert estop_main(["--car", "car7", "--connect", endpoint, "--reason", "test"]) == 0
        assert mainframe_main(["start", "--scenario", "merge", "--connect", endpoint]) == 0
        assert cmds.wait_for(lambda cs: any(c.cmd == "start" for c in cs), 2.0)
        got = list(zip(cmds.keys, cmds.snapshot(), strict=True))
        assert {(k, c.cmd) for k, c in got} == {(key_fleet_cmd(None), "estop"), (key_fleet_cmd("car7"), "estop"),
                                                (key_fleet_cmd(None), "start")}
        assert next(c for _, c in got if c.cmd == "start").scenario == "merge"
        assert latency < 1.0  # includes opening a session; the publish itself is sub-millisecond
        print(f"estop: CLI call to first sample {latency * 1000:.1f} ms")


def test_that_estop_without_a_router_fails_loudly() -> None:
    t0 = time.monotonic()
    assert estop_main(["--connect", f"tcp/127.0.0.1:{free_port()}", "--connect-timeout", "0.5"]) == 1
    assert time.monotonic() - t0 < 3.0


def test_that_the_fleet_status_lists_cars_with_versions_and_battery(start_mainframe, endpoint):
    start_mainframe(MainframeConfig(poses=PosesConfig(source="none")))
    with open_client(endpoint) as c:
        status = Collector(FleetStatus)
        c.declare_subscriber(KEY_FLEET_STATUS, status)
        token = c.liveliness().declare_token(key_liveliness("c1"))
        pub = c.declare_publisher(key_telemetry("c1"))
        assert wait_matching(pub)
        pub.put(encode(CarTelemetry("c1", 1.0, "running", "", 0.0, 0.0, 0.0, 0.1, True, True, 7650,
                                    "fw-1.2", "sw-0.3", 0.01)))
        assert status.wait_for(
            lambda ss: bool(ss) and any(c.car_id == "c1" and c.fw_version == "fw-1.2" for c in ss[-1].cars), 4.0)
        (car,) = status.snapshot()[-1].cars
        assert (car.alive, car.sw_version, car.battery_mv, car.state) == (True, "sw-0.3", 7650, "running")
        token.undeclare()
