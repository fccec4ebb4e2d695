"""Reference tracking (Oriolo 2002) on a unicycle: convergence from 5 cm / 20 deg offsets."""

from __future__ import annotations

import math
import random

import pytest

from pi_runtime.lane import Lane, VirtualRobot
from pi_runtime.tracking import (
    Pose2D,
    Reference,
    TrackingGains,
    saturate_wheels,
    track,
    tracking_errors,
    unicycle_to_wheels,
    wheel_command_mmps,
    wheels_to_unicycle,
)
from protocol.citymap import load_map

TRACK_M = 0.09
DT_S = 0.02


def unicycle_step(pose: Pose2D, left_mps: float, right_mps: float, dt: float) -> Pose2D:
    """Exact unicycle step for constant wheel speeds (test-side plant)."""
    v, w = 0.5 * (left_mps + right_mps), (right_mps - left_mps) / TRACK_M
    if abs(w) < 1e-12:
        return Pose2D(pose.x_m + v * dt * math.cos(pose.theta_rad), pose.y_m + v * dt * math.sin(pose.theta_rad),
                      pose.theta_rad)
    th1 = pose.theta_rad + w * dt
    return Pose2D(pose.x_m + v / w * (math.sin(th1) - math.sin(pose.theta_rad)),
                  pose.y_m - v / w * (math.cos(th1) - math.cos(pose.theta_rad)), th1)


def run_tracking(start_s: float, lateral_m: float, heading_rad: float, seconds: float = 8.0) -> list[float]:
    lane = Lane(load_map("merge").road("main"))
    vr = VirtualRobot(lane, start_s, 0.2)
    ref = vr.reference()
    pose = Pose2D(ref.x_m - lateral_m * math.sin(ref.theta_rad), ref.y_m + lateral_m * math.cos(ref.theta_rad),
                  ref.theta_rad + heading_rad)
    gains = TrackingGains()
    errors = []
    for _ in range(round(seconds / DT_S)):
        ref = vr.reference()
        v, w = track(pose, ref, gains)
        left_mmps, right_mmps = wheel_command_mmps(v, w, TRACK_M, 0.6)
        pose = unicycle_step(pose, left_mmps / 1000, right_mmps / 1000, DT_S)
        vr.step(DT_S, 0.0)
        ref = vr.reference()
        errors.append(math.hypot(ref.x_m - pose.x_m, ref.y_m - pose.y_m))
    return errors


@pytest.mark.parametrize(("name", "start_s"), [("straight", 0.0), ("arc", 2.55)])
@pytest.mark.parametrize(("lateral_m", "heading_deg"), [(0.05, 20.0), (-0.05, -20.0), (0.05, -20.0)])
def test_that_tracking_converges_below_5_mm_on_straight_and_arc(name: str, start_s: float, lateral_m: float,
                                                                 heading_deg: float) -> None:
    errors = run_tracking(start_s, lateral_m, math.radians(heading_deg), seconds=4.0 if name == "arc" else 8.0)
    assert errors[0] > 0.04
    assert max(errors[-25:]) < 0.005, f"{name}: final error {errors[-1] * 1000:.2f} mm"


def test_that_errors_are_expressed_in_the_robot_frame() -> None:
    e = tracking_errors(Pose2D(0.0, 0.0, math.pi / 2), Reference(0.0, 1.0, math.pi / 2 + 0.1, 0.2, 0.0))
    assert e.e1_m == pytest.approx(1.0)
    assert e.e2_m == pytest.approx(0.0, abs=1e-12)
    assert e.e3_rad == pytest.approx(0.1)


def test_that_on_the_reference_the_command_is_the_feedforward() -> None:
    ref = Reference(1.0, 2.0, 0.3, 0.25, 0.4)
    v, w = track(Pose2D(1.0, 2.0, 0.3), ref, TrackingGains())
    assert (v, w) == pytest.approx((0.25, 0.4))


def test_that_wheel_kinematics_include_the_track_width() -> None:
    left, right = unicycle_to_wheels(0.2, 1.0, TRACK_M)
    assert (left, right) == pytest.approx((0.2 - 0.045, 0.2 + 0.045))
    assert wheels_to_unicycle(left, right, TRACK_M) == pytest.approx((0.2, 1.0))


def test_that_saturation_keeps_the_curvature() -> None:
    left, right = unicycle_to_wheels(0.7, 4.0, TRACK_M)
    sl, sr, k = saturate_wheels(left, right, 0.6)
    assert max(abs(sl), abs(sr)) == pytest.approx(0.6)
    assert k < 1
    v, w = wheels_to_unicycle(sl, sr, TRACK_M)
    assert w / v == pytest.approx(4.0 / 0.7)


def test_that_the_tracking_law_is_the_law_of_the_robot_frame_errors() -> None:
    # track() computes the errors inline: the same numbers as the law written on tracking_errors()
    rng = random.Random(5)
    gains = TrackingGains()
    for _ in range(500):
        pose = Pose2D(rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi))
        ref = Reference(pose.x_m + rng.gauss(0, 0.05), pose.y_m + rng.gauss(0, 0.05), rng.uniform(-math.pi, math.pi),
                        rng.choice([0.0, 0.01, -0.1, rng.uniform(-0.5, 0.5)]), rng.uniform(-6.0, 6.0))
        e = tracking_errors(pose, ref)
        a = max(gains.a_radps, 1.1 * abs(ref.omega_radps))
        k2 = (a * a - ref.omega_radps**2) / max(abs(ref.v_mps), gains.v_floor_mps)
        want_v = ref.v_mps * math.cos(e.e3_rad) + 2.0 * gains.zeta * a * e.e1_m
        want_w = ref.omega_radps + k2 * (1.0 if ref.v_mps >= 0 else -1.0) * e.e2_m + 2.0 * gains.zeta * a * e.e3_rad
        assert track(pose, ref, gains) == (want_v, want_w)
