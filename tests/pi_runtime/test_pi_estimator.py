"""EKF: convergence, latency compensation, outlier gating, dead reckoning, staleness."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import update as kf_update
from hypothesis import given, settings
from hypothesis import strategies as st

from pi_runtime.config import EstimatorConfig
from pi_runtime.estimator import (
    PoseEstimator,
    _predict,
    _update_odom,
    _update_pose,
    cov_from_array,
    cov_to_array,
)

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
    # the history keeps the filter's states without copies: a rewind must not change them
    est = PoseEstimator()
    rng = np.random.default_rng(8)
    t = drive(est, 1.0, rng)
    kept = {id(e): (e.x, e.p, cov_to_array(e.p).copy()) for e in est.events if e.x is not None and e.p is not None}
    x, y, th = truth(t - 0.05)
    assert est.add_pose(t - 0.05, x, y, th, t) == "accepted"
    assert est.counters["pose_replayed"] == 1
    before = [e for e in est.events if e.t_s < t - 0.05]
    assert before
    for e in before:
        x0, p0, p0_array = kept[id(e)]
        assert e.x == x0 and e.p == p0 and np.array_equal(cov_to_array(e.p), p0_array)


# ---------------------------------------------------------------------- the closed form against filterpy
# The filter's updates are filterpy's Joseph-form update computed in closed form (estimator docstring):
# filterpy.kalman.update is the oracle, on random states, covariances (well and badly conditioned,
# strongly correlated) and measurements.

H_POSE = np.array([[1.0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0], [0, 0, 1.0, 0, 0]])
H_ODOM = np.array([[0, 0, 0, 1.0, 0], [0, 0, 0, 0, 1.0]])
# the closed form and filterpy round differently: equal to ~1e-12 of the covariance's scale
REL = 1e-9


def _random_case(seed: int) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
    rng = np.random.default_rng(seed)
    scales = 10.0 ** rng.uniform(-4.0, 0.5, 5)  # metres .. rad/s: mixed magnitudes
    a = rng.normal(size=(5, 5)) * scales[:, None]
    corr = rng.uniform(0.0, 1.0)  # 0: nearly diagonal, 1: strongly correlated
    p = corr * (a @ a.T) + np.diag((scales * rng.uniform(0.05, 1.0, 5)) ** 2)
    x = rng.normal(size=5) * scales
    return x, p, rng


def _close(got: np.ndarray, want: np.ndarray, scale: float) -> bool:
    return bool(np.all(np.abs(got - want) <= REL * scale + 1e-300))


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_that_the_pose_update_is_filterpys_update(seed: int) -> None:
    x, p, rng = _random_case(seed)
    r = tuple((10.0 ** rng.uniform(-3.5, -0.5, 3)) ** 2)
    z = x[:3] + rng.normal(size=3) * np.sqrt(np.diag(p)[:3] + np.asarray(r))
    want_x, want_p = kf_update(x.reshape(5, 1), p, z.reshape(3, 1), np.diag(r), H_POSE)
    d2, got_x, got_p = _update_pose(tuple(x), cov_from_array(p), tuple(z - x[:3]), r, math.inf)
    assert got_x is not None and got_p is not None
    assert _close(np.asarray(got_x), want_x[:, 0], float(np.abs(want_x).max() + np.sqrt(np.abs(p).max())))
    assert _close(cov_to_array(got_p), want_p, float(np.abs(p).max()))
    s = p[:3, :3] + np.diag(r)
    assert d2 == pytest.approx(float((z - x[:3]) @ np.linalg.solve(s, z - x[:3])), rel=1e-9)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_that_the_odometry_update_is_filterpys_update(seed: int) -> None:
    x, p, rng = _random_case(seed)
    r = tuple((10.0 ** rng.uniform(-3.0, 0.0, 2)) ** 2)
    z = x[3:] + rng.normal(size=2) * np.sqrt(np.diag(p)[3:] + np.asarray(r))
    want_x, want_p = kf_update(x.reshape(5, 1), p, z.reshape(2, 1), np.diag(r), H_ODOM)
    got_x, got_p = _update_odom(tuple(x), cov_from_array(p), float(z[0]), float(z[1]), r)
    assert _close(np.asarray(got_x), want_x[:, 0], float(np.abs(want_x).max() + np.sqrt(np.abs(p).max())))
    assert _close(cov_to_array(got_p), want_p, float(np.abs(p).max()))


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(1e-4, 0.1))
def test_that_the_prediction_is_the_unicycle_with_f_p_ft_plus_q(seed: int, dt: float) -> None:
    x, p, _ = _random_case(seed)
    q_rates = (1e-7, 1e-7, 1e-6, 1.0, 100.0)
    got_x, got_p = _predict(tuple(x), cov_from_array(p), dt, q_rates)
    _, _, th, v, w = x
    th_mid = th + 0.5 * w * dt
    c, s = math.cos(th_mid), math.sin(th_mid)
    f = np.eye(5)
    f[0, 2:] = (-v * dt * s, dt * c, -0.5 * v * dt * dt * s)
    f[1, 2:] = (v * dt * c, dt * s, 0.5 * v * dt * dt * c)
    f[2, 4] = dt
    want_p = f @ p @ f.T + np.diag(np.asarray(q_rates) * dt)
    want_x = (x[0] + v * dt * c, x[1] + v * dt * s, math.atan2(math.sin(th + w * dt), math.cos(th + w * dt)), v, w)
    assert got_x == pytest.approx(want_x, rel=1e-12, abs=1e-15)
    assert _close(cov_to_array(got_p), want_p, float(np.abs(want_p).max()))


def test_that_a_gated_pose_is_not_applied_and_a_broken_covariance_is_gated() -> None:
    x, p, _ = _random_case(1)
    r = (1e-6, 1e-6, 1e-4)
    far = tuple(10.0 * np.sqrt(np.diag(p)[:3] + np.asarray(r)))
    d2, xn, pn = _update_pose(tuple(x), cov_from_array(p), far, r, 16.27)
    assert d2 > 16.27 and xn is None and pn is None
    broken = cov_from_array(-np.eye(5))
    assert _update_pose(tuple(x), broken, (0.0, 0.0, 0.0), r, 16.27)[0] == math.inf


def test_that_an_odometry_update_on_a_broken_covariance_is_filterpys() -> None:
    # S not positive definite: the closed form does not apply, filterpy's update (an inverse) does
    x = (0.1, 0.2, 0.3, 0.4, 0.5)
    p = np.eye(5)
    p[3, 3] = p[4, 4] = -0.5
    r = (0.01, 0.02)
    want_x, want_p = kf_update(np.array(x).reshape(5, 1), p, np.array([[0.2], [0.1]]), np.diag(r), H_ODOM)
    got_x, got_p = _update_odom(x, cov_from_array(p), 0.2, 0.1, r)
    assert np.allclose(got_x, want_x[:, 0]) and np.allclose(cov_to_array(got_p), want_p)


def _filterpy_filter_step(x: np.ndarray, p: np.ndarray, dt: float, z: tuple[float, ...], cfg: EstimatorConfig,
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The filter as it was written with numpy and filterpy (predict, then update) for one event."""
    _, _, th, v, w = x[:, 0]
    if dt > 0:
        th_mid = th + 0.5 * w * dt
        c, s = math.cos(th_mid), math.sin(th_mid)
        f = np.eye(5)
        f[0, 2:] = (-v * dt * s, dt * c, -0.5 * v * dt * dt * s)
        f[1, 2:] = (v * dt * c, dt * s, 0.5 * v * dt * dt * c)
        f[2, 4] = dt
        q = np.diag(np.array([1e-7, 1e-7, 1e-6, cfg.accel_sigma_mps2**2, cfg.alpha_sigma_radps2**2]) * dt)
        x = np.array([[x[0, 0] + v * dt * c], [x[1, 0] + v * dt * s],
                      [math.atan2(math.sin(th + w * dt), math.cos(th + w * dt))], [v], [w]])
        p = f @ p @ f.T + q
    if len(z) == 2:
        x, p = kf_update(x, p, np.array(z).reshape(2, 1), np.diag([cfg.odom_sigma_v_mps**2,
                                                                   cfg.odom_sigma_w_radps**2]), H_ODOM)
    else:
        zth = x[2, 0] + math.atan2(math.sin(z[2] - x[2, 0]), math.cos(z[2] - x[2, 0]))
        r = np.diag([cfg.pose_sigma_m**2, cfg.pose_sigma_m**2, cfg.pose_sigma_yaw_rad**2])
        x, p = kf_update(x, p, np.array([[z[0]], [z[1]], [zth]]), r, H_POSE)
    x[2, 0] = math.atan2(math.sin(x[2, 0]), math.cos(x[2, 0]))
    return x, p


def test_that_the_estimator_follows_the_filterpy_filter_over_a_drive() -> None:
    # end to end: the estimator's states after every event equal the numpy/filterpy filter's
    est = PoseEstimator()
    drive(est, 0.04, np.random.default_rng(9))  # initialised
    rng = np.random.default_rng(10)
    cfg = est.cfg
    x, p, t = est.ekf.x, est.ekf.P, est.t_s
    for k in range(200):
        tn = round(est.t_s + DT, 9)
        if k % 2:
            tc = tn - 0.005
            px, py, pth = truth(tc)
            z: tuple[float, ...] = (px + rng.normal(0, 0.002), py + rng.normal(0, 0.002), pth + rng.normal(0, 0.01))
            assert est.add_pose(tc, *z, tn) == "accepted"
            x, p = _filterpy_filter_step(x, p, tc - t, z, cfg)
            t = tc
        z = (0.2 + rng.normal(0, 0.01), 0.3 + rng.normal(0, 0.05))
        est.add_odometry(tn, *z)
        x, p = _filterpy_filter_step(x, p, tn - t, z, cfg)
        t = tn
        assert est.t_s == t
        assert np.allclose(est.ekf.x, x, rtol=1e-9, atol=1e-12)
        assert np.allclose(est.ekf.P, p, rtol=1e-7, atol=1e-15)
