"""Fixtures of the ROS 2 tests: the real rclpy of the ``ros2`` extra (skipped only where its wheels
cannot be imported; ``make test`` installs them), a plain rclpy node in its own context, and a real
``udssc sim merge`` with the bridge attached as its own process."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("rclpy", reason="the ROS 2 wheels of the ros2 extra are not installed")
pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs not built (python -m mainframe.ros2.msgs_build)")
pytest.importorskip("mcap_ros2", reason="mcap-ros2-support of the ros2 extra is not installed")

sys.path.insert(0, str(Path(__file__).parent))  # ros2_helpers, next to this file (tests/ is not a package)
from ros2_helpers import RosProbe, free_port, stop_process, wait_port


@pytest.fixture
def probe() -> Iterator[RosProbe]:
    p = RosProbe()
    yield p
    p.close()


@pytest.fixture(scope="module")
def sim_with_bridge(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """``udssc sim merge`` (4 cars, looping for 120 simulated s) on a known port, and ``udssc ros2
    bridge`` connected to it, each its own process; stopped (SIGTERM) at teardown."""
    out = tmp_path_factory.mktemp("sim")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sim_log = (out / "sim.log").open("w")
    sim = subprocess.Popen([sys.executable, "-m", "udssc.cli", "sim", "merge", "--cars-main", "2", "--cars-secondary",
                            "2", "--duration", "120", "--zenoh-listen", endpoint, "--no-progress", "--out", str(out)],
                           stdout=sim_log, stderr=subprocess.STDOUT, env=env)
    procs = [sim]
    try:
        assert wait_port(port, 60), f"the simulation's router never listened: {(out / 'sim.log').read_text()[-2000:]}"
        bridge_log = (out / "bridge.log").open("w")
        bridge = subprocess.Popen([sys.executable, "-m", "udssc.cli", "ros2", "bridge", "--connect", endpoint],
                                  stdout=bridge_log, stderr=subprocess.STDOUT, env=env)
        procs.append(bridge)
        yield {"endpoint": endpoint, "out": out, "sim": sim, "bridge": bridge}
    finally:
        for p in reversed(procs):
            stop_process(p)
        sim_log.close()


@pytest.fixture
def tmp_out(tmp_path: Path) -> Path:
    return tmp_path
