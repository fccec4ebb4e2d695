"""Faults in the full stack (`udssc sim merge --fault ...`): no collision, recovery, and a run that never hangs.

Small scenarios (three or four cars) keep each run to a few seconds of simulated time; the ten-car
table of every fault is in the notes of the issue "Trust" (its commands are in the README).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from sim_harness.faults import FaultError, check_faults, parse_fault
from sim_harness.merge import run_merge
from sim_harness.scenario import load_scenario


def _small(cars_main: int, cars_secondary: int):
    sc = load_scenario().with_cars(cars_main, cars_secondary)
    return dataclasses.replace(sc, max_duration_s=40.0)


@pytest.mark.parametrize(("spec", "message"), [
    ("melt,car=m1", "unknown kind 'melt'"),
    ("mocap-loss,car=m1,at=2", "missing for="),
    ("mocap-loss,car=m1,at=x,for=1", "at must be a number"),
    ("kill-car,car=m1,at=-1", "finite number >= 0"),
    ("serial-errors,car=m1,rate=0.5", "rate must be in (0, 0.1]"),
    ("kill-mainframe,at=3,car=m1", "not one of at="),
])
def test_that_a_bad_fault_spec_names_what_is_wrong(spec: str, message: str) -> None:
    with pytest.raises(FaultError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_fault(spec)


def test_that_a_fault_on_a_car_the_scenario_lacks_is_refused() -> None:
    with pytest.raises(FaultError, match="no car 'm9'"):
        check_faults([parse_fault("kill-car,car=m9,at=1")], {"m1", "s1"})
    assert parse_fault("kill-car,car=m1,at=2").spec == "kill-car,car=m1,at=2,down=1"


@pytest.mark.slow
def test_that_a_killed_car_restarts_and_rejoins_and_a_car_losing_mocap_stops_and_resumes(tmp_path: Path) -> None:
    faults = (parse_fault("kill-car,car=m1,at=3,down=0.5"), parse_fault("mocap-loss,car=s1,at=2,for=2"))
    rep = run_merge(_small(2, 2), controller="optimal", out_dir=tmp_path, progress=False, record=False,
                    faults=faults, participant_timeout_s=20.0)
    assert rep["aborted"] == ""
    assert rep["collisions"] == 0 and rep["all_merged"]
    kill, loss = rep["faults"]
    assert kill["began_s"] == 3.0 and kill["ended_s"] == 3.5 and kill["recovered_s"] > 3.5  # it ran again
    assert loss["began_s"] >= 2.0 and loss["ended_s"] == 4.0
    assert loss["recovered_s"] > 4.0 and "never stopped" not in " ".join(loss["notes"])  # it stopped, then resumed


@pytest.mark.slow
def test_that_a_secure_mainframe_restarts_under_a_noisy_serial_line_and_the_queue_reforms(tmp_path: Path) -> None:
    faults = (parse_fault("kill-mainframe,at=4"), parse_fault("serial-errors,car=m2,rate=1e-2"))
    rep = run_merge(_small(2, 1), controller="optimal", out_dir=tmp_path, progress=False, record=False,
                    faults=faults, participant_timeout_s=20.0, secure=True)  # mTLS + access control too
    assert rep["aborted"] == ""
    assert rep["collisions"] == 0 and rep["all_merged"]
    restart, noise = rep["faults"]
    assert restart["began_s"] == 4.0 and "reconnected" in restart["notes"][0]
    assert noise["bit_flips"] > 0 and noise["car_counters"].get("serial_err_crc", 0) > 0
    assert sorted(v["queue_index"] for v in rep["vehicles"]) == [1, 2, 3]  # one identity each, re-formed


@pytest.mark.slow
def test_that_a_stalled_and_a_cut_zenoh_link_do_not_collide_and_the_cars_come_back(tmp_path: Path) -> None:
    faults = (parse_fault("zenoh-stall,car=m1,at=3,for=0.5"), parse_fault("zenoh-cut,car=s1,at=3,for=3"))
    rep = run_merge(_small(2, 1), controller="optimal", out_dir=tmp_path, progress=False, record=False,
                    faults=faults, participant_timeout_s=20.0)
    assert rep["aborted"] == ""
    assert rep["collisions"] == 0 and rep["all_merged"]
    stall, cut = rep["faults"]
    assert (stall["began_s"], stall["ended_s"]) == (3.0, 3.5) and stall["recovered_s"] is not None
    assert (cut["began_s"], cut["ended_s"]) == (3.0, 6.0) and cut["recovered_s"] is not None


@pytest.mark.slow
@pytest.mark.timeout(180)  # a hang fails here instead of stalling the suite
def test_that_a_hung_car_ends_the_run_with_a_report_naming_it(tmp_path: Path) -> None:
    rep = run_merge(_small(1, 1), controller="optimal", out_dir=tmp_path, progress=False, record=False,
                    faults=(parse_fault("freeze-car,car=s1,at=2"),), participant_timeout_s=3.0)
    assert "no SimReady" in rep["aborted"] and "s1" in rep["aborted"]
    assert not rep["all_merged"]
