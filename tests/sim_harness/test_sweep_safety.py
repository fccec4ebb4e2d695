"""``udssc sim sweep`` and untrusted controllers: the plugin counters in the table, and what fails a
run (a collision, a near miss, a delta breach, each named). A plugin that answers at random every
tick runs a small sweep: the sandbox falls back, nobody collides or comes near."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from protocol.citymap import load_map
from sim_harness.merge import write_toml
from sim_harness.sweep import (
    COLUMNS,
    DELTA_TOL_M,
    PLUGIN_COUNTERS,
    delta_breach,
    failure_reasons,
    lane_gap_m,
    load_ranges,
    report_metrics,
)

RANDOM_PLUGIN = '''
import math
import random

from pi_runtime.controllers.api import Decision, Share
from pi_runtime.controllers.optimal import OptimalController


class RandomOutputs(OptimalController):
    """Answers every decision at random: accelerations in and far out of the bounds, NaN and inf,
    references, and announcements of any queue place and t_m. Seeded by the car's id, so a run is
    reproducible."""

    def __init__(self, params=None):
        super().__init__(params)
        self.rng = None

    def decide(self, ctx, memo):
        if self.rng is None:
            self.rng = random.Random(f"random-outputs:{ctx.car_id}")
        r = self.rng
        u = r.choice([r.uniform(-0.5, 0.5), r.uniform(-50.0, 50.0), math.nan, math.inf, -math.inf])
        share = None
        if r.random() < 0.5:
            t_m = r.choice([r.uniform(-10.0, 1e6), ctx.now_s + r.uniform(-5.0, 30.0), math.nan])
            share = Share(r.randint(0, 3), r.randint(0, 2), t_m, r.choice([0.0, t_m + r.uniform(-2.0, 5.0)]),
                          r.random() < 0.5)
        if r.random() < 0.2:
            return Decision(u, p_m=ctx.pos.p_m + r.uniform(-1.0, 1.0), v_mps=r.uniform(-1.0, 1.0), share=share)
        return Decision(u, share=share)
'''


def install_random_plugin(root: Path) -> Path:
    """A distribution registering ``random_outputs`` under udssc.controllers, as pip would leave it
    (put ``root`` on PYTHONPATH)."""
    info = root / "random_outputs_plugin-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: random-outputs-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[udssc.controllers]\n"
                                           "random_outputs = random_outputs_plugin:RandomOutputs\n")
    (root / "random_outputs_plugin.py").write_text(textwrap.dedent(RANDOM_PLUGIN))
    return root


def _small_ranges(path: Path) -> Path:
    """Three to five cars on the merge map, near the zone: a few seconds of fast engine each."""
    d = load_ranges().to_toml_dict()
    d.update(runs=3, master_seed=11)
    d["cars"]["total"] = [3, 5]
    d["placement"].update(spacing_m=[0.3, 0.5], jitter_m=[0.0, 0.1], lead_gap_m=[0.05, 0.3])
    d["limits"]["v_cruise_mps"] = [0.25, 0.3]
    write_toml(path, d)
    return path


def test_a_sweep_of_a_plugin_that_answers_at_random_fills_the_counters_and_nobody_collides(tmp_path: Path) -> None:
    root = install_random_plugin(tmp_path / "site")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), *(p for p in sys.path if p)])}
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "udssc.cli", "sim", "sweep", "--ranges",
                          str(_small_ranges(tmp_path / "small.toml")), "--controllers", "random_outputs",
                          "--engine", "fast", "--jobs", "2", "--out", str(out), "--no-progress"],
                         env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode in (0, 3), run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    with (out / "sweep.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == COLUMNS
    assert len(rows) == 3 and {r["controller"] for r in rows} == {"random_outputs"}
    for r in rows:
        assert r["error"] == "", r["error"]
        assert all(r[name] != "" for name in PLUGIN_COUNTERS), r  # filled from the report, 0 or more
        assert int(r["fallbacks"]) > 0 and int(r["plugin_errors"]) > 0, r  # the sandbox caught it
        assert r["collisions"] == "0" and r["near_misses"] == "0", r
        assert float(r["delta_m"]) == 0.3 and r["min_lane_gap_m"] != ""  # 3+ cars: someone follows
        assert not delta_breach({"min_lane_gap_m": float(r["min_lane_gap_m"]), "delta_m": 0.3}), r
    # the failure files (a run the fallback did not bring through) name no safety rule
    for p in (out / "failures").glob("*.toml") if (out / "failures").is_dir() else []:
        header = p.read_text().splitlines()[0]
        assert not any(rule in header for rule in ("collisions", "near_misses", "delta_breach")), header
    assert "random_outputs" in run.stdout and "fallbacks" in run.stdout


CLEAN = {"controller": "baseline", "error": "", "collisions": 0, "near_misses": 0, "lateral_conflicts": 0,
         "stalls": 0, "bound_violations": 0, "all_merged": True, "delta_m": 0.3, "min_lane_gap_m": 0.31}


def test_that_a_collision_a_near_miss_and_a_delta_breach_each_fail_a_run_by_name() -> None:
    assert failure_reasons(CLEAN) == []
    assert failure_reasons({**CLEAN, "collisions": 1}) == ["collisions"]
    assert failure_reasons({**CLEAN, "near_misses": 2}) == ["near_misses"]
    assert failure_reasons({**CLEAN, "min_lane_gap_m": 0.26}) == ["delta_breach"]
    assert failure_reasons({**CLEAN, "collisions": 1, "near_misses": 1, "min_lane_gap_m": 0.1}) == [
        "collisions", "near_misses", "delta_breach"]
    # delta is the scenario's: the same gap breaches a wider delta only
    assert failure_reasons({**CLEAN, "min_lane_gap_m": 0.35, "delta_m": 0.4}) == ["delta_breach"]
    # within the tolerance of ground truth against an estimate-held delta: not a breach; past it: one
    assert failure_reasons({**CLEAN, "min_lane_gap_m": 0.3 - DELTA_TOL_M + 1e-4}) == []
    assert failure_reasons({**CLEAN, "min_lane_gap_m": 0.3 - DELTA_TOL_M - 1e-4}) == ["delta_breach"]
    # no follower ever (or a report without zones): nothing to breach, the report's gap is not used
    assert failure_reasons({**CLEAN, "min_lane_gap_m": None, "min_rear_gap_m": 0.15}) == []
    assert failure_reasons({**CLEAN, "near_misses": None}) == []  # a report without the field


def _pass(car: str, approach: str, t: list[float], p: list[float], exit_: str | None = None) -> dict:
    return {"car": car, "approach": approach, "exit": exit_ or approach, "S": 0.4,
            "measured": {"t": t, "p": p}}


def _report(passes: list[dict], **kw: object) -> dict:
    return {"params": {"delta": 0.3}, "zones": {"merge1": {"L": 1.0, "S": 0.4, "passes": passes}},
            "vehicles": [{"id": ps["car"], "fallbacks": 1, "plugin_errors": 2} for ps in passes], **kw}


def test_that_the_lane_gap_counts_a_car_in_the_lane_and_not_one_waiting_on_the_other_road() -> None:
    city = load_map("merge")
    t = [0.0, 0.1, 0.2, 0.3]
    # the report's min_rear_gap_m reads 0.15 here: s1 stands 0.15 m before the zone while m1 enters it
    waiting = _report([_pass("m1", "main", t, [0.95, 1.0, 1.03, 1.06]),
                       _pass("s1", "secondary", t, [0.85, 0.85, 0.85, 0.85])], min_rear_gap_m=0.15,
                      all_merged=True)
    assert lane_gap_m(waiting, city) is None
    row = {**CLEAN, **report_metrics(waiting, city), "controller": "baseline", "error": ""}
    assert row["min_lane_gap_m"] is None and row["delta_m"] == 0.3 and failure_reasons(row) == []
    # summed over the cars; a counter the cars do not carry stays empty, not 0
    assert row["fallbacks"] == 2 and row["plugin_errors"] == 4 and row["shield_interventions"] is None
    # the same two cars both inside the zone: one lane there, 0.2 m apart (and a lateral conflict)
    inside = _report([_pass("m1", "main", t, [1.20, 1.22, 1.24, 1.26]),
                      _pass("s1", "secondary", t, [1.00, 1.02, 1.04, 1.06])])
    assert lane_gap_m(inside, city) == pytest.approx(0.2)
    # two cars of one road, the follower closing in; the leader's samples are interpolated
    same = _report([_pass("m1", "main", [0.0, 0.2], [0.50, 0.60]),
                    _pass("m2", "main", [0.0, 0.1, 0.2], [0.20, 0.28, 0.36])])
    assert lane_gap_m(same, city) == pytest.approx(0.24)
    assert delta_breach({**report_metrics(same, city)})
    assert report_metrics(same)["min_lane_gap_m"] is None  # without the map: left empty, not guessed
