"""SIGTERM and SIGINT end a car promptly in every state: a lockstep step's wait for its firmware, a
port-retry loop, a main thread that never comes back (real processes, real signals, real ptys)."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import zenoh
from fake_firmware import FakeFirmware
from test_pi_lap import CAR, free_port, write_config

from protocol import zenoh_v1 as z
from sim_harness.firmware import EmulatedFirmware
from udssc.stopping import CAR_STOP_GRACE_S as STOP_GRACE_S

ROOT = Path(__file__).resolve().parents[2]


def _spawn_car(cfg: Path, log: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "udssc.cli", "car", "--config", str(cfg), "--log-level", "DEBUG"],
                            stdout=log.open("w"), stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _wait_log(log: Path, text: str, proc: subprocess.Popen, timeout_s: float = 60.0) -> str:
    """The log once ``text`` is in it (the condition a test waits for); fails if the car exits first."""
    deadline = time.monotonic() + timeout_s
    while True:
        content = log.read_text()
        if text in content:
            return content
        assert proc.poll() is None, f"the car exited ({proc.returncode}) before {text!r}:\n{content[-3000:]}"
        assert time.monotonic() < deadline, f"{text!r} never appeared in the car's log:\n{content[-3000:]}"
        time.sleep(0.05)  # polling a file: the log has no notification


def _stop_within(proc: subprocess.Popen, log: Path, signum: int = signal.SIGTERM) -> tuple[int, float]:
    """Send ``signum``; (exit code, seconds to exit). Fails if the car outlives twice its grace."""
    t0 = time.monotonic()
    proc.send_signal(signum)
    try:
        code = proc.wait(timeout=2 * STOP_GRACE_S + 3.0)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"the car ignored signal {signum}:\n{log.read_text()[-3000:]}") from None
    return code, time.monotonic() - t0


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.mark.timeout(120)
def test_that_sigterm_ends_a_lockstep_car_waiting_for_its_firmware_at_once(tmp_path: Path) -> None:
    # the step's wait for firmware time would last service.sim_timeout_s (60 s here): a stop ends it
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg, log = tmp_path / "car.toml", tmp_path / "car.log"
    ready: queue.Queue[z.SimReady] = queue.Queue()
    stats = z.DecodeStats()
    with zenoh.open(z.make_config("router", listen=[endpoint])) as session, EmulatedFirmware() as fw:
        sub = session.declare_subscriber(z.key_sim_ready(CAR), lambda s: (m := stats.decode(
            z.SimReady, s.payload.to_bytes())) and ready.put(m))
        clock = session.declare_publisher(z.KEY_SIM_CLOCK_CARS)
        write_config(cfg, fw.port, endpoint, "sim")
        cfg.write_text(cfg.read_text() + "sim_timeout_s = 60.0\n")  # (the last section is [service])
        proc = _spawn_car(cfg, log)
        try:
            assert ready.get(timeout=60.0).step == 0  # joined: port open, request_hello written
            clock.put(z.encode(z.SimClock(1, 1.0, 0.02)))  # the firmware is never stepped to 980 ms
            _wait_log(log, "step 1: waiting for firmware time", proc)
            code, took = _stop_within(proc, log)
        finally:
            _kill(proc)
            sub.undeclare()
    text = log.read_text()
    assert code == 0, text[-3000:]  # the graceful stop, not the forced exit
    assert took < STOP_GRACE_S, f"{took:.2f} s"
    assert "Traceback" not in text and "fault" not in text.lower().split("signal 15")[-1], text[-3000:]


@pytest.mark.timeout(120)
def test_that_a_car_whose_port_is_gone_stops_at_once_and_never_takes_a_reused_pty(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg, log = tmp_path / "car.toml", tmp_path / "car.log"
    first = EmulatedFirmware(realtime=True)  # the car's own board (the firmware's C core)
    port = first.start()
    spare: list[FakeFirmware] = []  # other programs' ptys: they only record what reaches them
    with zenoh.open(z.make_config("router", listen=[endpoint])):
        write_config(cfg, port, endpoint, "wall")
        proc = _spawn_car(cfg, log)
        try:
            _wait_log(log, "connected", proc)
            first.stop()  # the board is gone; the car retries its port
            _wait_log(log, "cannot open the firmware's port", proc)
            # another program's pseudo-terminal gets the freed number (the kernel hands out the lowest)
            while not spare or spare[-1].port != port:
                assert len(spare) < 64, f"no new pty took {port}"
                spare.append(FakeFirmware())
                spare[-1].start()
            _wait_log(log, "refusing it", proc)
            code, took = _stop_within(proc, log)
        finally:
            _kill(proc)
            first.stop()
            for fw in spare:
                fw.unplug()
    text = log.read_text()
    assert spare[-1].received == [], "the car wrote to another program's pty"
    assert code == 0 and took < STOP_GRACE_S, (code, took, text[-3000:])
    assert "Traceback" not in text


_STUCK = textwrap.dedent("""
    import logging, sys, threading
    sys.path.insert(0, {root!r})
    from udssc.stopping import StopSignals
    logging.basicConfig(level="INFO")
    stop = threading.Event()
    StopSignals(stop).install()
    print("installed", flush=True)
    threading.Event().wait()  # a main thread that never comes back to look at ``stop``
""")


def _stuck_process() -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", _STUCK.format(root=str(ROOT))], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "installed"
    return proc


@pytest.mark.timeout(60)
def test_that_a_stop_that_never_finishes_ends_the_process_after_the_grace_naming_where_it_hung() -> None:
    proc = _stuck_process()
    try:
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=2 * STOP_GRACE_S + 3.0)
        took = time.monotonic() - t0
    finally:
        _kill(proc)
    err = proc.stderr.read() if proc.stderr else ""
    assert code == 128 + signal.SIGTERM, err
    assert STOP_GRACE_S * 0.9 <= took < STOP_GRACE_S + 1.0, f"{took:.2f} s"
    assert "still stopping" in err and "in <module>" in err, err


@pytest.mark.timeout(60)
def test_that_a_second_signal_ends_the_process_at_once() -> None:
    proc = _stuck_process()
    try:
        proc.send_signal(signal.SIGINT)
        assert proc.stderr is not None
        while "stopping" not in proc.stderr.readline():  # the first signal was heard
            assert proc.poll() is None
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=2 * STOP_GRACE_S + 3.0)
        took = time.monotonic() - t0
    finally:
        _kill(proc)
    assert code == 128 + signal.SIGTERM
    assert took < STOP_GRACE_S / 2, f"{took:.2f} s"
