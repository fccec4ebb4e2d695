"""`udssc calibrate`: the least-squares estimator on synthetic runs with known parameters, what it
refuses, how the car applies a calibration (against the emulated firmware), and the config it writes."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from test_pi_link import old_firmware_core

from pi_runtime import calibrate as cal
from pi_runtime.calibrate import (
    M_PER_COUNT,
    CalibratedLink,
    CalibrationData,
    CalibrationFitError,
    RecordedSegment,
    axle_pose,
    default_plan,
    estimate,
    write_calibration,
)
from pi_runtime.cli import make_link
from pi_runtime.config import CalibrationConfig, config_from_dict, load_config
from pi_runtime.link import NOMINAL_WHEELS, wheels_message
from protocol import zenoh_v1 as z
from protocol.serial_messages import STATUS_WHEELS_CALIBRATED, SetWheelSpeeds
from sim_harness.firmware import EmulatedFirmware
from sim_harness.vehicle_model import load_vehicle_model, off_nominal


@dataclass(frozen=True)
class Truth:
    rho_l: float = 1.0
    rho_r: float = 1.0
    gain_l: float = 1.0
    gain_r: float = 1.0
    track_m: float = 0.09
    marker: tuple[float, float, float] = (0.0, 0.0, 0.0)  # x, y, yaw offset


def synthetic_run(truth: Truth, plan: cal.Plan, *, seed: int = 0, noise_pos_m: float = 0.0005,
                  noise_yaw_rad: float = 0.003, slip_at_s: float | None = None) -> CalibrationData:
    """A unicycle driven by first-order wheel loops: encoder totals at 50 Hz, marker poses at 100 Hz."""
    rng = np.random.default_rng(seed)
    dt, tau = 0.001, 0.03
    x, y, th = 1.0, 2.0, 0.3
    u = np.zeros(2)  # the wheels' speeds in firmware units (encoder)
    e = np.zeros(2)  # encoder travel, firmware metres
    t = 0.0
    segs, poses, wheel = [], [], []
    steps: list[tuple[float, float, float]] = []
    for s in plan.segments:
        steps.append((s.left_mmps / 1000, s.right_mmps / 1000, s.duration_s))
        steps.append((0.0, 0.0, plan.pause_s))
    k = 0
    for n, (cl, cr, dur) in enumerate(steps):
        if n % 2 == 0:
            t0 = t
        for _ in range(round(dur / dt)):
            target = np.array([cl * truth.gain_l, cr * truth.gain_r])
            u += (target - u) * (dt / tau)
            e += u * dt
            vl, vr = u[0] * truth.rho_l, u[1] * truth.rho_r
            v, w = 0.5 * (vl + vr), (vr - vl) / truth.track_m
            x += v * dt * math.cos(th + 0.5 * w * dt)
            y += v * dt * math.sin(th + 0.5 * w * dt)
            th += w * dt
            t += dt
            k += 1
            if slip_at_s is not None and abs(t - slip_at_s) < dt / 2:
                x += 0.03  # bumped: the body moves without the wheels turning
            if k % 20 == 0:
                wheel.append((t, math.floor(e[0] / M_PER_COUNT), math.floor(e[1] / M_PER_COUNT)))
            if k % 10 == 0:
                ox, oy, oyaw = truth.marker
                mx = x + math.cos(th) * ox - math.sin(th) * oy + rng.normal(0, noise_pos_m)
                my = y + math.sin(th) * ox + math.cos(th) * oy + rng.normal(0, noise_pos_m)
                myaw = th + oyaw + rng.normal(0, noise_yaw_rad)
                poses.append((t, mx, my, math.atan2(math.sin(myaw), math.cos(myaw))))
        if n % 2 == 0:
            segs.append(RecordedSegment(plan.segments[n // 2].kind, plan.segments[n // 2].left_mmps,
                                        plan.segments[n // 2].right_mmps, t0, t))
    p, w_ = np.array(poses), np.array(wheel, float)
    return CalibrationData(segs, p[:, 0], p[:, 1], p[:, 2], p[:, 3], w_[:, 0], w_[:, 1], w_[:, 2])


PLAN = default_plan(distance_m=0.3, pause_s=0.3)
CASES = {
    "nominal": Truth(),
    "off by 10 %": Truth(1.08, 0.93, 1.0, 1.0, 0.099, (0.015, -0.01, 0.04)),
    "weak loop, marker behind": Truth(0.92, 1.05, 0.95, 1.03, 0.082, (-0.02, 0.012, -0.06)),
}


@pytest.mark.parametrize("truth", CASES.values(), ids=CASES.keys())
def test_that_the_estimator_recovers_known_parameters(truth: Truth) -> None:
    res = estimate(synthetic_run(truth, PLAN, seed=3))
    r0 = cal.FIRMWARE_WHEEL_RADIUS_M
    assert res.left_wheel_radius_m == pytest.approx(truth.rho_l * r0, rel=0.005)
    assert res.right_wheel_radius_m == pytest.approx(truth.rho_r * r0, rel=0.005)
    assert res.track_m == pytest.approx(truth.track_m, rel=0.005)
    assert res.left_gain == pytest.approx(truth.gain_l, rel=0.01)
    assert res.right_gain == pytest.approx(truth.gain_r, rel=0.01)
    assert res.marker_x_m == pytest.approx(truth.marker[0], abs=0.001)
    assert res.marker_y_m == pytest.approx(truth.marker[1], abs=0.001)
    assert res.marker_yaw_rad == pytest.approx(truth.marker[2], abs=0.005)
    assert res.fit_rms_m < 0.002  # the noise (0.5 mm per axis) and the counts' quantisation


def test_that_a_run_without_spins_or_with_lost_poses_or_a_bump_is_refused() -> None:
    data = synthetic_run(CASES["off by 10 %"], PLAN)
    straight_only = replace(data, segments=[s for s in data.segments if s.kind == "straight"])
    with pytest.raises(CalibrationFitError, match="needs straight runs and spins"):
        estimate(straight_only)
    spin = next(s for s in data.segments if s.kind == "spin")
    keep = ~((data.pose_t_s >= spin.t0_s) & (data.pose_t_s < spin.t1_s))
    lost = replace(data, pose_t_s=data.pose_t_s[keep], pose_x_m=data.pose_x_m[keep], pose_y_m=data.pose_y_m[keep],
                   pose_yaw_rad=data.pose_yaw_rad[keep])
    with pytest.raises(CalibrationFitError, match="motion capture lost the car"):
        estimate(lost)
    bumped = synthetic_run(CASES["off by 10 %"], PLAN, slip_at_s=PLAN.segments[0].duration_s / 2)
    with pytest.raises(CalibrationFitError, match="does not fit the motion"):
        estimate(bumped, max_fit_rms_m=0.003)


def test_that_the_plan_refuses_nonsense() -> None:
    plan = default_plan((0.1, 0.2, 0.3), 0.4, 0.12, 1.0, 0.09, 0.5)
    assert [s.kind for s in plan.segments] == ["straight"] * 6 + ["spin"] * 2
    assert plan.segments[0].duration_s == pytest.approx(4.0) and plan.segments[1].left_mmps == -100
    assert plan.segments[-1].duration_s == pytest.approx(math.pi * 0.09 / 0.12)
    for args, text in (({"speeds_mps": (0.2,)}, "at least two"), ({"speeds_mps": (100, 200)}, "0.03..0.5 m/s"),
                       ({"distance_m": 40}, "free mat"), ({"turns": 0}, "turns")):
        with pytest.raises(ValueError, match=text):
            default_plan(**args)  # type: ignore[arg-type]


def test_that_axle_pose_undoes_the_marker_offset_of_the_vehicle_model() -> None:
    model = off_nominal(load_vehicle_model(), seed=5)
    c = CalibrationConfig(enabled=True, marker_x_m=model.marker_x_m, marker_y_m=model.marker_y_m,
                          marker_yaw_rad=model.marker_yaw_rad)
    for yaw in (-3.0, -1.0, 0.0, 0.7, 2.9):
        mx, my, myaw = model.marker_pose(1.0, -0.5, yaw)
        back = axle_pose(z.Pose("c", 1.0, mx, my, myaw), c)
        assert (back.x_m, back.y_m) == pytest.approx((1.0, -0.5), abs=1e-12)
        assert math.cos(back.yaw_rad - yaw) == pytest.approx(1.0, abs=1e-12)


C_WHEELS = CalibrationConfig(enabled=True, left_gain=1.0, right_gain=0.98, left_wheel_radius_m=0.0176,
                             right_wheel_radius_m=0.0152)


def _hold(link: object, send: object, left: int, right: int, seconds: float) -> object:
    """Command (through ``send``) for ``seconds`` of firmware time, inside its watchdog; last telemetry."""
    first = link.wait_fw_time(0, 5.0)
    assert first is not None
    t = first.fw_time_ms
    while t < first.fw_time_ms + seconds * 1000:
        send(SetWheelSpeeds(left, right))
        t += 100
        assert link.wait_fw_time(t, 5.0) is not None
    return link.telemetry


def test_that_on_a_firmware_without_configure_wheels_the_pi_corrects_commands_and_speeds(
        tmp_path_factory: pytest.TempPathFactory) -> None:
    """The fallback: firmware 0.1.0 (built from git) nacks configure_wheels, so CalibratedLink does
    the calibration's wheel part on the Pi, as it did before 0x07."""
    c = C_WHEELS
    with EmulatedFirmware(realtime=True, core_so=old_firmware_core(tmp_path_factory)) as fw:
        link = make_link(config_from_dict({"id": "c1", "serial": {"port": fw.port}}))
        with link:
            assert link.wait_connected(5.0)
            # the handshake sent the nominal wheel (make_link: every handshake does) and learnt it then
            assert link.wheels_in_firmware is False and link.counters["wheels_unsupported"] == 1
            assert link.set_wheels(wheels_message(c)) is False and link.counters["wheels_unsupported"] == 2
            wrapped = CalibratedLink(link, c)
            assert wrapped.corrects
            _hold(link, wrapped.send, 220, 220, 0.15)  # ground mm/s the controller wants
            raw, seen = link.telemetry, wrapped.telemetry
            assert (raw.target_left_mmps, raw.target_right_mmps) == (200, round(220 / (0.95 * 0.98)))
            assert seen.speed_left_mmps == round(raw.speed_left_mmps * 1.1)
            assert seen.speed_right_mmps == round(raw.speed_right_mmps * 0.95)
            assert wrapped.fw_version == link.fw_version and wrapped.connected  # the rest is the link's
            assert wrapped.firmware_command(800, -800) == SetWheelSpeeds(727, -800)  # clamped to the protocol


def test_that_a_firmware_with_configure_wheels_corrects_the_wheels_itself_and_the_pi_passes_through() -> None:
    c = C_WHEELS
    with EmulatedFirmware(realtime=True) as fw:
        link = make_link(config_from_dict({"id": "c1", "serial": {"port": fw.port}}))
        with link:
            assert link.wait_connected(5.0)
            assert link.set_wheels(wheels_message(c)) is True
            wrapped = CalibratedLink(link, c)
            assert not wrapped.corrects
            tel = _hold(link, wrapped.send, 220, 220, 1.0)
            assert wrapped.telemetry is tel  # nothing rescaled on the Pi
            assert (tel.target_left_mmps, tel.target_right_mmps) == (220, 220)  # the command as sent
            assert tel.status_flags & STATUS_WHEELS_CALIBRATED
            gt = fw.ground_truth()
            # the emulator turns the wheels at 16 mm; a wheel of 17.6 mm (15.2 mm) covers rho times that
            ground = (gt.speed_mps[0] * 1.1 * 1000, gt.speed_mps[1] * 0.95 * 1000)
            assert ground[0] == pytest.approx(220, rel=0.02)
            # gain 0.98 measured, but this emulated wheel's loop has ~1: the 1/0.98 shows
            assert ground[1] == pytest.approx(220 / 0.98, rel=0.02)
            assert tel.speed_left_mmps == pytest.approx(ground[0], abs=12)  # ground speeds in telemetry
            assert tel.speed_right_mmps == pytest.approx(ground[1], abs=12)
            assert link.set_wheels(NOMINAL_WHEELS) is True  # and back: the firmware's own units again
            tel = _hold(link, link.send, 200, 200, 1.0)
            gt = fw.ground_truth()
            assert not tel.status_flags & STATUS_WHEELS_CALIBRATED
            assert gt.speed_mps[0] * 1000 == pytest.approx(200, rel=0.03)


def test_that_the_calibrated_service_hands_the_wheels_to_its_link() -> None:
    base = config_from_dict({"id": "c1"})
    with EmulatedFirmware(realtime=True) as fw:
        link = make_link(config_from_dict({"id": "c1", "serial": {"port": fw.port}}))
        with link:
            assert link.wait_connected(5.0)
            cal.CalibratedService(replace(base, calibration=C_WHEELS), link)
            assert link.params.wheels == wheels_message(C_WHEELS) and link.wheels_in_firmware is True
            cal.CalibratedService(base, link)  # no [calibration]: the nominal wheel (a firmware left calibrated)
            assert link.params.wheels == NOMINAL_WHEELS and link.wheels_in_firmware is True


def test_that_the_calibration_is_written_into_the_car_toml_keeping_everything_else(tmp_path: Path) -> None:
    path = tmp_path / "car.toml"
    path.write_text('# my car\nid = "c1"\n\n[calibration]\nenabled = true\ntrack_m = 0.1\n\n'
                    '[vehicle]  # keep me\ntrack_m = 0.09\n')
    new = CalibrationConfig(enabled=True, left_gain=0.99, track_m=0.0934, marker_x_m=0.012, date="2026-01-01")
    write_calibration(path, new)
    text = path.read_text()
    assert text.startswith('# my car\nid = "c1"\n') and "[vehicle]  # keep me\ntrack_m = 0.09" in text
    assert text.count("[calibration]") == 1
    cfg = load_config(path)
    assert cfg.calibration == new and cfg.vehicle.track_m == 0.09
    with pytest.raises(cal.CalibrationError, match="would not load"):
        write_calibration(path, replace(new, left_gain=0.7, left_wheel_radius_m=0.012))  # a command beyond 800 mm/s
    assert load_config(path).calibration == new, "a refused calibration leaves the file as it was"


def test_that_the_command_refuses_a_config_of_another_car_and_bad_options(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "car.toml"
    path.write_text('id = "c1"\n')
    assert cal.main(["--car", "c2", "--config", str(path)]) == cal.EXIT_USAGE
    assert "is the config of c1" in capsys.readouterr().err
    assert cal.main(["--car", "c1", "--config", str(path), "--distance", "0.7", "--radius", "0.5"]) == cal.EXIT_USAGE
    assert "leaves no room" in capsys.readouterr().err
    assert cal.main(["--car", "c1", "--config", str(tmp_path / "none.toml")]) == cal.EXIT_USAGE
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cal.main(["--car", "c1", "--config", str(path), "--speeds", "fast"])
    assert "not a comma-separated list" in capsys.readouterr().err


def test_that_the_calibrated_service_feeds_its_controller_axle_poses_and_the_measured_track() -> None:
    model = off_nominal(load_vehicle_model(), seed=7)
    c = CalibrationConfig(enabled=True, track_m=0.095, marker_x_m=model.marker_x_m, marker_y_m=model.marker_y_m,
                          marker_yaw_rad=model.marker_yaw_rad)
    base = config_from_dict({"id": "c1"})
    svc = cal.CalibratedService(replace(base, calibration=c), None)
    plain = cal.CalibratedService(base, None)  # no [calibration]: a plain Service
    assert svc.cfg.vehicle.track_m == 0.095 and plain.cfg.vehicle.track_m == base.vehicle.track_m
    x, y, yaw = 0.5, -0.3, 1.2
    mx, my, myaw = model.marker_pose(x, y, yaw)
    for s in (svc, plain):
        s.on_pose(z.encode(z.Pose("c1", 1.0, mx, my, myaw)))
        s.on_pose(b"not json")
        s.tick(1.0)
        assert s.stats["pose"].ok == 1 and s.stats["pose"].rejected["json"] == 1
    est, raw = svc.last_estimate, plain.last_estimate
    assert (est.x_m, est.y_m) == pytest.approx((x, y), abs=1e-6) and est.theta_rad == pytest.approx(yaw, abs=1e-6)
    assert (raw.x_m, raw.y_m) == pytest.approx((mx, my), abs=1e-6)
