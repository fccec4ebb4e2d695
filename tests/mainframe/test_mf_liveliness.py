"""A car whose session dies leaves the queue within the lease (measured with a real subprocess)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import replace

import pytest
from mf_helpers import ZONE, Collector, open_client, share_info, wait_matching, wait_router_sees_subscriber, zone_pose

from mainframe.config import MainframeConfig, PosesConfig, RouterConfig
from protocol.zenoh_v1 import QueueSnapshot, encode, key_queue, key_sim_pose_input

LEASE_MS = 1000

CAR = textwrap.dedent("""
    import sys, threading, zenoh
    from mainframe.router import client_config
    from protocol.zenoh_v1 import key_liveliness
    conf = client_config([sys.argv[1]], lease_ms=int(sys.argv[3]), keep_alive=4)
    s = zenoh.open(conf)
    token = s.liveliness().declare_token(key_liveliness(sys.argv[2]))
    print("ready", flush=True)
    threading.Event().wait()
""")


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP])
def test_that_a_dead_car_leaves_the_queue_within_the_lease(start_mainframe, endpoint, sig):
    # SIGKILL: the kernel closes the socket (a crashed process); SIGSTOP: the socket stays open and
    # silent, like a Pi that dropped off the Wi-Fi, so only the lease can detect it
    cfg = MainframeConfig(router=replace(RouterConfig(), lease_ms=LEASE_MS), poses=PosesConfig(source="sim"))
    mf = start_mainframe(cfg)
    car = subprocess.Popen([sys.executable, "-c", CAR, endpoint, "k1", str(LEASE_MS)], stdout=subprocess.PIPE,
                           text=True)
    try:
        assert car.stdout is not None and car.stdout.readline().strip() == "ready"
        with open_client(endpoint) as world:
            snaps = Collector(QueueSnapshot)
            world.declare_subscriber(key_queue(ZONE.id), snaps)
            assert wait_router_sees_subscriber(mf.session, key_queue(ZONE.id))
            pub = world.declare_publisher(key_sim_pose_input("k1"))
            assert wait_matching(pub)
            assert share_info(world, mf, "k1", "main")
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and not snaps.wait_for(
                    lambda s: bool(s) and any(e.car_id == "k1" for e in s[-1].entries), 0.05):
                pub.put(encode(zone_pose("k1", "main", 0.3, time.time())))  # until its token has arrived too
            assert any(e.car_id == "k1" for e in snaps.snapshot()[-1].entries)
            n = len(snaps.snapshot())
            t_kill = time.monotonic()
            os.kill(car.pid, sig)
            assert snaps.wait_for(lambda s: any(not q.entries for q in s[n:]), 2 * LEASE_MS / 1000 + 2)
            detected = time.monotonic() - t_kill
            print(f"{signal.Signals(sig).name}: car removed {detected * 1000:.0f} ms after the signal "
                  f"(lease {LEASE_MS} ms)")
            assert detected < LEASE_MS / 1000 + 0.5
            if sig == signal.SIGSTOP:
                assert detected > 0.3 * LEASE_MS / 1000  # really the lease, not a closed socket
            assert mf.counters["liveliness_down"] == 1
    finally:
        car.kill()
        car.wait(5)
