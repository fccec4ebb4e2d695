"""`udssc sim merge` never hangs on its router: an endpoint that cannot be listened on ends the run at
once, non-zero, with one line naming it and why (the mainframe's own words when it is the one that
failed); a car that stops answering ends the run naming it (real processes, a real router)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from protocol import zenoh_v1 as z


def _merge(tmp_path: Path, *args: str, timeout_s: float = 90.0) -> subprocess.CompletedProcess[str]:
    """Run ``udssc sim merge``; a run that outlives ``timeout_s`` is the hang this file guards against."""
    try:
        return subprocess.run([sys.executable, "-m", "udssc.cli", "sim", "merge", "--out", str(tmp_path / "out"),
                               "--no-progress", *args], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(f"udssc sim merge {' '.join(args)} hung for {timeout_s} s: {exc.stderr!r}") from None


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(120)
def test_that_an_address_not_on_this_machine_ends_the_run_with_the_mainframes_reason(tmp_path: Path) -> None:
    r = _merge(tmp_path, "--zenoh-listen", "tcp/192.0.2.1:7447", "--duration", "2")
    assert r.returncode == 1, r.stderr
    assert "tcp/192.0.2.1:7447" in r.stderr and "Cannot assign requested address" in r.stderr, r.stderr
    assert "udssc mainframe:" in r.stderr  # the mainframe's message, not only in its log
    assert "Traceback" not in r.stderr


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("endpoint", "why"), [("tcp/127.0.0.1:99999", "invalid port 99999: outside 0..65535"),
                                               ("garbage", "must look like 'tcp/<host>:<port>'"),
                                               ("tcp/127.0.0.1:http", "invalid port 'http': not a number")])
def test_that_an_endpoint_that_cannot_be_one_is_refused_naming_it(tmp_path: Path, endpoint: str, why: str) -> None:
    r = _merge(tmp_path, "--zenoh-listen", endpoint, "--duration", "2")
    assert r.returncode == 1 and endpoint in r.stderr and why in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "out" / "work-optimal" / "mainframe.log").exists()  # refused before any process


@pytest.mark.timeout(120)
def test_that_a_port_another_router_listens_on_is_refused_not_joined(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(z.make_config("router", listen=[endpoint])):  # another run's router
        r = _merge(tmp_path, "--zenoh-listen", endpoint, "--duration", "2")
    assert r.returncode == 1 and endpoint in r.stderr and "in use" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.timeout(300)
def test_that_a_car_that_stops_answering_ends_the_run_non_zero_naming_it(tmp_path: Path) -> None:
    r = _merge(tmp_path, "--cars-main", "2", "--cars-secondary", "1", "--duration", "20",
               "--fault", "freeze-car,car=s1,at=1", "--participant-timeout", "3", timeout_s=240.0)
    assert r.returncode == 1, r.stderr[-3000:]
    assert "run ended early" in r.stderr and "['s1']" in r.stderr and "within 3.0 s" in r.stderr, r.stderr[-3000:]
    assert "Traceback" not in r.stderr


@pytest.mark.timeout(60)
def test_that_the_barrier_ends_at_its_timeout_while_the_joined_cars_keep_announcing() -> None:
    # step 0: every car that has joined says so every 0.5 s until the first clock, so samples keep
    # coming while one car never joins (its port held by another process): the wait must still end
    import threading

    from sim_harness.merge import Lockstep, SimError

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    lockstep = Lockstep()
    stop = threading.Event()
    with zenoh.open(z.make_config("router", listen=[endpoint])) as router, \
            zenoh.open(z.make_config("client", connect=[endpoint])) as car:
        sub = router.declare_subscriber(z.KEY_ALL_SIM_READY, lockstep.on_sample)
        pub = car.declare_publisher(z.key_sim_ready("m1"))

        def announce() -> None:  # m1, joined, as a car announces itself (faster, to keep the queue full)
            while not stop.wait(0.05):
                pub.put(z.encode(z.SimReady("m1", 0, 0.0, 7)))

        th = threading.Thread(target=announce, daemon=True)
        th.start()
        outcome: list[BaseException | dict] = []

        def wait() -> None:
            try:
                outcome.append(lockstep.wait(0, {"m1", "s1"}, {}, timeout_s=1.0))
            except SimError as exc:
                outcome.append(exc)

        waiter = threading.Thread(target=wait, daemon=True)
        waiter.start()
        waiter.join(20.0)
        stop.set()
        th.join()
        sub.undeclare()
    assert outcome, "the barrier never ended while m1 kept announcing"
    assert isinstance(outcome[0], SimError) and "['s1']" in str(outcome[0]) and "within 1.0 s" in str(outcome[0])
