"""The operator page against a running simulation (full engine): one click on E-STOP, every car
braking within 100 ms of simulated time."""

from __future__ import annotations

import dataclasses
import json
import re
import threading
from pathlib import Path
from typing import Any

import pytest
from live_helpers import page_loads, wait_until
from mf_helpers import free_port
from selenium.webdriver.common.by import By

from mainframe.recorder import read_messages
from protocol import zenoh_v1 as z
from sim_harness.merge import run_merge
from sim_harness.scenario import load_scenario


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_that_an_estop_click_during_a_run_stops_every_car_within_100_ms_of_simulated_time(
        tmp_path: Path, browser: Any, capsys: pytest.CaptureFixture[str]) -> None:
    sc = dataclasses.replace(load_scenario().with_cars(2, 1), max_duration_s=30.0)
    port = free_port()
    out: dict[str, Any] = {}
    run = threading.Thread(target=lambda: out.update(report=run_merge(
        sc, controller="optimal", out_dir=tmp_path, progress=False, realtime=True, duration_s=12.0,
        web=("127.0.0.1", port))), daemon=True)
    run.start()
    # the run prints the page's address with its token (as `udssc sim merge --web` shows it to a person)
    err: list[str] = []
    printed = wait_until(lambda: err.append(capsys.readouterr().err) or re.search(
        rf"operator page on (http://127\.0\.0\.1:{port}/#token=\S+)", "".join(err)), timeout=60.0)
    assert printed, "the run did not print the operator page's address"
    wait_until(lambda: page_loads(browser, port, printed.group(1).split("#token=")[1]), timeout=60.0)
    # every car is driving (the page shows them running), then one click
    wait_until(lambda: _states(browser) == {"m1": "running", "m2": "running", "s1": "running"}, timeout=60.0)
    browser.save_screenshot(str(tmp_path / "page-before-estop.png"))
    browser.find_element(By.ID, "btn-estop").click()
    run.join(200)
    assert "report" in out and out["report"]["aborted"] == ""
    # the recording (this process's session): when the estop went out in simulated time, and when each
    # car said it was braking (telemetry goes out at once on a state change)
    t_sim = None
    t_estop = None
    braking: dict[str, float] = {}
    for m in read_messages(tmp_path / "run.mcap"):
        if m.topic == z.KEY_SIM_CLOCK_CARS:
            t_sim = json.loads(m.data)["t_s"]
        elif m.topic.startswith(z.PREFIX + "/fleet/cmd/") and json.loads(m.data)["cmd"] == "estop":
            t_estop = t_estop if t_estop is not None else t_sim
        elif m.topic.startswith(z.PREFIX + "/car/") and m.topic.endswith("/telemetry") and t_estop is not None:
            tel = z.decode(z.CarTelemetry, m.data)
            if tel.state in ("stopping", "stopped") and tel.car_id not in braking:
                braking[tel.car_id] = tel.t_s
    assert t_estop is not None, "the click never reached the simulation's session"
    assert set(braking) == {"m1", "m2", "s1"}
    print(f"estop at t={t_estop:.2f} s (simulated); braking: {braking}")
    assert all(t - t_estop <= 0.1 + 1e-9 for t in braking.values()), (t_estop, braking)


def _states(browser: Any) -> dict[str, str]:
    """Each car's state in the fleet table (read in one go: the page redraws the rows all the time)."""
    return browser.execute_script(
        "return Object.fromEntries([...document.querySelectorAll('#fleet tbody tr')]"
        ".map(tr => [tr.dataset.car, tr.dataset.state]));")
