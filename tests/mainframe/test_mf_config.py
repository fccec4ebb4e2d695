"""Configuration: the shipped files load, mistakes are caught with the key named."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mainframe.config import (
    ConfigError,
    CoordinatorConfig,
    MainframeConfig,
    PosesConfig,
    RouterConfig,
    SafetyConfig,
    config_from_dict,
    load_config,
)

CONFIGS = Path(__file__).resolve().parents[2] / "mainframe" / "configs"


@pytest.mark.parametrize("name", ["dev", "sim", "lan-wifi"])
def test_that_the_shipped_configs_load(name: str) -> None:
    cfg = load_config(CONFIGS / f"{name}.toml")
    assert isinstance(cfg, MainframeConfig)
    assert cfg.clock == ("sim" if name == "sim" else "wall")


def test_that_the_lan_config_maps_rigid_bodies_and_sets_a_wifi_lease() -> None:
    cfg = load_config(CONFIGS / "lan-wifi.toml")
    assert cfg.poses.mocap.bodies["zumo01"] == "car01"
    assert cfg.router.lease_ms == 2000 and cfg.coordinator.roads == {"car01": "main"}


def test_that_command_line_overrides_win() -> None:
    cfg = MainframeConfig().with_overrides(listen=["tcp/0.0.0.0:7448"], map="other.json", pose_source="none")
    assert (cfg.router.listen, cfg.map, cfg.poses.source) == (("tcp/0.0.0.0:7448",), "other.json", "none")


@pytest.mark.parametrize(("make", "key"), [
    (lambda: RouterConfig(lease_ms=2), "router.lease_ms"),
    (lambda: RouterConfig(listen=("localhost",)), "router.listen"),
    (lambda: PosesConfig(max_speed_mps=700.0), "poses.max_speed_mps"),
    (lambda: PosesConfig(jump_margin_m=50.0), "poses.jump_margin_m"),
    (lambda: PosesConfig(source="kinect"), "poses.source"),
    (lambda: CoordinatorConfig(queue_rate_hz=5.0), "coordinator.queue_rate_hz"),
    (lambda: SafetyConfig(near_miss_m=1.5), "safety.near_miss_m"),
    (lambda: SafetyConfig(car_width_m=-0.1), "safety.car_width_m"),
    (lambda: MainframeConfig(clock="fast"), "clock"),
])
def test_that_a_bad_value_names_its_key(make, key: str) -> None:
    with pytest.raises(ConfigError, match="^" + re.escape(key) + ":"):
        make()


def test_that_unknown_keys_and_units_slips_are_reported_from_toml() -> None:
    with pytest.raises(ConfigError, match=r"poses: unknown key\(s\) \['max_speed'\]"):
        config_from_dict({"poses": {"max_speed": 1.0}})
    with pytest.raises(ConfigError, match=r"poses\.mocap\.offset_yaw_rad.*degrees"):
        config_from_dict({"poses": {"mocap": {"offset_yaw_rad": 90.0}}})
    with pytest.raises(ConfigError, match=r"poses\.mocap\.bodies"):
        config_from_dict({"poses": {"mocap": {"bodies": {"a": "car1", "b": "car1"}}}})
    with pytest.raises(ConfigError, match=r"router: must be a table"):
        config_from_dict({"router": "tcp/1.2.3.4:7447"})


def test_that_a_broken_toml_file_is_reported_with_its_path(tmp_path: Path) -> None:
    p = tmp_path / "bad.toml"
    p.write_text("[router\nlisten = 1")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_config(p)
