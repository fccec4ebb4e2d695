"""`udssc calibrate` as a process against a simulated off-nominal car: the emulated firmware on a pty,
its body moved by a vehicle model up to 10 % off nominal, its marker off the axle, motion capture
over a real Zenoh router on loopback, all on the wall clock. The wheels' correction is then the
firmware's (configure_wheels, acked by the emulated core): the ground speeds of commanded wheels
before and after, measured on the simulated body."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from test_pi_lap import free_port

from pi_runtime.calibrate import FIRMWARE_WHEEL_RADIUS_M
from pi_runtime.cli import make_link
from pi_runtime.config import config_from_dict, load_config
from protocol import zenoh_v1 as z
from protocol.serial_messages import STATUS_WHEELS_CALIBRATED, SetWheelSpeeds, Telemetry
from sim_harness.mat import MatCar, RealtimeMat
from sim_harness.vehicle_model import load_vehicle_model, off_nominal

CAR = "cal1"


def wheel_errors(car: MatCar, port: str, left: int, right: int,
                 cfg: Path | None = None) -> tuple[float, float, Telemetry]:
    """Command (left, right) mm/s for 1.2 s through the link of ``udssc car`` (make_link: its handshake
    sends the config's [calibration], the nominal wheel without one) and drive back; the wheels' ground
    speeds over the last 0.4 s against the command (relative error), and the telemetry then."""
    car_cfg = load_config(cfg) if cfg is not None else config_from_dict({"id": CAR, "serial": {"port": port}})
    link = make_link(car_cfg)
    with link:
        assert link.wait_connected(5.0)
        got: list[tuple[float, float]] = []
        tel = None
        for sign in (1, -1):
            for k in range(24):  # 50 ms apart, inside the 200 ms watchdog
                link.send(SetWheelSpeeds(sign * left, sign * right))
                time.sleep(0.05)
                if sign == 1 and k >= 16:
                    got.append(car.model.ground_speeds(car.fw.ground_truth().speed_mps))
                    tel = link.telemetry
        link.stop_motors()
    assert tel is not None
    gl = sum(g[0] for g in got) / len(got) * 1000
    gr = sum(g[1] for g in got) / len(got) * 1000
    return gl / left - 1, gr / right - 1, tel


@pytest.mark.timeout(120)
def test_that_calibrate_measures_an_off_nominal_car_and_writes_its_config(tmp_path: Path) -> None:
    nominal = load_vehicle_model()
    model = off_nominal(nominal, seed=11)
    truth = {"left": model.wheel_radius_m * model.left_wheel_scale,
             "right": model.wheel_radius_m * model.right_wheel_scale}
    assert all(abs(r / FIRMWARE_WHEEL_RADIUS_M - 1) <= 0.1 for r in truth.values())
    assert abs(model.track_m / nominal.track_m - 1) <= 0.1
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(z.make_config("router", listen=[endpoint])) as session:
        car = MatCar(CAR, model, 1.0, 1.0, 0.4, seed=2)
        port = car.start()
        pub = session.declare_publisher(z.key_pose(CAR))
        mat = RealtimeMat(car, lambda p: pub.put(z.encode(p))).start()
        cfg = tmp_path / "car.toml"
        cfg.write_text(f'# a lab car\nid = "{CAR}"\n[serial]\nport = "{port}"\n[zenoh]\nconnect = ["{endpoint}"]\n')
        try:
            before_l, before_r, tel_before = wheel_errors(car, port, 200, 150)
            proc = subprocess.run(
                [sys.executable, "-m", "udssc.cli", "calibrate", "--car", CAR, "--config", str(cfg),
                 "--distance", "0.25", "--pause", "0.3"],
                capture_output=True, text=True, timeout=100, env=dict(os.environ, PYTHONUNBUFFERED="1"))
            # what `udssc car` does with the config `udssc calibrate` wrote: its handshake sends the wheels
            after_l, after_r, tel_after = wheel_errors(car, port, 200, 150, cfg)
        finally:
            mat.stop()
            car.stop()
            pub.undeclare()
    print(proc.stdout)
    print(f"true: left wheel radius {truth['left'] * 1000:.3f} mm, right {truth['right'] * 1000:.3f} mm, track "
          f"{model.track_m * 1000:.3f} mm, marker ({model.marker_x_m * 1000:.3f}, {model.marker_y_m * 1000:.3f}) mm, "
          f"yaw {math.degrees(model.marker_yaw_rad):.3f} deg")
    print(f"wheel ground speed vs command: before {before_l:+.2%} / {before_r:+.2%}, "
          f"after (the firmware's correction) {after_l:+.2%} / {after_r:+.2%}")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "wrote [calibration] to" in proc.stdout
    assert "sent configure_wheels to the firmware" in proc.stdout and "acked" in proc.stdout
    assert not tel_before.status_flags & STATUS_WHEELS_CALIBRATED and tel_after.status_flags & STATUS_WHEELS_CALIBRATED
    # before: the wheels' radii are off (each within 10 %); after: the firmware drives ground speeds
    assert max(abs(before_l), abs(before_r)) > 0.02
    assert abs(after_l) < 0.015 and abs(after_r) < 0.015
    assert (tel_after.target_left_mmps, tel_after.target_right_mmps) == (200, 150)  # the command as sent
    assert tel_after.speed_left_mmps == pytest.approx(200 * (1 + after_l), abs=15)  # ground speeds reported
    c = load_config(cfg).calibration
    assert c.enabled and cfg.read_text().startswith("# a lab car")
    assert c.left_wheel_radius_m == pytest.approx(truth["left"], rel=0.01)
    assert c.right_wheel_radius_m == pytest.approx(truth["right"], rel=0.01)
    assert c.track_m == pytest.approx(model.track_m, rel=0.015)
    assert c.left_gain == pytest.approx(1.0, abs=0.02) and c.right_gain == pytest.approx(1.0, abs=0.02)  # PI loop
    assert c.marker_x_m == pytest.approx(model.marker_x_m, abs=0.003)
    assert c.marker_y_m == pytest.approx(model.marker_y_m, abs=0.003)
    assert c.marker_yaw_rad == pytest.approx(model.marker_yaw_rad, abs=math.radians(0.5))
    assert c.fit_rms_m < 0.003
