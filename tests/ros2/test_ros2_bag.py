"""``udssc record export --ros2``: a recording of a real mainframe (its router, its pose gate) as a
ROS 2 bag, read back with mcap-ros2-support; and the bag's message definitions are the installed
packages' own."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import threading
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from ros2_helpers import free_port

from mainframe.app import Mainframe
from mainframe.config import MainframeConfig, RouterConfig
from mainframe.recorder import Recorder
from mainframe.ros2 import msgdefs, names
from mainframe.router import client_config, wait_matching
from protocol import zenoh_v1 as z

CAR = "m1"


def _strip(text: str) -> str:
    lines = [re.sub(r"\s+", " ", re.sub(r"\s*#.*$", "", ln).strip()) for ln in text.splitlines()]
    return "\n".join(ln for ln in lines if ln)


@pytest.mark.parametrize("datatype", sorted(t for t in msgdefs.DEFINITIONS if not t.startswith("tf2_msgs/")))
def test_definitions_are_the_installed_ones(datatype: str) -> None:
    pkg, name = datatype.split("/")
    share = Path(sys.prefix) / "share" / pkg / "msg" / f"{name}.msg"
    if not share.is_file():
        pytest.skip(f"{share} is not installed")
    assert _strip(share.read_text()) == msgdefs.DEFINITIONS[datatype].strip()


def test_export_reads_back_with_mcap_ros2(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mf = Mainframe(replace(MainframeConfig(), router=RouterConfig(listen=(endpoint,)))).start()
    rec_path = tmp_path / "run.mcap"
    sent: list[z.Pose] = []
    try:
        with zenoh.open(client_config([endpoint])) as session:
            rec = Recorder(session, rec_path).start()
            seen: list[str] = []
            cond = threading.Condition()

            def on_any(sample: zenoh.Sample) -> None:
                with cond:
                    seen.append(str(sample.key_expr))
                    cond.notify_all()

            watch = session.declare_subscriber(z.KEY_ALL, on_any)
            mocap = session.declare_publisher(z.key_sim_pose_input(CAR))
            info_pub = session.declare_publisher(z.key_info(CAR))
            assert wait_matching(mocap, 5) and wait_matching(info_pub, 5)
            t0 = 100.0
            for k in range(20):  # a car driving along x at 0.2 m/s, 50 Hz
                p = z.Pose(CAR, t0 + 0.02 * k, -1.2 + 0.004 * k, 0.0, 0.01 * k)
                sent.append(p)
                mocap.put(z.encode(p))
                threading.Event().wait(0.02)  # the gate checks speed against capture-time steps
            info = z.InfoSet(CAR, t0 + 0.4, "main", 0, "merge1", "approach", -0.5, 0.2, 0, 0, 0.0, 0.0, 0.0, True,
                             v_ref_mps=0.2)
            info_pub.put(z.encode(info))
            with cond:  # the InfoSet, and the poses the mainframe relayed (its gate may hold the first)
                assert cond.wait_for(lambda: z.key_info(CAR) in seen
                                     and seen.count(z.key_pose(CAR)) >= len(sent) - 2, 10), seen
                n_seen = len(seen)
            assert rec.wait_received(n_seen, timeout=10)  # the recorder got all of it too (same session)
            watch.undeclare()
            rec.stop()
    finally:
        mf.stop()
    out = tmp_path / "run.ros2.mcap"
    proc = subprocess.run([sys.executable, "-m", "udssc.cli", "record", "export", "--ros2", str(rec_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    by_topic: dict[str, list] = {}
    with out.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            by_topic.setdefault(channel.topic, []).append((schema, message, msg))
    poses = by_topic[names.topic_pose(CAR)]
    assert poses[0][0].name == "geometry_msgs/PoseStamped"
    # the mainframe relays the valid poses it gated: each is one of the poses sent, unchanged
    by_stamp = {round(p.t_capture_s * 1e9): p for p in sent}
    assert len(poses) >= len(sent) - 2
    for _, _, msg in poses:
        p = by_stamp[msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec]
        assert msg.header.frame_id == "map"
        assert (msg.pose.position.x, msg.pose.position.y) == (p.x_m, p.y_m)
        assert math.isclose(2 * math.atan2(msg.pose.orientation.z, msg.pose.orientation.w), p.yaw_rad, abs_tol=1e-12)
    tfs = by_topic[names.TOPIC_TF]
    assert tfs[0][0].name == "tf2_msgs/TFMessage"
    assert {t.child_frame_id for _, _, m in tfs for t in m.transforms} == {names.car_frame(CAR)}
    speed = by_topic[names.topic_speed(CAR)][0][2]
    assert speed.twist.linear.x == 0.2 and speed.header.frame_id == names.car_frame(CAR)
    assert json.loads(by_topic[names.topic_info(CAR)][0][2].data) == json.loads(z.encode(info))
    map_msg = by_topic[names.TOPIC_MAP_MARKERS]
    assert len(map_msg) == 1 and map_msg[0][1].log_time <= min(m.log_time for _, m, _ in poses)
    assert {mk.ns for mk in map_msg[0][2].markers} == {"roads", "zones"}
    cars = by_topic[names.TOPIC_CAR_MARKERS][-1][2]
    box = next(mk for mk in cars.markers if mk.ns == "cars")
    assert math.isclose(box.pose.position.x, poses[-1][2].pose.position.x, abs_tol=0.05)
