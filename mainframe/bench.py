"""``python -m mainframe.bench``: how much of the PC the mainframe needs for a full city.

1. pipeline: gate + coordinator + safety monitor for 35 cars at 100 Hz, in-process, CPU time only;
2. end to end: the mainframe as its own process (router, sim pose source, wall clock) fed 35 cars
   at 100 Hz by a client, in frames as the simulator sends them and one sample per body; reports
   the mainframe process's CPU share (from /proc) and the poses
   that came out; and the same with a motion-capture source (the lab's configuration);
3. recorder: samples/s a Recorder writes when a client publishes as fast as it can.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from mainframe.config import MainframeConfig, RouterConfig
from mainframe.coordinator import Coordinator
from mainframe.poses import PoseGates
from mainframe.recorder import Recorder
from mainframe.router import client_config, open_router
from mainframe.safety import SafetyMonitor
from protocol.citymap import load_map
from protocol.zenoh_v1 import KEY_ALL_POSES, KEY_SIM_MOCAP, Pose, PoseBatch, encode, key_liveliness, key_sim_pose_input

CARS, RATE_HZ = 35, 100.0


def _trajectories(n: int) -> list[tuple[str, float]]:
    """Cars spread along both roads (road id, start station)."""
    city = load_map("merge")
    roads = sorted(city.roads)
    return [(roads[k % 2], (k // 2) * city.road(roads[k % 2]).length_m / math.ceil(n / 2)) for k in range(n)]


def _pose(city: Any, car: str, road: str, s: float, t: float) -> Pose:
    pt = city.road(road).point_at(s)
    return Pose(car, t, pt.x_m, pt.y_m, math.atan2(math.sin(pt.heading_rad), math.cos(pt.heading_rad)))


def bench_pipeline(seconds: float = 10.0) -> dict[str, float]:
    city = load_map("merge")
    cfg = MainframeConfig()
    coord = Coordinator(city, cfg.coordinator)
    safety = SafetyMonitor(cfg.safety)
    gates = PoseGates(cfg.poses)
    cars = _trajectories(CARS)
    for k in range(CARS):
        coord.set_alive(f"c{k}", True)
    steps = int(seconds * RATE_HZ)
    frames = [[_pose(city, f"c{k}", r, s0 + 0.2 * n / RATE_HZ, n / RATE_HZ) for k, (r, s0) in enumerate(cars)]
              for n in range(steps)]
    t0 = time.process_time()
    for n, frame in enumerate(frames):
        t = n / RATE_HZ
        out = [gates.from_input(p) for p in frame]
        for p in out:
            if p.valid:
                coord.update_pose(p.car_id, p.x_m, p.y_m, p.yaw_rad)
        coord.step(t)
        safety.step(t, {p.car_id: (p.x_m, p.y_m, p.yaw_rad) for p in out if p.valid})
        for snap in coord.snapshots(t):
            encode(snap)
        for p in out:
            encode(p)
    cpu = time.process_time() - t0
    return {"pipeline_poses_per_s_cpu": CARS * steps / cpu, "pipeline_cpu_share_at_35x100Hz": cpu / seconds}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _latency_ms(prefix: str, latencies: list[float]) -> dict[str, float]:
    ordered = sorted(latencies)
    if not ordered:
        return {f"{prefix}_latency_median_ms": float("nan"), f"{prefix}_latency_p99_ms": float("nan")}
    return {f"{prefix}_latency_median_ms": 1000 * ordered[len(ordered) // 2],
            f"{prefix}_latency_p99_ms": 1000 * ordered[int(len(ordered) * 0.99)]}


def bench_end_to_end(seconds: float = 10.0, *, batched: bool = True, prefix: str = "e2e") -> dict[str, float]:
    """The simulator's configuration: poses on sim/mocap, one PoseBatch of 35 bodies per frame as
    ``udssc sim`` publishes them (``batched``), or one sample per body on sim/mocap/<car>."""
    import zenoh

    ep = f"tcp/127.0.0.1:{_free_port()}"
    code = ("import sys; from mainframe.cli import main; sys.exit(main(['--listen', sys.argv[1], "
            "'--pose-source', 'sim']))")
    proc = subprocess.Popen([sys.executable, "-c", code, ep], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().startswith("mainframe listening")
        city = load_map("merge")
        cars = _trajectories(CARS)
        received = 0
        latencies: list[float] = []
        lock = threading.Lock()

        def on_pose(sample: Any) -> None:
            nonlocal received
            with lock:
                received += 1
                if received % 50 == 0:
                    p = json.loads(sample.payload.to_bytes())
                    latencies.append(time.time() - p["t_capture_s"])

        with zenoh.open(client_config([ep])) as c:
            tokens = [c.liveliness().declare_token(key_liveliness(f"c{k}")) for k in range(CARS)]
            c.declare_subscriber(KEY_ALL_POSES, on_pose)
            pubs = [c.declare_publisher(KEY_SIM_MOCAP)] if batched else \
                [c.declare_publisher(key_sim_pose_input(f"c{k}")) for k in range(CARS)]
            ready = threading.Event()
            while not all(p.matching_status.matching for p in pubs):
                ready.wait(0.01)
            ready.wait(0.5)  # let the mainframe's subscriber of our poses propagate
            cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
            n = 0
            tick = threading.Event()
            while time.monotonic() - t0 < seconds:
                t = time.time()
                poses = [_pose(city, f"c{k}", road, s0 + 0.2 * n / RATE_HZ, t) for k, (road, s0) in enumerate(cars)]
                if batched:
                    pubs[0].put(encode(PoseBatch(t, tuple(poses))))
                else:
                    for pub, pose in zip(pubs, poses, strict=True):
                        pub.put(encode(pose))
                n += 1
                tick.wait(max(t0 + n / RATE_HZ - time.monotonic(), 0.0))
            elapsed = time.monotonic() - t0
            cpu = _cpu_s(proc.pid) - cpu0
            tick.wait(0.3)
            del tokens
        return {f"{prefix}_poses_in_per_s": n * CARS / elapsed, f"{prefix}_poses_out_per_s": received / elapsed,
                f"{prefix}_mainframe_cpu_share": cpu / elapsed, **_latency_ms(prefix, latencies)}
    finally:
        proc.terminate()
        proc.wait(10)


_MOCAP_CHILD = r"""
import math, sys, time
from dataclasses import dataclass
from mainframe.app import Mainframe
from mainframe.bench import CARS, RATE_HZ, _trajectories
from mainframe.config import MainframeConfig, MocapConfig, PosesConfig, RouterConfig
from protocol.citymap import load_map

city, cars = load_map("merge"), _trajectories(CARS)

@dataclass
class Quat:
    w: float
    x: float
    y: float
    z: float

@dataclass
class Body:
    name: str
    position: tuple
    rotation: Quat

class Frames:  # libmotioncapture's interface: 35 rigid bodies at RATE_HZ, paced by the wall clock
    def __init__(self):
        self.n, self.t0, self.rigidBodies = 0, time.monotonic(), {}
    def waitForNextFrame(self):
        self.n += 1
        time.sleep(max(self.t0 + self.n / RATE_HZ - time.monotonic(), 0.0))
        out = {}
        for k, (road, s0) in enumerate(cars):
            p = city.road(road).point_at(s0 + 0.2 * self.n / RATE_HZ)
            out[f"b{k}"] = Body(f"b{k}", (p.x_m, p.y_m, 0.03), Quat(math.cos(p.heading_rad / 2), 0.0, 0.0,
                                                                   math.sin(p.heading_rad / 2)))
        self.rigidBodies = out

cfg = MainframeConfig(router=RouterConfig(listen=(sys.argv[1],)), poses=PosesConfig(
    source="mocap", mocap=MocapConfig(bodies={f"b{k}": f"c{k}" for k in range(CARS)})))
mf = Mainframe(cfg, mocap_connect=lambda kind, params: Frames()).start()
print("mainframe listening", flush=True)
time.sleep(float(sys.argv[2]))
mf.stop()
"""


def bench_end_to_end_mocap(seconds: float = 10.0) -> dict[str, float]:
    """The lab's configuration: poses from motion capture (a double of libmotioncapture with 35
    bodies at 100 Hz, in the mainframe process as the library's reader would deliver them) ->
    pose/* to a client. The mainframe process's CPU share and the frame -> client latency."""
    import zenoh

    ep = f"tcp/127.0.0.1:{_free_port()}"
    proc = subprocess.Popen([sys.executable, "-c", _MOCAP_CHILD, ep, str(seconds + 5.0)], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().startswith("mainframe listening")
        latencies: list[float] = []
        received = [0]

        def on_pose(sample: Any) -> None:
            received[0] += 1
            if received[0] % 20 == 0:
                latencies.append(time.time() - json.loads(sample.payload.to_bytes())["t_capture_s"])

        with zenoh.open(client_config([ep])) as c:
            c.declare_subscriber(KEY_ALL_POSES, on_pose)
            threading.Event().wait(2.0)
            cpu0, t0, n0 = _cpu_s(proc.pid), time.monotonic(), received[0]
            latencies.clear()
            threading.Event().wait(seconds)
            cpu, elapsed, n = _cpu_s(proc.pid) - cpu0, time.monotonic() - t0, received[0] - n0
        return {"mocap_poses_out_per_s": n / elapsed, "mocap_mainframe_cpu_share": cpu / elapsed,
                **_latency_ms("mocap", latencies)}
    finally:
        proc.terminate()
        proc.wait(10)


def bench_recorder(samples: int = 50_000) -> dict[str, float]:
    import zenoh

    ep = f"tcp/127.0.0.1:{_free_port()}"
    payload = encode(Pose("c0", 1.0, 0.1, 0.2, 0.3))
    with tempfile.TemporaryDirectory() as d, open_router(RouterConfig(listen=(ep,))) as router, \
            zenoh.open(client_config([ep])) as c:
        rec = Recorder(router, Path(d) / "bench.mcap").start()
        pub = c.declare_publisher("udssc/v1/pose/c0", congestion_control=zenoh.CongestionControl.BLOCK)
        ev = threading.Event()
        while not pub.matching_status.matching:
            ev.wait(0.01)
        t0 = time.monotonic()
        for _ in range(samples):
            pub.put(payload)
        rec.wait_received(samples, 60)
        stats = rec.stop()
        elapsed = time.monotonic() - t0
        size = (Path(d) / "bench.mcap").stat().st_size
    return {"recorder_samples_per_s": stats.written / elapsed, "recorder_written": stats.written,
            "recorder_received": stats.received, "recorder_bytes_per_sample": size / max(stats.written, 1)}


def main() -> None:
    out: dict[str, float] = {"cars": CARS, "rate_hz": RATE_HZ}
    out.update(bench_pipeline())
    out.update(bench_end_to_end())
    out.update(bench_end_to_end(batched=False, prefix="e2e_per_body"))
    out.update(bench_end_to_end_mocap())
    out.update(bench_recorder())
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}, indent=1))


if __name__ == "__main__":
    main()
