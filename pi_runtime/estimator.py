"""State estimation: an extended Kalman filter (filterpy) fusing motion capture and wheel odometry.

State x = [x, y, theta, v, omega] in map coordinates. Process: unicycle with constant v, omega
(white acceleration noise). Measurements: motion-capture pose (x, y, theta) taken at
``t_capture_s`` — it arrives late, so the filter keeps a short history of its events and
states, rewinds to the capture time, applies the pose and re-applies the later events
(out-of-sequence measurement by re-filtering); and wheel odometry (v, omega) from the
firmware's averaged wheel speeds. Poses with a Mahalanobis distance beyond a chi-square gate
are rejected; without poses the filter dead-reckons on odometry and after ``stale_after_s``
(default 200 ms) without an accepted pose it declares itself stale.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import update as kf_update

from pi_runtime.config import EstimatorConfig


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _mahalanobis2_3(y: tuple[float, float, float], p: list[list[float]], r: tuple[float, float, float]) -> float:
    """y^T S^-1 y for the pose gate, S = P[:3, :3] + R (R diagonal), by a 3x3 Cholesky in floats:
    S is symmetric positive definite, and numpy's solve costs ~10x more on a 3x3. A covariance
    that is not (a broken filter) gives inf: the pose is gated rather than trusted."""
    s00, s11, s22 = p[0][0] + r[0], p[1][1] + r[1], p[2][2] + r[2]
    s10, s20, s21 = p[1][0], p[2][0], p[2][1]
    if not (s00 > 0.0):
        return math.inf
    l00 = math.sqrt(s00)
    l10, l20 = s10 / l00, s20 / l00
    d11 = s11 - l10 * l10
    if not (d11 > 0.0):
        return math.inf
    l11 = math.sqrt(d11)
    l21 = (s21 - l20 * l10) / l11
    d22 = s22 - l20 * l20 - l21 * l21
    if not (d22 > 0.0):
        return math.inf
    l22 = math.sqrt(d22)
    # forward substitution L w = y; y^T S^-1 y = |w|^2
    w0 = y[0] / l00
    w1 = (y[1] - l10 * w0) / l11
    w2 = (y[2] - l20 * w0 - l21 * w1) / l22
    return w0 * w0 + w1 * w1 + w2 * w2


_H_POSE = np.array([[1.0, 0, 0, 0, 0], [0, 1.0, 0, 0, 0], [0, 0, 1.0, 0, 0]])
_H_ODOM = np.array([[0, 0, 0, 1.0, 0], [0, 0, 0, 0, 1.0]])


class _Ekf:
    """State and covariance of the unicycle EKF. The measurement updates are filterpy's
    (``filterpy.kalman.update``, Joseph form); the prediction is the unicycle model with its
    Jacobian F (P = F P F^T + Q). filterpy's functional API, not its filter class: the class
    costs ~5x more per update on a 5-state filter, and every car runs ~4 updates per tick."""

    def __init__(self) -> None:
        self.x = np.zeros((5, 1))
        self.P = np.eye(5)

@dataclass(frozen=True)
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


@dataclass
class _Event:
    t_s: float
    kind: str  # "pose" | "odom"
    z: tuple[float, ...]  # (x, y, yaw) | (v, omega)
    # the state after applying it: the filter's own arrays, never written after (every step makes
    # new ones), so they are kept without a copy and copied only when a late pose rewinds to them
    x: np.ndarray | None = None
    p: np.ndarray | None = None


class PoseEstimator:
    """EKF over [x, y, theta, v, omega]; call :meth:`add_odometry` each tick, :meth:`add_pose` per pose."""

    def __init__(self, cfg: EstimatorConfig | None = None) -> None:
        self.cfg = cfg or EstimatorConfig()
        self.ekf = _Ekf()
        self.ekf.P = np.diag([1.0, 1.0, 10.0, 1.0, 1.0])
        self.t_s = 0.0
        self.initialized = False
        self.last_pose_t_s = -math.inf
        self.events: list[_Event] = []
        self.counters: Counter[str] = Counter()
        c = self.cfg
        self._r_pose = np.diag([c.pose_sigma_m**2, c.pose_sigma_m**2, c.pose_sigma_yaw_rad**2])
        self._r_odom = np.diag([c.odom_sigma_v_mps**2, c.odom_sigma_w_radps**2])
        self._r_pose_diag = (c.pose_sigma_m**2, c.pose_sigma_m**2, c.pose_sigma_yaw_rad**2)
        # the prediction's F and Q, rewritten in place each step (np.eye/np.diag per call cost more
        # than the product itself on a 5-state filter); entries not written stay as allocated
        self._f = np.eye(5)
        self._q = np.zeros((5, 5))
        self._q_rates = (1e-7, 1e-7, 1e-6, c.accel_sigma_mps2**2, c.alpha_sigma_radps2**2)
        self.last_mahalanobis2 = 0.0

    # ------------------------------------------------------------------ filter primitives

    def _predict(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if dt <= 0:
            return
        ekf = self.ekf
        x, y, th, v, w = ekf.x[:, 0].tolist()
        th_mid = th + 0.5 * w * dt
        f = self._f
        c, s = math.cos(th_mid), math.sin(th_mid)
        f[0, 2], f[0, 3], f[0, 4] = -v * dt * s, dt * c, -0.5 * v * dt * dt * s
        f[1, 2], f[1, 3], f[1, 4] = v * dt * c, dt * s, 0.5 * v * dt * dt * c
        f[2, 4] = dt
        q = self._q
        r = self._q_rates
        q[0, 0], q[1, 1], q[2, 2], q[3, 3], q[4, 4] = r[0] * dt, r[1] * dt, r[2] * dt, r[3] * dt, r[4] * dt
        # the unicycle with the midpoint rule (exact enough for 20 ms steps), its Jacobian for P
        ekf.x = np.array([[x + v * dt * c], [y + v * dt * s], [_wrap(th + w * dt)], [v], [w]])
        ekf.P = f @ ekf.P @ f.T + q
        self.t_s = t_s

    def _apply(self, ev: _Event) -> bool:
        """Predict to the event and apply it; False if a pose was gated out."""
        self._predict(ev.t_s)
        ekf = self.ekf
        if ev.kind == "odom":
            zv, zw = ev.z
            ekf.x, ekf.P = kf_update(ekf.x, ekf.P, np.array([[zv], [zw]]), self._r_odom, _H_ODOM)
        else:
            zx, zy, zth = ev.z
            x0, x1, x2 = ekf.x[:3, 0].tolist()
            # the yaw measurement moved next to the state's yaw: the residual is the wrapped angle
            zth = x2 + _wrap(zth - x2)
            d2 = _mahalanobis2_3((zx - x0, zy - x1, zth - x2), ekf.P[:3, :3].tolist(), self._r_pose_diag)
            self.last_mahalanobis2 = d2
            if d2 > self.cfg.gate_chi2:
                return False
            ekf.x, ekf.P = kf_update(ekf.x, ekf.P, np.array([[zx], [zy], [zth]]), self._r_pose, _H_POSE)
        x = ekf.x  # filterpy's new array: wrapping its yaw in place touches no kept state
        x[2, 0] = _wrap(x[2, 0].item())
        ev.x, ev.p = x, ekf.P
        return True

    def _trim(self) -> None:
        horizon = self.t_s - self.cfg.history_s
        k = 0
        while k < len(self.events) - 1 and self.events[k].t_s < horizon:
            k += 1
        if k:
            del self.events[:k]

    def _reset_to(self, t_s: float, x_m: float, y_m: float, yaw_rad: float) -> None:
        v, w = (float(self.ekf.x[3, 0]), float(self.ekf.x[4, 0])) if self.initialized else (0.0, 0.0)
        self.ekf.x = np.array([[x_m], [y_m], [yaw_rad], [v], [w]])
        c = self.cfg
        self.ekf.P = np.diag([c.pose_sigma_m**2 * 4, c.pose_sigma_m**2 * 4, c.pose_sigma_yaw_rad**2 * 4, 0.05, 0.5])
        self.t_s = max(self.t_s, t_s)
        self.initialized = True
        self.last_pose_t_s = t_s
        self.events = [_Event(self.t_s, "pose", (x_m, y_m, yaw_rad), self.ekf.x.copy(), self.ekf.P.copy())]

    # ------------------------------------------------------------------ public API

    def add_odometry(self, t_s: float, v_mps: float, omega_radps: float) -> None:
        """Wheel odometry (v, omega) measured at t_s (normally the tick time)."""
        if not (math.isfinite(v_mps) and math.isfinite(omega_radps)):
            self.counters["odom_rejected"] += 1
            return
        if not self.initialized:
            self.ekf.x[3, 0], self.ekf.x[4, 0] = v_mps, omega_radps
            self.t_s = max(self.t_s, t_s)
            return
        ev = _Event(max(t_s, self.t_s), "odom", (v_mps, omega_radps))
        self._apply(ev)
        self.events.append(ev)
        self.counters["odom"] += 1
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
        later = self.events[k:]
        if later:  # rewind to the state just before the capture time, then re-filter
            base = self.events[k - 1]
            assert base.x is not None and base.p is not None
            saved = (self.ekf.x.copy(), self.ekf.P.copy(), self.t_s)
            self.ekf.x, self.ekf.P, self.t_s = base.x.copy(), base.p.copy(), base.t_s
            if not self._apply(ev):
                self.ekf.x, self.ekf.P, self.t_s = saved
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
        self._trim()
        return "accepted"

    def is_stale(self, now_s: float) -> bool:
        """True when no pose was accepted for more than ``stale_after_s`` (by capture time)."""
        return now_s - self.last_pose_t_s > self.cfg.stale_after_s

    def estimate(self, now_s: float) -> Estimate:
        """The state predicted to ``now_s`` (dead reckoning past the last measurement)."""
        x, y, th, v, w = self.ekf.x[:, 0].tolist()
        dt = max(0.0, now_s - self.t_s)
        th_mid = th + 0.5 * w * dt
        return Estimate(x + v * dt * math.cos(th_mid), y + v * dt * math.sin(th_mid),
                        _wrap(th + w * dt), v, w, now_s, self.is_stale(now_s),
                        now_s - self.last_pose_t_s, self.initialized)
