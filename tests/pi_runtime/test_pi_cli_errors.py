"""`udssc car` as an operator meets it when something is wrong: it says so at once, and SIGTERM always works."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from test_pi_lap import CAR, free_port, spawn_car, write_config

from pi_runtime.cli import run
from pi_runtime.config import load_config
from protocol import zenoh_v1 as z


def _wait_for(log: Path, text: str, timeout_s: float = 20.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        content = log.read_text() if log.exists() else ""
        if text in content:
            return content
        time.sleep(0.1)
    raise AssertionError(f"{text!r} never appeared in the car's log:\n{content[-2000:]}")


@pytest.mark.timeout(90)
def test_that_an_unreachable_router_and_a_missing_port_are_reported_and_sigterm_still_stops(tmp_path: Path) -> None:
    cfg, log = tmp_path / "car.toml", tmp_path / "car.log"
    write_config(cfg, str(tmp_path / "ttyNONE"), f"tcp/127.0.0.1:{free_port()}", "wall")
    proc = spawn_car(cfg, log)
    try:
        _wait_for(log, "unreachable")
        text = _wait_for(log, "cannot open the firmware's port")
        assert "ttyNONE" in text
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0, log.read_text()[-2000:]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "Traceback" not in log.read_text()


@pytest.mark.timeout(60)
def test_that_a_road_the_map_does_not_have_is_refused_before_anything_is_opened(tmp_path: Path) -> None:
    cfg, log = tmp_path / "car.toml", tmp_path / "car.log"
    write_config(cfg, str(tmp_path / "ttyNONE"), f"tcp/127.0.0.1:{free_port()}", "wall")
    cfg.write_text(cfg.read_text().replace('road = "main"', 'road = "mian"'))
    proc = spawn_car(cfg, log)
    assert proc.wait(timeout=30) == 2
    text = log.read_text()
    assert "map.road" in text and "'mian'" in text and "Traceback" not in text


@pytest.mark.timeout(60)
def test_that_a_second_car_with_a_taken_id_is_refused(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg_path = tmp_path / "car.toml"
    write_config(cfg_path, str(tmp_path / "ttyNONE"), endpoint, "wall")
    cfg = load_config(cfg_path)
    with zenoh.open(z.make_config("router", listen=[endpoint])) as router, \
            zenoh.open(z.make_config("client", connect=[endpoint])) as first:
        token = first.liveliness().declare_token(z.key_liveliness(CAR))  # the car already running
        deadline = time.monotonic() + 10.0  # until the router has the token (its declaration travels)
        while not list(router.liveliness().get(z.key_liveliness(CAR), timeout=0.2)):
            assert time.monotonic() < deadline, "the router never saw the first car's token"
        result: list[int] = []
        th = threading.Thread(target=lambda: result.append(run(cfg, threading.Event())), daemon=True)
        th.start()
        th.join(30)
        token.undeclare()
    assert result == [3]


def test_that_the_cli_exits_2_on_a_config_error(tmp_path: Path) -> None:
    cfg = tmp_path / "car.toml"
    cfg.write_text('id = "c1"\n[limits]\nv_max_mps = -1\n')
    r = subprocess.run([sys.executable, "-m", "udssc.cli", "car", "--config", str(cfg)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "limits.v_max_mps" in r.stderr and "Traceback" not in r.stderr
