"""Configuration: validated frozen dataclasses; errors name the key and catch unit mistakes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from pi_runtime.cli import main
from pi_runtime.config import CarConfig, ConfigError, config_from_dict, load_config


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "car.toml"
    p.write_text(text)
    return p


def test_that_a_minimal_config_gets_defaults_and_overrides_win(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, 'id = "c1"\n'), car_id="c2", port="/dev/pts/9", connect=["tcp/1.2.3.4:7447"])
    assert (cfg.id, cfg.serial.port, cfg.zenoh.connect) == ("c2", "/dev/pts/9", ("tcp/1.2.3.4:7447",))
    assert cfg.estimator.stale_after_s == 0.2 and cfg.service.rate_hz == 50
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.id = "x"  # type: ignore[misc]


@pytest.mark.parametrize(("text", "key", "hint"), [
    ('id = "c"\n[estimator]\npose_sigma_yaw_rad = 0.6\n', "estimator.pose_sigma_yaw_rad", "degrees"),
    ('id = "c"\n[limits]\nv_max_mps = 400\n', "limits.v_max_mps", "mm/s"),
    ('id = "c"\n[vehicle]\nwheel_radius_m = 16\n', "vehicle.wheel_radius_m", "millimetres"),
    ('id = "c"\n[estimator]\nstale_after_s = 200\n', "estimator.stale_after_s", "milliseconds"),
    ('id = "c"\n[limits]\nu_min_mps2 = 0.3\n', "limits.u_min_mps2", "deceleration"),
    ('id = "c"\n[service]\ncontroller = "greedy"\n', "service.controller", "optimal"),
    ('id = "c"\n[serial]\nprot = "/dev/x"\n', "serial.prot", "unknown key"),
    ('id = "c"\n[tracking]\nzeta = "0.7"\n', "tracking.zeta", "number"),
    ('id = "bad id!"\n', "id", "characters"),
])
def test_that_an_invalid_config_names_the_key(tmp_path: Path, text: str, key: str, hint: str) -> None:
    with pytest.raises(ConfigError) as exc:
        load_config(write(tmp_path, text))
    assert str(exc.value).startswith(key) and hint in str(exc.value)


def test_that_the_cli_refuses_an_invalid_config_with_exit_code_2(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--config", str(write(tmp_path, 'id = "c"\n[limits]\ndelta_m = -1\n'))]) == 2
    assert "limits.delta_m" in capsys.readouterr().err


def test_that_the_simulators_config_shape_is_accepted() -> None:
    cfg = config_from_dict({"id": "m1", "serial": {"port": "/dev/pts/3"},
                            "zenoh": {"connect": ["tcp/127.0.0.1:7447"], "lease_ms": 10000},
                            "map": {"name": "merge", "road": "secondary", "lane": 0, "start_station_m": 3.05},
                            "limits": {"v_srz_mps": 0.3, "v_cruise_mps": 0.2},
                            "service": {"clock": "sim", "controller": "baseline", "rate_hz": 50}})
    assert isinstance(cfg, CarConfig) and cfg.service.controller == "baseline" and cfg.map.road == "secondary"
