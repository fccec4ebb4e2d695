"""``udssc sim merge`` exits non-zero for every rule a sweep fails a run by, and names it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from sim_harness.cli import run_failures
from sim_harness.engines import run_scenario
from sim_harness.scenario import load_scenario


def test_that_every_broken_rule_is_named(tmp_path: Path) -> None:
    sc = dataclasses.replace(load_scenario("merge").with_cars(1, 1), seed=3)
    report = run_scenario(sc, controller="optimal", engine="fast", out_dir=tmp_path)
    city = sc.city()
    assert run_failures(report, city) == []
    broken = {**report, "stalls": 2, "bound_violations": 1, "lateral_conflicts": 1, "near_misses": 1}
    said = run_failures(broken, city)
    assert said == ["1 near miss(es)", "1 lateral conflict(s) in a merging zone",
                    "2 stall(s) (a car standing in a control or merging zone)",
                    "1 bound violation(s) (the controller promises the bounds)"]
    # the baseline promises no bounds: standing at its line and leaving v_min are its strategy
    assert run_failures({**broken, "controller": "baseline"}, city) == [
        "1 near miss(es)", "1 lateral conflict(s) in a merging zone"]
    # an injected fault stops cars on purpose: the bounds it breaks are not the controller's
    assert run_failures({**broken, "faults": [{"spec": "mocap-loss,car=m1,at=1,for=1"}]}, city) == [
        "1 near miss(es)", "1 lateral conflict(s) in a merging zone"]
    # among human drivers: only what touches, nearly touches or never gets through
    human = {**broken, "params": {**report["params"], "human_driven": ["m1"]}}
    assert run_failures(human, city) == ["1 near miss(es)"]


def test_that_ctrl_c_ends_a_run_with_the_report_so_far_and_exit_130(tmp_path: Path) -> None:
    import json
    import signal
    import subprocess
    import sys

    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "udssc.cli", "sim", "merge", "--engine", "fast", "--duration", "600",
                             "--out", str(out), "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout is not None
        assert "Ctrl-C ends it" in proc.stdout.readline()  # running, its handler in place
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "interrupted at t = " in err
    report = json.loads((out / "report.json").read_text())
    assert report["aborted"].startswith("interrupted at t = ") and 0 < report["sim_time_s"] < 600
