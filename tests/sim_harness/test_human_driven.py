"""Human-driven cars among the automated ones (docs/safety.md, "Human-driven cars"): a driver model
that shares nothing and ignores the zone protocol; the automated cars cope from motion capture."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim_harness.scenario import ScenarioError, load_scenario

HUMANS = ("m2", "s3")  # one on the priority road, one that must give way


def test_that_ten_cars_with_two_human_drivers_all_get_through_without_touching(tmp_path: Path) -> None:
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "udssc.cli", "sim", "merge", "--engine", "fast", "--human-driven",
                          ",".join(HUMANS), "--max-duration", "90", "--out", str(out), "--no-progress"],
                         capture_output=True, text=True, timeout=280)
    assert run.returncode == 0, run.stderr[-2000:]
    report = json.loads((out / "report.json").read_text())
    assert report["collisions"] == 0 and report["near_misses"] == 0, report["safety_events"]
    assert report["all_through"]
    cars = {v["id"]: v for v in report["vehicles"]}
    for human in HUMANS:  # it shared nothing and took no queue place; the others planned without it
        assert cars[human]["queue_index"] == 0 and cars[human]["planned_tm"] == 0.0, cars[human]
        assert cars[human]["tm"] is not None  # it drove through the zone all the same
    automated = [v for cid, v in cars.items() if cid not in HUMANS]
    assert all(v["queue_index"] >= 1 and v["planned_tm"] > 0 for v in automated)
    assert sum(v["shield_interventions"] for v in automated) >= 1  # they gave way to what they measured


def test_that_a_human_driven_car_must_be_a_car_of_the_scenario() -> None:
    sc = load_scenario("merge")
    with pytest.raises(ScenarioError, match="human_driven: no car 'x9'"):
        dataclasses.replace(sc, human_driven=("m1", "x9")).validate()
    assert dataclasses.replace(sc, human_driven=("m1",)).car_config("m1").driver.kind == "human"
    assert sc.car_config("m1").driver.kind == "automated"
    back = sc.to_toml_dict()
    assert "human_driven" not in back
    assert dataclasses.replace(sc, human_driven=("s2",)).to_toml_dict()["human_driven"] == ["s2"]


def test_that_a_sweep_draws_its_human_drivers_reproducibly_and_holds_them_to_no_coordination_rule() -> None:
    from sim_harness.sweep import failure_reasons, generate_all, load_ranges

    ranges = load_ranges()
    assert ranges.human_driven == (0, 0) and all(not d.scenario.human_driven for d in generate_all(ranges, range(4)))
    with_humans = dataclasses.replace(ranges, human_driven=(1, 3))
    draws = generate_all(with_humans, range(12))
    assert draws == generate_all(with_humans, range(12))  # a pure function of (master seed, k)
    counts = {len(d.scenario.human_driven) for d in draws}
    assert counts <= {1, 2, 3} and len(counts) > 1
    for d in draws:
        ids = {p.car_id for p in d.scenario.car_placements()}
        assert set(d.scenario.human_driven) <= ids and d.params()["human_driven"] == len(d.scenario.human_driven)
    row = {"controller": "optimal", "promises_bounds": True, "all_merged": True, "collisions": 0, "near_misses": 0,
           "lateral_conflicts": 1, "stalls": 2, "bound_violations": 3, "min_lane_gap_m": 0.2, "delta_m": 0.3}
    assert failure_reasons({**row, "human_driven": 0}) == ["delta_breach", "lateral_conflicts", "stalls",
                                                           "bound_violations"]
    assert failure_reasons({**row, "human_driven": 2}) == []  # a person's gaps are the person's
    assert failure_reasons({**row, "human_driven": 2, "collisions": 1}) == ["collisions"]
