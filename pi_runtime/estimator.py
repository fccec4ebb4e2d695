"""State estimation: an extended Kalman filter fusing motion capture and wheel odometry (filterpy's
update, in closed form).

State x = [x, y, theta, v, omega] in map coordinates. Process: unicycle with constant v, omega
(white acceleration noise). Measurements: motion-capture pose (x, y, theta) taken at
``t_capture_s`` — it arrives late, so the filter keeps a short history of its events and
states, rewinds to the capture time, applies the pose and re-applies the later events
(out-of-sequence measurement by re-filtering); and wheel odometry (v, omega) from the
firmware's averaged wheel speeds. Poses with a Mahalanobis distance beyond a chi-square gate
are rejected; without poses the filter dead-reckons on odometry and after ``stale_after_s``
(default 200 ms) without an accepted pose it declares itself stale.

The measurement update is filterpy's (``filterpy.kalman.update``, Joseph form), computed in
closed form on Python floats (:func:`_update_pose`, :func:`_update_odom`) — filterpy stays the
oracle: a property test checks the closed form against ``filterpy.kalman.update`` on random
states, covariances and measurements. A covariance that is not positive definite (a broken
filter) gates a pose out, and an odometry update gets filterpy's general form written out in numpy
(filterpy is the tests' oracle, not a car's dependency: it pulls in scipy and matplotlib). Why not
filterpy's call at run time: on a 5-state filter its numpy work (``inv``, ``eye``, eight small
``dot`` s, shape checks) costs ~20 µs per update alone and several times that amid a running
fleet, three updates per tick: a third of the in-process engine's time (the closed form: ~2.5 µs
per update, the whole filter ~20 µs per tick).
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from pi_runtime.config import EstimatorConfig
from udssc.accel import pickle_frozen_dataclasses

# The covariance P (symmetric 5x5) as the tuple of its upper triangle, row by row:
#   (p00, p01, p02, p03, p04, p11, p12, p13, p14, p22, p23, p24, p33, p34, p44)
# the state x as a tuple (x, y, theta, v, omega). Tuples: a kept state is never written, so the
# history holds them without copies.
Cov = tuple[float, ...]
State = tuple[float, ...]
_UPPER = [(i, j) for i in range(5) for j in range(i, 5)]


def _wrap(a: float) -> float:
    """a in [-pi, pi] (atan2's range): as it is when it is already there (most calls: the sines
    cost more than the rest of a prediction), else atan2(sin a, cos a)."""
    if -math.pi <= a <= math.pi:
        return a
    return math.atan2(math.sin(a), math.cos(a))


def cov_to_array(p: Cov) -> np.ndarray:
    """The 5x5 numpy matrix of an upper-triangle tuple (tests, introspection)."""
    m = np.empty((5, 5))
    for (i, j), v in zip(_UPPER, p, strict=True):
        m[i, j] = m[j, i] = v
    return m


def cov_from_array(m: np.ndarray) -> Cov:
    """The upper-triangle tuple of a symmetric 5x5 matrix (its upper triangle is taken)."""
    return tuple(float(m[i, j]) for i, j in _UPPER)


def _mahalanobis2_3(y: tuple[float, float, float], p: list[list[float]], r: tuple[float, float, float]) -> float:
    """y^T S^-1 y for the pose gate, S = P[:3, :3] + R (R diagonal): the gate of :func:`_update_pose`
    on a 3x3 block (nested lists), for tests and callers that only gate."""
    full = (p[0][0], p[0][1], p[0][2], 0.0, 0.0, p[1][1], p[1][2], 0.0, 0.0, p[2][2], 0.0, 0.0, 1.0, 0.0, 1.0)
    return _update_pose((0.0,) * 5, full, y, r, -1.0)[0]


def _update_pose(x: State, p: Cov, y: tuple[float, float, float], r: tuple[float, float, float],
                 gate_chi2: float) -> tuple[float, State | None, Cov | None]:
    """Pose update (H = [I3 0], R = diag(r)) with the residual ``y`` = z - Hx: (d2, x+, P+), with
    d2 = y^T S^-1 y the gate distance; x+ and P+ are None when d2 > gate_chi2 (not applied).

    filterpy's Joseph form (I-KH) P (I-KH)^T + K R K^T with the optimal gain K = P H^T S^-1 is
    P - K S K^T; with U = P H^T (P's first three columns) and S = L L^T (3x3 Cholesky), W = U L^-T
    gives K S K^T = W W^T and K y = W (L^-1 y). L^-1 y is the gate's own whitened residual, so the
    gate costs nothing extra. S not positive definite (a broken covariance) gives d2 = inf."""
    p00, p01, p02, p03, p04, p11, p12, p13, p14, p22, p23, p24, p33, p34, p44 = p
    s00 = p00 + r[0]
    if not (s00 > 0.0):
        return math.inf, None, None
    l00 = math.sqrt(s00)
    i00 = 1.0 / l00
    l10, l20 = p01 * i00, p02 * i00
    d11 = p11 + r[1] - l10 * l10
    if not (d11 > 0.0):
        return math.inf, None, None
    i11 = 1.0 / math.sqrt(d11)
    l21 = (p12 - l20 * l10) * i11
    d22 = p22 + r[2] - l20 * l20 - l21 * l21
    if not (d22 > 0.0):
        return math.inf, None, None
    i22 = 1.0 / math.sqrt(d22)
    # forward substitution L w = y; y^T S^-1 y = |w|^2
    w0 = y[0] * i00
    w1 = (y[1] - l10 * w0) * i11
    w2 = (y[2] - l20 * w0 - l21 * w1) * i22
    d2 = w0 * w0 + w1 * w1 + w2 * w2
    if not (d2 <= gate_chi2):
        return d2, None, None
    # rows of W = U L^-T: forward substitution of each row of U = P[:, :3]
    a0 = p00 * i00
    a1 = (p01 - l10 * a0) * i11
    a2 = (p02 - l20 * a0 - l21 * a1) * i22
    b0 = p01 * i00
    b1 = (p11 - l10 * b0) * i11
    b2 = (p12 - l20 * b0 - l21 * b1) * i22
    c0 = p02 * i00
    c1 = (p12 - l10 * c0) * i11
    c2 = (p22 - l20 * c0 - l21 * c1) * i22
    d0 = p03 * i00
    d1 = (p13 - l10 * d0) * i11
    d2_ = (p23 - l20 * d0 - l21 * d1) * i22
    e0 = p04 * i00
    e1 = (p14 - l10 * e0) * i11
    e2 = (p24 - l20 * e0 - l21 * e1) * i22
    x_new = (x[0] + a0 * w0 + a1 * w1 + a2 * w2, x[1] + b0 * w0 + b1 * w1 + b2 * w2,
             x[2] + c0 * w0 + c1 * w1 + c2 * w2, x[3] + d0 * w0 + d1 * w1 + d2_ * w2,
             x[4] + e0 * w0 + e1 * w1 + e2 * w2)
    p_new = (p00 - (a0 * a0 + a1 * a1 + a2 * a2), p01 - (a0 * b0 + a1 * b1 + a2 * b2),
             p02 - (a0 * c0 + a1 * c1 + a2 * c2), p03 - (a0 * d0 + a1 * d1 + a2 * d2_),
             p04 - (a0 * e0 + a1 * e1 + a2 * e2),
             p11 - (b0 * b0 + b1 * b1 + b2 * b2), p12 - (b0 * c0 + b1 * c1 + b2 * c2),
             p13 - (b0 * d0 + b1 * d1 + b2 * d2_), p14 - (b0 * e0 + b1 * e1 + b2 * e2),
             p22 - (c0 * c0 + c1 * c1 + c2 * c2), p23 - (c0 * d0 + c1 * d1 + c2 * d2_),
             p24 - (c0 * e0 + c1 * e1 + c2 * e2),
             p33 - (d0 * d0 + d1 * d1 + d2_ * d2_), p34 - (d0 * e0 + d1 * e1 + d2_ * e2),
             p44 - (e0 * e0 + e1 * e1 + e2 * e2))
    return d2, x_new, p_new


def _update_odom(x: State, p: Cov, zv: float, zw: float, r: tuple[float, float]) -> tuple[State, Cov]:
    """Odometry update (H selects v and omega, R = diag(r)): filterpy's update in closed form, as
    :func:`_update_pose` with the 2x2 Cholesky of S = P[3:, 3:] + R and U = P[:, 3:]. A covariance
    whose S is not positive definite gets filterpy's general update (the gain from S's inverse, the
    Joseph form), written out in numpy: filterpy is not installed on a car (udssc[car])."""
    p00, p01, p02, p03, p04, p11, p12, p13, p14, p22, p23, p24, p33, p34, p44 = p
    s00 = p33 + r[0]
    d11 = p44 + r[1] - (p34 * p34 / s00 if s00 > 0.0 else 0.0)
    if not (s00 > 0.0 and d11 > 0.0):
        xa, pa, rr = np.array(x).reshape(5, 1), cov_to_array(p), np.diag(r)
        s = _H_ODOM @ pa @ _H_ODOM.T + rr
        try:
            k = pa @ _H_ODOM.T @ np.linalg.inv(s)
        except np.linalg.LinAlgError:  # S singular: no information in this measurement
            return x, p
        xa = xa + k @ (np.array([[zv], [zw]]) - _H_ODOM @ xa)
        i_kh = np.eye(5) - k @ _H_ODOM
        pa = i_kh @ pa @ i_kh.T + k @ rr @ k.T
        return tuple(xa[:, 0].tolist()), cov_from_array(pa)
    i00 = 1.0 / math.sqrt(s00)
    i11 = 1.0 / math.sqrt(d11)
    l10 = p34 * i00
    w0 = (zv - x[3]) * i00
    w1 = (zw - x[4] - l10 * w0) * i11
    a0 = p03 * i00
    a1 = (p04 - l10 * a0) * i11
    b0 = p13 * i00
    b1 = (p14 - l10 * b0) * i11
    c0 = p23 * i00
    c1 = (p24 - l10 * c0) * i11
    d0 = p33 * i00
    d1 = (p34 - l10 * d0) * i11
    e0 = p34 * i00
    e1 = (p44 - l10 * e0) * i11
    x_new = (x[0] + a0 * w0 + a1 * w1, x[1] + b0 * w0 + b1 * w1, x[2] + c0 * w0 + c1 * w1,
             x[3] + d0 * w0 + d1 * w1, x[4] + e0 * w0 + e1 * w1)
    p_new = (p00 - (a0 * a0 + a1 * a1), p01 - (a0 * b0 + a1 * b1), p02 - (a0 * c0 + a1 * c1),
             p03 - (a0 * d0 + a1 * d1), p04 - (a0 * e0 + a1 * e1),
             p11 - (b0 * b0 + b1 * b1), p12 - (b0 * c0 + b1 * c1), p13 - (b0 * d0 + b1 * d1),
             p14 - (b0 * e0 + b1 * e1),
             p22 - (c0 * c0 + c1 * c1), p23 - (c0 * d0 + c1 * d1), p24 - (c0 * e0 + c1 * e1),
             p33 - (d0 * d0 + d1 * d1), p34 - (d0 * e0 + d1 * e1),
             p44 - (e0 * e0 + e1 * e1))
    return x_new, p_new


def _predict(x: State, p: Cov, dt: float, q_rates: tuple[float, ...]) -> tuple[State, Cov]:
    """The unicycle with the midpoint rule (exact enough for 20 ms steps) and P = F P F^T + Q with
    its Jacobian F, in closed form: F is the identity but for (0|1, 2..4) and (2, 4), so F P F^T
    needs only the rows of F P that differ from P."""
    x0, x1, th, v, w = x
    th_mid = th + 0.5 * w * dt
    c, s = math.cos(th_mid), math.sin(th_mid)
    vdt = v * dt
    # F's off-identity entries: row 0 (a, b, cc) and row 1 (d, e, g) in columns 2..4, F[2, 4] = dt
    a, b, cc = -vdt * s, dt * c, -0.5 * vdt * dt * s
    d, e, g = vdt * c, dt * s, 0.5 * vdt * dt * c
    p00, p01, p02, p03, p04, p11, p12, p13, p14, p22, p23, p24, p33, p34, p44 = p
    m00 = p00 + a * p02 + b * p03 + cc * p04
    m01 = p01 + a * p12 + b * p13 + cc * p14
    m02 = p02 + a * p22 + b * p23 + cc * p24
    m03 = p03 + a * p23 + b * p33 + cc * p34
    m04 = p04 + a * p24 + b * p34 + cc * p44
    m11 = p11 + d * p12 + e * p13 + g * p14
    m12 = p12 + d * p22 + e * p23 + g * p24
    m13 = p13 + d * p23 + e * p33 + g * p34
    m14 = p14 + d * p24 + e * p34 + g * p44
    m22 = p22 + dt * p24
    m23 = p23 + dt * p34
    m24 = p24 + dt * p44
    q0, q1, q2, q3, q4 = q_rates
    p_new = (m00 + a * m02 + b * m03 + cc * m04 + q0 * dt, m01 + d * m02 + e * m03 + g * m04, m02 + dt * m04,
             m03, m04,
             m11 + d * m12 + e * m13 + g * m14 + q1 * dt, m12 + dt * m14, m13, m14,
             m22 + dt * m24 + q2 * dt, m23, m24,
             p33 + q3 * dt, p34,
             p44 + q4 * dt)
    th1 = th + w * dt
    return (x0 + vdt * c, x1 + vdt * s, th1 if -math.pi <= th1 <= math.pi else _wrap(th1), v, w), p_new


_H_ODOM = np.array([[0, 0, 0, 1.0, 0], [0, 0, 0, 0, 1.0]])


class _Ekf:
    """State and covariance of the unicycle EKF as float tuples (``xs``, ``ps``: see ``Cov``);
    ``x`` (5x1) and ``P`` (5x5) are their numpy views for tests and introspection."""

    def __init__(self) -> None:
        self.xs: State = (0.0,) * 5
        self.ps: Cov = cov_from_array(np.eye(5))

    @property
    def x(self) -> np.ndarray:
        return np.array(self.xs).reshape(5, 1)

    @property
    def P(self) -> np.ndarray:  # noqa: N802 (the filter literature's name)
        return cov_to_array(self.ps)


@dataclass(frozen=True, init=False)
class Estimate:
    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float
    omega_radps: float
    t_s: float
    stale: bool
    pose_age_s: float  # now - capture time of the last accepted pose (inf before the first)
    initialized: bool

    def __init__(self, x_m: float, y_m: float, theta_rad: float, v_mps: float, omega_radps: float, t_s: float,
                 stale: bool, pose_age_s: float, initialized: bool) -> None:
        # (its own __init__: see udssc/accel.py, "Dataclasses made each tick")
        object.__setattr__(self, "x_m", x_m)
        object.__setattr__(self, "y_m", y_m)
        object.__setattr__(self, "theta_rad", theta_rad)
        object.__setattr__(self, "v_mps", v_mps)
        object.__setattr__(self, "omega_radps", omega_radps)
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "stale", stale)
        object.__setattr__(self, "pose_age_s", pose_age_s)
        object.__setattr__(self, "initialized", initialized)


class _Event:
    """One measurement of the history (a slotted class: three are made per tick)."""

    __slots__ = ("kind", "p", "t_s", "x", "z")

    def __init__(self, t_s: float, kind: str, z: tuple[float, ...], x: State | None = None,
                 p: Cov | None = None) -> None:
        self.t_s = t_s
        self.kind = kind  # "pose" | "odom"
        self.z = z  # (x, y, yaw) | (v, omega)
        # the state after applying it (immutable tuples: kept as they are, a rewind starts from them)
        self.x = x
        self.p = p


class PoseEstimator:
    """EKF over [x, y, theta, v, omega]; call :meth:`add_odometry` each tick, :meth:`add_pose` per pose."""

    def __init__(self, cfg: EstimatorConfig | None = None) -> None:
        self.cfg = cfg or EstimatorConfig()
        self.ekf = _Ekf()
        self.ekf.ps = cov_from_array(np.diag([1.0, 1.0, 10.0, 1.0, 1.0]))
        self.t_s = 0.0
        self.initialized = False
        self.last_pose_t_s = -math.inf
        self.events: list[_Event] = []
        self.counters: Counter[str] = Counter()
        c = self.cfg
        self._r_pose_diag = (c.pose_sigma_m**2, c.pose_sigma_m**2, c.pose_sigma_yaw_rad**2)
        self._r_odom_diag = (c.odom_sigma_v_mps**2, c.odom_sigma_w_radps**2)
        self._q_rates = (1e-7, 1e-7, 1e-6, c.accel_sigma_mps2**2, c.alpha_sigma_radps2**2)
        self.last_mahalanobis2 = 0.0

    # ------------------------------------------------------------------ filter primitives

    def _apply(self, ev: _Event) -> bool:
        """Predict to the event and apply it; False if a pose was gated out."""
        ekf = self.ekf
        dt = ev.t_s - self.t_s
        if dt > 0:
            ekf.xs, ekf.ps = _predict(ekf.xs, ekf.ps, dt, self._q_rates)
            self.t_s = ev.t_s
        if ev.kind == "odom":
            zv, zw = ev.z
            x, p = _update_odom(ekf.xs, ekf.ps, zv, zw, self._r_odom_diag)
        else:
            zx, zy, zth = ev.z
            x0, x1, x2 = ekf.xs[:3]
            # the yaw measurement moved next to the state's yaw: the residual is the wrapped angle
            zth = x2 + _wrap(zth - x2)
            d2, xn, pn = _update_pose(ekf.xs, ekf.ps, (zx - x0, zy - x1, zth - x2), self._r_pose_diag,
                                      self.cfg.gate_chi2)
            self.last_mahalanobis2 = d2
            if xn is None or pn is None:
                return False
            x, p = xn, pn
        th = x[2]
        if not -math.pi <= th <= math.pi:
            x = (x[0], x[1], _wrap(th), x[3], x[4])
        ekf.xs, ekf.ps = x, p
        ev.x, ev.p = x, p
        return True

    def _trim(self) -> None:
        horizon = self.t_s - self.cfg.history_s
        events = self.events
        if not events or events[0].t_s >= horizon:
            return
        k = 0
        while k < len(events) - 1 and events[k].t_s < horizon:
            k += 1
        if k:
            del events[:k]

    def _reset_to(self, t_s: float, x_m: float, y_m: float, yaw_rad: float) -> None:
        v, w = self.ekf.xs[3:] if self.initialized else (0.0, 0.0)
        self.ekf.xs = (x_m, y_m, yaw_rad, v, w)
        c = self.cfg
        self.ekf.ps = cov_from_array(np.diag([c.pose_sigma_m**2 * 4, c.pose_sigma_m**2 * 4,
                                              c.pose_sigma_yaw_rad**2 * 4, 0.05, 0.5]))
        self.t_s = max(self.t_s, t_s)
        self.initialized = True
        self.last_pose_t_s = t_s
        self.events = [_Event(self.t_s, "pose", (x_m, y_m, yaw_rad), self.ekf.xs, self.ekf.ps)]

    # ------------------------------------------------------------------ public API

    def add_odometry(self, t_s: float, v_mps: float, omega_radps: float) -> None:
        """Wheel odometry (v, omega) measured at t_s (normally the tick time)."""
        if not (math.isfinite(v_mps) and math.isfinite(omega_radps)):
            self.counters["odom_rejected"] += 1
            return
        if not self.initialized:
            self.ekf.xs = (*self.ekf.xs[:3], v_mps, omega_radps)
            self.t_s = max(self.t_s, t_s)
            return
        ev = _Event(max(t_s, self.t_s), "odom", (v_mps, omega_radps))
        self._apply(ev)
        events = self.events
        events.append(ev)
        self.counters["odom"] += 1
        if events[0].t_s < self.t_s - self.cfg.history_s:
            self._trim()

    def add_pose(self, t_capture_s: float, x_m: float, y_m: float, yaw_rad: float, now_s: float) -> str:
        """A motion-capture pose captured at ``t_capture_s``; returns accepted | gated | too_old | init."""
        if not (math.isfinite(t_capture_s) and math.isfinite(x_m) and math.isfinite(y_m) and math.isfinite(yaw_rad)):
            self.counters["pose_rejected"] += 1
            return "rejected"
        if now_s - t_capture_s > self.cfg.max_pose_age_s:
            self.counters["pose_too_old"] += 1
            return "too_old"
        if not self.initialized or self.is_stale(now_s):
            # first pose, or recovering after a dropout: the old state is not trustworthy enough to gate with
            self._reset_to(t_capture_s, x_m, y_m, yaw_rad)
            self.counters["pose_init"] += 1
            return "init"
        ev = _Event(t_capture_s, "pose", (x_m, y_m, yaw_rad))
        events = self.events
        # events are in time order; a pose newer than all of them (the usual case) goes at the end
        k = len(events) if events and events[-1].t_s <= t_capture_s else bisect.bisect_right(
            events, t_capture_s, key=lambda e: e.t_s)
        if k == 0:
            self.counters["pose_too_old"] += 1
            return "too_old"
        later = events[k:] if k < len(events) else None
        if later:  # rewind to the state just before the capture time, then re-filter
            base = self.events[k - 1]
            assert base.x is not None and base.p is not None
            saved = (self.ekf.xs, self.ekf.ps, self.t_s)
            self.ekf.xs, self.ekf.ps, self.t_s = base.x, base.p, base.t_s
            if not self._apply(ev):
                self.ekf.xs, self.ekf.ps, self.t_s = saved
                self.counters["pose_gated"] += 1
                return "gated"
            for e in later:
                self._apply(e)
            self.events[k:k] = [ev]
            self.counters["pose_replayed"] += 1
        else:
            if not self._apply(ev):
                self.counters["pose_gated"] += 1
                return "gated"
            self.events.append(ev)
        self.last_pose_t_s = max(self.last_pose_t_s, t_capture_s)
        self.counters["pose_accepted"] += 1
        if events[0].t_s < self.t_s - self.cfg.history_s:
            self._trim()
        return "accepted"

    def is_stale(self, now_s: float) -> bool:
        """True when no pose was accepted for more than ``stale_after_s`` (by capture time)."""
        return now_s - self.last_pose_t_s > self.cfg.stale_after_s

    def estimate(self, now_s: float) -> Estimate:
        """The state predicted to ``now_s`` (dead reckoning past the last measurement)."""
        x, y, th, v, w = self.ekf.xs
        dt = max(0.0, now_s - self.t_s)
        th_mid = th + 0.5 * w * dt
        return Estimate(x + v * dt * math.cos(th_mid), y + v * dt * math.sin(th_mid), _wrap(th + w * dt), v, w,
                        now_s, now_s - self.last_pose_t_s > self.cfg.stale_after_s, now_s - self.last_pose_t_s,
                        self.initialized)


pickle_frozen_dataclasses(globals())  # (compiled by mypyc: see udssc/accel.py; pure Python: nothing)
