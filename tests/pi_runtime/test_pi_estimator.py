"""EKF: convergence, latency compensation, outlier gating, dead reckoning, staleness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pi_runtime.config import EstimatorConfig
from pi_runtime.estimator import PoseEstimator

DT = 0.02


def truth(t: float, v: float = 0.2, w: float = 0.3) -> tuple[float, float, float]:
    th = w * t
    return v / w * math.sin(th), v / w * (1 - math.cos(th)), math.atan2(math.sin(th), math.cos(th))


def drive(est: PoseEstimator, t_end: float, rng: np.random.Generator, *, latency_s: float = 0.0,
          pose_until: float = math.inf, t_start: float = 0.0) -> float:
    t = t_start
    while t < t_end - 1e-9:
        t = round(t + DT, 9)
        est.add_odometry(t, 0.2 + rng.normal(0, 0.01), 0.3 + rng.normal(0, 0.05))
        tc = t - latency_s
        if tc <= pose_until and tc >= 0:
            x, y, th = truth(tc)
            est.add_pose(tc, x + rng.normal(0, 0.002), y + rng.normal(0, 0.002), th + rng.normal(0, 0.01), t)
    return t


def position_error(est: PoseEstimator, t: float) -> float:
    e = est.estimate(t)
    x, y, _ = truth(t)
    return math.hypot(e.x_m - x, e.y_m - y)


def test_that_the_filter_converges_to_the_true_state() -> None:
    est = PoseEstimator()
    t = drive(est, 4.0, np.random.default_rng(1))
    e = est.estimate(t)
    assert position_error(est, t) < 0.003
    assert e.v_mps == pytest.approx(0.2, abs=0.01)
    assert e.omega_radps == pytest.approx(0.3, abs=0.15)  # single-sample noise: odometry sigma 0.05 rad/s
    assert not e.stale


def test_that_late_poses_are_applied_at_their_capture_time() -> None:
    est = PoseEstimator()
    t = drive(est, 4.0, np.random.default_rng(2), latency_s=0.06)
    assert est.counters["pose_replayed"] > 100
    assert position_error(est, t) < 0.004


def test_that_an_outlier_pose_is_gated() -> None:
    est = PoseEstimator()
    rng = np.random.default_rng(3)
    t = drive(est, 2.0, rng)
    x, y, th = truth(t)
    assert est.add_pose(t, x + 0.3, y, th, t) == "gated"
    assert est.last_mahalanobis2 > EstimatorConfig().gate_chi2
    assert position_error(est, t) < 0.003
    assert est.counters["pose_gated"] == 1


def test_that_it_dead_reckons_through_a_short_dropout_and_goes_stale_after_200_ms() -> None:
    est = PoseEstimator()
    rng = np.random.default_rng(4)
    t = drive(est, 2.0, rng)
    last_pose = t
    t = drive(est, last_pose + 0.18, rng, pose_until=last_pose, t_start=t)
    assert not est.estimate(t).stale
    assert position_error(est, t) < 0.005  # dead reckoning on odometry
    assert est.is_stale(last_pose + 0.201)
    assert not est.is_stale(last_pose + 0.199)
    t = drive(est, last_pose + 0.3, rng, pose_until=last_pose, t_start=t)
    assert est.estimate(t).stale


def test_that_a_fresh_pose_after_staleness_reinitialises() -> None:
    est = PoseEstimator()
    rng = np.random.default_rng(5)
    drive(est, 1.0, rng)
    # the car was carried 0.5 m away while no pose arrived
    assert est.add_pose(1.5, 2.0, 2.0, 0.0, 1.5) == "init"
    assert est.estimate(1.5).x_m == pytest.approx(2.0)
    assert not est.estimate(1.5).stale


def test_that_poses_older_than_the_history_are_dropped() -> None:
    est = PoseEstimator()
    t = drive(est, 1.0, np.random.default_rng(6))
    assert est.add_pose(t - 0.35, 0.0, 0.0, 0.0, t) == "too_old"
    assert est.add_pose(t, math.nan, 0.0, 0.0, t) == "rejected"


def test_that_the_gate_distance_is_the_mahalanobis_distance_of_the_pose() -> None:
    # the gate's 3x3 Cholesky against numpy's solve, on covariances the filter produces
    from pi_runtime.estimator import _mahalanobis2_3

    est = PoseEstimator()
    rng = np.random.default_rng(7)
    t = drive(est, 1.0, rng)
    cfg = EstimatorConfig()
    r = (cfg.pose_sigma_m**2, cfg.pose_sigma_m**2, cfg.pose_sigma_yaw_rad**2)
    for _ in range(50):
        y = tuple(rng.normal(0.0, 0.005, 3))
        p = est.ekf.P[:3, :3]
        want = float(np.asarray(y) @ np.linalg.solve(p + np.diag(r), np.asarray(y)))
        assert _mahalanobis2_3(y, p.tolist(), r) == pytest.approx(want, rel=1e-9)
        t = drive(est, t + 0.02, rng, t_start=t)
    assert _mahalanobis2_3((1.0, 0.0, 0.0), [[-1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], (0.0, 0.0, 0.0)) == math.inf


def test_that_a_replayed_late_pose_leaves_the_kept_states_untouched() -> None:
    # the history keeps the filter's arrays without copies: a rewind must not write into them
    est = PoseEstimator()
    rng = np.random.default_rng(8)
    t = drive(est, 1.0, rng)
    kept = {id(e): (e.x.copy(), e.p.copy()) for e in est.events if e.x is not None and e.p is not None}
    x, y, th = truth(t - 0.05)
    assert est.add_pose(t - 0.05, x, y, th, t) == "accepted"
    assert est.counters["pose_replayed"] == 1
    before = [e for e in est.events if e.t_s < t - 0.05]
    assert before
    for e in before:
        x0, p0 = kept[id(e)]
        assert np.array_equal(e.x, x0) and np.array_equal(e.p, p0)
