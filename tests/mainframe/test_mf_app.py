"""The mainframe end to end: the CLI as a process, and the mocap and replay pose sources."""

from __future__ import annotations

import itertools
import math
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from mf_helpers import Collector, open_client, wait_router_sees_subscriber

from mainframe.config import MainframeConfig, MocapConfig, PosesConfig, ReplaySourceConfig
from mainframe.recorder import Recorder
from protocol.zenoh_v1 import KEY_ALL_POSES, Pose, encode, key_pose
from udssc.stopping import MAINFRAME_STOP_GRACE_S, STOP_BACKSTOP_S

CONFIGS = Path(__file__).resolve().parents[2] / "mainframe" / "configs"
UDSSC = [sys.executable, "-c", "import sys; from udssc.cli import main; sys.exit(main())"]


def test_that_udssc_mainframe_runs_with_a_config_and_stops_on_sigterm(endpoint: str) -> None:
    proc = subprocess.Popen([*UDSSC, "mainframe", "--config", str(CONFIGS / "dev.toml"), "--listen", endpoint],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith(f"mainframe listening on {endpoint}"), line
        from mainframe.cli import status_run

        st = status_run([endpoint])  # a client gets its FleetStatus: the router serves
        assert st is not None and st.cars == ()
        proc.send_signal(signal.SIGTERM)
        # a stuck stop ends at the grace with 128 + 15 and every thread's traceback on stderr
        _, err = proc.communicate(timeout=MAINFRAME_STOP_GRACE_S + STOP_BACKSTOP_S + 30)
        assert proc.returncode == 0, err[-6000:]
    finally:
        proc.kill()


def test_that_a_bad_config_exits_2_with_the_key_named(tmp_path: Path) -> None:
    bad = tmp_path / "m.toml"
    bad.write_text('[router]\nlease_ms = 2\n')
    r = subprocess.run([*UDSSC, "mainframe", "--config", str(bad)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "router.lease_ms" in r.stderr


@dataclass
class Q:
    w: float
    x: float
    y: float
    z: float


@dataclass
class RB:
    position: tuple[float, float, float]
    rotation: Q


class ScriptedMocap:
    """A libmotioncapture double that serves frames on demand (one per ``release``)."""

    def __init__(self) -> None:
        self.rigidBodies: dict[str, RB] = {}
        self._next: list[dict[str, RB]] = []
        self._cond = threading.Condition()

    def push(self, bodies: dict[str, RB]) -> None:
        with self._cond:
            self._next.append(bodies)
            self._cond.notify_all()

    def waitForNextFrame(self) -> None:  # noqa: N802 (the library's name)
        with self._cond:
            self._cond.wait_for(lambda: bool(self._next))
            self.rigidBodies = self._next.pop(0)


def test_that_the_mocap_source_publishes_per_car_poses_and_flags_a_missing_body(start_mainframe, endpoint):
    fake = ScriptedMocap()
    cfg = MainframeConfig(poses=PosesConfig(source="mocap", mocap=MocapConfig(bodies={"zumo1": "car1"})))
    mf = start_mainframe(cfg, mocap_connect=lambda kind, params: fake)
    with open_client(endpoint) as c:
        poses = Collector(Pose)
        c.declare_subscriber(KEY_ALL_POSES, poses)
        assert wait_router_sees_subscriber(mf.session, key_pose("car1"))
        fake.push({"zumo1": RB((0.5, 0.25, 0.03), Q(math.cos(0.2), 0.0, 0.0, math.sin(0.2)))})
        fake.push({})  # occluded
        assert poses.wait_for(lambda ps: any(not p.valid for p in ps) and any(p.valid for p in ps))
        first = next(p for p in poses.snapshot() if p.valid)
        assert (first.x_m, first.y_m, round(first.yaw_rad, 9)) == (0.5, 0.25, 0.4)
        missing = next(p for p in poses.snapshot() if not p.valid)
        assert missing.flags == ("missing",) and (missing.x_m, missing.y_m) == (0.5, 0.25)
        assert set(poses.keys) == {key_pose("car1")}
    fake.push({})  # let the reader thread return from its wait so stop() is quick


def test_that_the_replay_source_feeds_a_recording_through_the_pipeline(start_mainframe, endpoint, tmp_path):
    from mf_helpers import free_port

    from mainframe.config import RouterConfig
    from mainframe.router import open_router

    rec_ep = f"tcp/127.0.0.1:{free_port()}"
    path = tmp_path / "mocap.mcap"
    with open_router(RouterConfig(listen=(rec_ep,))) as r, Recorder(r, path) as rec:
        pub = r.declare_publisher("udssc/v1/sim/mocap/car3")
        for k in range(10):
            pub.put(encode(Pose("car3", 100.0 + k * 0.02, 0.01 * k, 0.0, 0.0)))
        assert rec.wait_received(10, 5.0)
    cfg = MainframeConfig(poses=PosesConfig(source="replay", replay=ReplaySourceConfig(path=str(path), speed=4.0)))
    got = Collector(Pose)
    with open_router(RouterConfig(listen=(endpoint,))) as router:
        router.declare_subscriber(KEY_ALL_POSES, got)  # local to the router: listening before the first pose
        start_mainframe(cfg, session=router)
        assert got.wait_for(lambda ps: len([p for p in ps if p.valid]) == 10)
    valid = [p for p in got.snapshot() if p.valid]
    assert [p.x_m for p in valid] == [0.01 * k for k in range(10)]
    assert all(abs((b.t_capture_s - a.t_capture_s) - 0.005) < 1e-6 for a, b in itertools.pairwise(valid))
