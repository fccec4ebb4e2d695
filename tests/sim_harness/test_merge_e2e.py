"""``udssc sim merge`` end to end: real car processes, a real mainframe process (the Zenoh
router), the firmware emulator on pseudo-terminals, lockstep through Zenoh (issue: the main job)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from sim_harness.cli import merge_main
from sim_harness.report import WALL_CLOCK_FIELDS

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """The ten-car run of the full stack (the reference engine), recorded."""
    out = tmp_path_factory.mktemp("merge")
    assert merge_main(["--out", str(out), "--no-progress"]) == 0
    return out, json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def compare(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict]:
    """``--compare``: baseline and optimal with the same seed (the fast engine: the controllers are
    compared here; that the engines agree is test_engines')."""
    out = tmp_path_factory.mktemp("compare")
    assert merge_main(["--compare", "--engine", "fast", "--out", str(out), "--no-progress"]) == 0
    return json.loads((out / "report-optimal.json").read_text()), json.loads(
        (out / "report-baseline.json").read_text())


def test_that_the_optimal_controller_merges_all_ten_cars_safely(full_run) -> None:
    _, opt = full_run
    assert opt["schema"] == "udssc.merge.report/1" and opt["controller"] == "optimal"
    assert len(opt["vehicles"]) == 10
    assert sorted(v["road"] for v in opt["vehicles"]) == ["main"] * 5 + ["secondary"] * 5
    assert opt["all_merged"] and all(v["tf"] is not None for v in opt["vehicles"])
    assert opt["collisions"] == 0
    assert opt["lateral_conflicts"] == 0
    assert opt["min_rear_gap_m"] >= opt["params"]["delta"] - 0.02
    for v in opt["vehicles"]:
        assert v["tracking_rms_m"] < 0.01, v["id"]
        assert v["t0"] < v["tm"] < v["tf"]
        ref, meas = v["reference"], v["measured"]
        assert len(meas["t"]) >= 20 * (v["tf"] - v["t0"]) - 1  # sampled at >= 20 Hz
        assert len(ref["t"]) >= 20 * (v["tf"] - v["t0"]) - 1
        # the commanded profile respects the bounds of the scenario
        p = opt["params"]
        assert all(p["u_min"] - 1e-6 <= u <= p["u_max"] + 1e-6 for u in ref["u"])
    # merging-zone entries are separated as the recursion demands (FIFO queue order)
    order = sorted(opt["vehicles"], key=lambda v: v["tm"])
    assert [v["queue_index"] for v in order] == sorted(v["queue_index"] for v in order)


def test_that_the_optimal_controller_beats_the_baseline(compare) -> None:
    opt, base = compare
    assert base["all_merged"] and base["collisions"] == 0
    saving = 1 - opt["merge_completion_s"] / base["merge_completion_s"]
    assert saving >= 0.15  # the seed measured 18.7 % on real cars
    assert opt["energy"]["sum_u2"] < base["energy"]["sum_u2"]
    assert opt["seed"] == base["seed"]


def test_that_the_run_leaves_figures_and_a_readable_recording(full_run) -> None:
    out, opt = full_run
    for name in ("trajectories.png", "soc.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with (out / "run.mcap").open("rb") as f:
        topics = {ch.topic for _, ch, _ in make_reader(f).iter_messages()}
    assert "udssc/v1/pose/m1" in topics and "udssc/v1/coord/merge1/queue" in topics
    assert "udssc/v1/car/s5/info" in topics
    assert opt["recording"]["samples"] > 0


def test_that_the_same_seed_gives_the_same_report(tmp_path: Path) -> None:
    reports = []
    for run in ("a", "b"):
        out = tmp_path / run
        assert merge_main(["--cars-main", "1", "--cars-secondary", "1", "--seed", "7", "--out", str(out),
                           "--no-progress"]) == 0
        reports.append(json.loads((out / "report.json").read_text()))
    a, b = ({k: v for k, v in r.items() if k not in WALL_CLOCK_FIELDS} for r in reports)
    assert a == b
    assert a["seed"] == 7 and a["vehicles"][0]["measured"]["t"]
