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
    z: np.ndarray
    x: np.ndarray | None = None  # state after applying it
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
        self.last_mahalanobis2 = 0.0

    # ------------------------------------------------------------------ filter primitives

    def _predict(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if dt <= 0:
            return
        ekf = self.ekf
        th, v, w = float(ekf.x[2, 0]), float(ekf.x[3, 0]), float(ekf.x[4, 0])
        th_mid = th + 0.5 * w * dt
        f = np.eye(5)
        c, s = math.cos(th_mid), math.sin(th_mid)
        f[0, 2], f[0, 3], f[0, 4] = -v * dt * s, dt * c, -0.5 * v * dt * dt * s
        f[1, 2], f[1, 3], f[1, 4] = v * dt * c, dt * s, 0.5 * v * dt * dt * c
        f[2, 4] = dt
        qa, qw = self.cfg.accel_sigma_mps2**2, self.cfg.alpha_sigma_radps2**2
        q = np.diag([1e-7 * dt, 1e-7 * dt, 1e-6 * dt, qa * dt, qw * dt])
        x, y = float(ekf.x[0, 0]), float(ekf.x[1, 0])
        # the unicycle with the midpoint rule (exact enough for 20 ms steps), its Jacobian for P
        ekf.x = np.array([[x + v * dt * c], [y + v * dt * s], [_wrap(th + w * dt)], [v], [w]])
        ekf.P = f @ ekf.P @ f.T + q
        self.t_s = t_s

    def _apply(self, ev: _Event) -> bool:
        """Predict to the event and apply it; False if a pose was gated out."""
        self._predict(ev.t_s)
        ekf = self.ekf
        if ev.kind == "odom":
            ekf.x, ekf.P = kf_update(ekf.x, ekf.P, ev.z.reshape(2, 1), self._r_odom, _H_ODOM)
        else:
            z = ev.z.reshape(3, 1).copy()
            # the yaw measurement moved next to the state's yaw: the residual is the wrapped angle
            z[2, 0] = float(ekf.x[2, 0]) + _wrap(float(z[2, 0]) - float(ekf.x[2, 0]))
            y = z - _H_POSE @ ekf.x
            s = ekf.P[:3, :3] + self._r_pose
            d2 = float((y.T @ np.linalg.solve(s, y)).item())
            self.last_mahalanobis2 = d2
            if d2 > self.cfg.gate_chi2:
                return False
            ekf.x, ekf.P = kf_update(ekf.x, ekf.P, z, self._r_pose, _H_POSE)
        ekf.x[2, 0] = _wrap(float(ekf.x[2, 0]))
        ev.x, ev.p = ekf.x.copy(), ekf.P.copy()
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
        self.events = [_Event(self.t_s, "pose", np.array([x_m, y_m, yaw_rad]), self.ekf.x.copy(), self.ekf.P.copy())]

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
        ev = _Event(max(t_s, self.t_s), "odom", np.array([v_mps, omega_radps]))
        self._apply(ev)
        self.events.append(ev)
        self.counters["odom"] += 1
        self._trim()

    def add_pose(self, t_capture_s: float, x_m: float, y_m: float, yaw_rad: float, now_s: float) -> str:
        """A motion-capture pose captured at ``t_capture_s``; returns accepted | gated | too_old | init."""
        if not all(math.isfinite(v) for v in (t_capture_s, x_m, y_m, yaw_rad)):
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
        ev = _Event(t_capture_s, "pose", np.array([x_m, y_m, yaw_rad]))
        times = [e.t_s for e in self.events]
        k = bisect.bisect_right(times, t_capture_s)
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
        x = self.ekf.x[:, 0]
        dt = max(0.0, now_s - self.t_s)
        th, v, w = float(x[2]), float(x[3]), float(x[4])
        th_mid = th + 0.5 * w * dt
        return Estimate(float(x[0]) + v * dt * math.cos(th_mid), float(x[1]) + v * dt * math.sin(th_mid),
                        _wrap(th + w * dt), v, w, now_s, self.is_stale(now_s),
                        now_s - self.last_pose_t_s, self.initialized)
