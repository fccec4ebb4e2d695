"""Merge report metrics from synthetic traces with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.citymap import load_map
from sim_harness.report import CarTrace, analyse_vehicle, build_report, pairwise_metrics

CITY = load_map("merge")
ZONE = CITY.merging_zones[0]
MAIN_ENTRY = ZONE.entry_for("main").merge_start_m - ZONE.control_length_m  # station 0.5


def _trace(car_id: str, road: str, p_of_t, t: np.ndarray, entry: float) -> CarTrace:
    tr = CarTrace(car_id, road)
    r = CITY.road(road)
    for ti in t:
        s = entry + p_of_t(ti)
        pt = r.point_at(s)
        tr.t.append(float(ti))
        tr.x.append(pt.x_m)
        tr.y.append(pt.y_m)
        tr.v.append(0.2)
        tr.station.append(s)
        tr.soc.append(1.0)
        tr.drawn_mah.append(float(ti) * 0.1)
    return tr


def _sec_entry() -> float:
    return ZONE.entry_for("secondary").merge_start_m - ZONE.control_length_m


T = np.arange(0.0, 20.0, 0.02)


def test_crossing_times_of_a_constant_speed_car() -> None:
    tr = _trace("m1", "main", lambda t: 0.2 * t - 0.2, T, MAIN_ENTRY)
    vr = analyse_vehicle(tr, CITY)
    assert vr.t0 == pytest.approx(1.0, abs=1e-6)
    assert vr.tm == pytest.approx(6.0, abs=1e-6)
    assert vr.tf == pytest.approx(8.0, abs=1e-6)
    assert vr.v0 == pytest.approx(0.2)


def test_two_cars_of_different_roads_in_the_merging_zone_is_a_lateral_conflict() -> None:
    a = _trace("m1", "main", lambda t: 0.2 * t, T, MAIN_ENTRY)
    b = _trace("s1", "secondary", lambda t: 0.2 * t - 0.1, T, _sec_entry())  # 0.1 m behind, other road
    metrics = pairwise_metrics([analyse_vehicle(a, CITY), analyse_vehicle(b, CITY)], CITY, 0.05)
    assert metrics["lateral_conflicts"] == 1
    assert metrics["collisions"] == 0  # 0.1 m apart > 0.05 m threshold
    assert metrics["min_rear_gap_m"] == pytest.approx(0.1, abs=1e-6)


def test_separated_merges_have_no_conflict_and_the_right_gap() -> None:
    a = _trace("m1", "main", lambda t: 0.2 * t, T, MAIN_ENTRY)
    b = _trace("s1", "secondary", lambda t: 0.2 * t - 0.5, T, _sec_entry())  # enters as a leaves
    c = _trace("m2", "main", lambda t: 0.2 * t - 0.3, T, MAIN_ENTRY)  # same road, delta = 0.3 behind
    metrics = pairwise_metrics([analyse_vehicle(x, CITY) for x in (a, b, c)], CITY, 0.10)
    assert metrics["lateral_conflicts"] == 1  # c (main) and b (secondary) overlap in the zone
    assert metrics["min_rear_gap_m"] == pytest.approx(0.2, abs=1e-6)  # b is 0.2 m behind c in the zone


def test_a_collision_episode_is_counted_once() -> None:
    a = _trace("m1", "main", lambda t: 0.2 * t, T, MAIN_ENTRY)
    b = _trace("m2", "main", lambda t: 0.2 * t - 0.05, T, MAIN_ENTRY)
    metrics = pairwise_metrics([analyse_vehicle(a, CITY), analyse_vehicle(b, CITY)], CITY, 0.10)
    assert metrics["collisions"] == 1


def test_report_has_the_required_fields() -> None:
    traces = [_trace("m1", "main", lambda t: 0.2 * t - 0.2, T, MAIN_ENTRY)]
    tr = traces[0]
    for ti in T[50:400]:
        tr.ref_t.append(float(ti))
        tr.ref_p.append(0.2 * float(ti) - 0.2)
        tr.ref_v.append(0.2)
        tr.ref_u.append(0.1)
    rep = build_report(controller="optimal", seed=1, firmware="emulator",
                       params={"L": 1.0, "S": 0.4, "delta": 0.3, "v_srz": 0.3, "v_min": 0.05, "v_max": 0.4,
                               "u_min": -0.3, "u_max": 0.3},
                       traces=traces, city=CITY, realtime_factor=2.0, wall_s=1.0)
    for key in ("schema", "controller", "seed", "firmware", "params", "merge_completion_s", "collisions",
                "lateral_conflicts", "min_rear_gap_m", "energy", "realtime_factor", "vehicles"):
        assert key in rep
    assert rep["schema"] == "udssc.merge.report/1"
    assert rep["merge_completion_s"] == pytest.approx(7.0, abs=1e-5)
    veh = rep["vehicles"][0]
    assert veh["tracking_rms_m"] == pytest.approx(0.0, abs=1e-9)
    assert veh["t0"] == pytest.approx(1.0, abs=1e-5) and veh["tf"] == pytest.approx(8.0, abs=1e-5)
    assert rep["energy"]["sum_u2"] == pytest.approx(0.01 * 7.0, abs=0.01 * 0.021)  # u = 0.1 over [t0, tf], ±1 sample
    assert len(veh["measured"]["t"]) / 7.0 >= 20  # sampled at >= 20 Hz


def test_that_the_progress_bar_draws_when_asked(monkeypatch, capsys) -> None:
    from sim_harness.merge import _Progress

    monkeypatch.setenv("UDSSC_PROGRESS", "1")
    bar = _Progress(10, enabled=True)
    bar.update(5, 0.1)
    bar.close()
    assert "sim" in capsys.readouterr().err
    monkeypatch.delenv("UDSSC_PROGRESS")
    assert _Progress(10, enabled=False)._bar is None
