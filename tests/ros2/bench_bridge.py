"""The bridge's cost during a real ``udssc sim merge`` (not collected by pytest; the figures of
docs/ros2.md): topics and types seen by a plain rclpy node, pose rates, the bridge process's CPU,
and the latency from motion capture (the simulator's PoseBatch, received over Zenoh in this
process) to the same pose on its ROS 2 topic (received here by rclpy).

    .venv/bin/python tests/ros2/bench_bridge.py --cars-main 27 --cars-secondary 8 --spacing 0.3 --seconds 30
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import zenoh
from geometry_msgs.msg import PoseStamped
from rclpy.qos import QoSProfile, ReliabilityPolicy
from ros2_helpers import RosProbe, free_port, wait_port

from mainframe.router import client_config
from protocol import zenoh_v1 as z


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--cars-main", type=int, default=5)
    p.add_argument("--cars-secondary", type=int, default=5)
    p.add_argument("--spacing", type=float)
    p.add_argument("--seconds", type=float, default=30.0, help="wall seconds measured")
    a = p.parse_args()
    out = Path(tempfile.mkdtemp(prefix="bench-ros2-"))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    sim_argv = [sys.executable, "-m", "udssc.cli", "sim", "merge", "--cars-main", str(a.cars_main),
                "--cars-secondary", str(a.cars_secondary), "--duration", "600", "--zenoh-listen", endpoint,
                "--no-progress", "--out", str(out)]
    if a.spacing is not None:
        sim_argv += ["--spacing", str(a.spacing)]
    sim = subprocess.Popen(sim_argv, stdout=(out / "sim.log").open("w"), stderr=subprocess.STDOUT)
    bridge = None
    try:
        assert wait_port(port, 120)
        bridge = subprocess.Popen([sys.executable, "-m", "udssc.cli", "ros2", "bridge", "--connect", endpoint],
                                  stdout=(out / "bridge.log").open("w"), stderr=subprocess.STDOUT)
        probe = RosProbe("bench")
        mocap_seen: dict[tuple[str, int], int] = {}
        lock = threading.Lock()

        def on_batch(sample: zenoh.Sample) -> None:
            now = time.time_ns()
            batch = z.DecodeStats().decode(z.PoseBatch, sample.payload.to_bytes())
            if batch is not None:
                with lock:
                    for pose in batch.poses:
                        mocap_seen[(pose.car_id, round(pose.t_capture_s * 1e9))] = now

        with zenoh.open(client_config([endpoint])) as session:
            session.declare_subscriber(z.KEY_SIM_MOCAP, on_batch)
            qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
            subscribed: set[str] = set()
            while len(subscribed) < a.cars_main + a.cars_secondary:  # the cars' topics, as the bridge makes them
                for topic in probe.topics():
                    if topic.endswith("/pose") and topic not in subscribed:
                        probe.subscribe(topic, PoseStamped, qos)
                        subscribed.add(topic)
                threading.Event().wait(0.2)
            probe.wait_for(lambda r: sum(len(v) for v in r.values()) > 100, 60)
            n0 = {t: len(v) for t, v in probe.received.items()}
            c0, t0 = cpu_s(bridge.pid), time.monotonic()
            threading.Event().wait(a.seconds)
            c1, t1 = cpu_s(bridge.pid), time.monotonic()
            n1 = {t: len(v) for t, v in probe.received.items()}
            topics = probe.topics()
        print(f"{'topic':<32} type")
        for topic in sorted(topics):
            print(f"{topic:<32} {', '.join(topics[topic])}")
        rates = [(n1.get(t, 0) - n0.get(t, 0)) / (t1 - t0) for t in subscribed]
        print(f"\npose topics: {len(subscribed)}, rate per car: mean {statistics.mean(rates):.1f} Hz, "
              f"min {min(rates):.1f}, max {max(rates):.1f}; all poses {sum(rates):.0f}/s")
        print(f"bridge CPU: {100 * (c1 - c0) / (t1 - t0):.1f} % of one core over {t1 - t0:.1f} s")
        lat = []
        with lock:
            for topic in subscribed:
                car = topic.split("/")[2]
                for t_ns, msg in probe.received[topic]:
                    key = (car, msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
                    if key in mocap_seen:
                        lat.append((t_ns - mocap_seen[key]) / 1e6)
        lat.sort()
        if lat:
            q = lambda f: lat[min(len(lat) - 1, int(f * len(lat)))]  # noqa: E731
            print(f"mocap -> ROS 2 topic: n {len(lat)}, p50 {q(0.5):.2f} ms, p95 {q(0.95):.2f} ms, "
                  f"p99 {q(0.99):.2f} ms, max {lat[-1]:.2f} ms")
        sim_rtf = (out / "sim.log").read_text()[-300:]
        probe.close()
        print(f"(simulation log tail: {sim_rtf.strip()[-120:]!r})")
    finally:
        for proc in (bridge, sim):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=20)
    return 0


if __name__ == "__main__":
    sys.exit(main())
