"""The merge scenario file (``scenarios/merge.toml``): one validated set of parameters."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path

from protocol.citymap import CityMap, load_map

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"


class ScenarioError(ValueError):
    """The scenario file is invalid; the message names the key."""


@dataclass(frozen=True)
class RoadGroup:
    road: str
    cars: int
    lead_station_m: float
    spacing_m: float

    def stations(self) -> list[float]:
        return [self.lead_station_m - k * self.spacing_m for k in range(self.cars)]


@dataclass(frozen=True)
class MergeParams:
    delta_m: float
    v_srz_mps: float
    v_min_mps: float
    v_max_mps: float
    u_min_mps2: float
    u_max_mps2: float
    v_cruise_mps: float

    def __post_init__(self) -> None:
        if not 0 <= self.v_min_mps < self.v_cruise_mps <= self.v_max_mps:
            raise ScenarioError("params: need 0 <= v_min_mps < v_cruise_mps <= v_max_mps")
        if not self.v_min_mps < self.v_srz_mps <= self.v_max_mps:
            raise ScenarioError("params.v_srz_mps must lie in (v_min_mps, v_max_mps]")
        if not self.u_min_mps2 < 0 < self.u_max_mps2:
            raise ScenarioError("params: need u_min_mps2 < 0 < u_max_mps2")
        if self.v_max_mps > 0.7:
            raise ScenarioError(f"params.v_max_mps = {self.v_max_mps}: a Zumo saturates at ~0.7 m/s (mm/s?)")


@dataclass(frozen=True)
class Scenario:
    name: str
    map_name: str
    seed: int
    control_hz: float
    duration_s: float
    max_duration_s: float
    settle_s: float
    params: MergeParams
    main: RoadGroup
    secondary: RoadGroup
    mocap_rate_hz: float
    mocap_noise_pos_m: float
    mocap_noise_yaw_rad: float
    mocap_latency_s: float

    def city(self) -> CityMap:
        return load_map(self.map_name)

    def with_cars(self, main: int | None = None, secondary: int | None = None) -> Scenario:
        return replace(self, main=replace(self.main, cars=self.main.cars if main is None else main),
                       secondary=replace(self.secondary,
                                         cars=self.secondary.cars if secondary is None else secondary))

    def report_params(self) -> dict:
        """The report's ``params``: L, S, delta, v_srz, v_min, v_max, u_min, u_max (SI units)."""
        zone = self.city().merging_zones[0]
        p = self.params
        return {"L": zone.control_length_m, "S": zone.length_m, "delta": p.delta_m, "v_srz": p.v_srz_mps,
                "v_min": p.v_min_mps, "v_max": p.v_max_mps, "u_min": p.u_min_mps2, "u_max": p.u_max_mps2,
                "v_cruise": p.v_cruise_mps}

    def validate_against_map(self) -> None:
        city = self.city()
        for group in (self.main, self.secondary):
            road = city.road(group.road)
            if group.cars and (group.cars - 1) * group.spacing_m >= road.length_m:
                raise ScenarioError(f"{group.road}: {group.cars} cars at {group.spacing_m} m do not fit the loop")
            if group.cars > 1 and group.spacing_m < self.params.delta_m:
                raise ScenarioError(f"{group.road}.spacing_m must be >= params.delta_m")


def load_scenario(path: str | Path = "merge") -> Scenario:
    p = Path(path)
    if not p.exists():
        p = SCENARIO_DIR / f"{path}.toml"
    try:
        d = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ScenarioError(f"no scenario {path!r} (looked for {p})") from None
    if d.get("schema") != "udssc.scenario/1":
        raise ScenarioError(f"{p}: schema must be 'udssc.scenario/1'")
    try:
        mocap = d["mocap"]
        sc = Scenario(
            name=d["name"], map_name=d["map"], seed=int(d["seed"]), control_hz=float(d["control_hz"]),
            duration_s=float(d["duration_s"]), max_duration_s=float(d["max_duration_s"]),
            settle_s=float(d["settle_s"]), params=MergeParams(**{k: float(v) for k, v in d["params"].items()}),
            main=RoadGroup("main", **d["main"]), secondary=RoadGroup("secondary", **d["secondary"]),
            mocap_rate_hz=float(mocap["rate_hz"]), mocap_noise_pos_m=float(mocap["noise_pos_m"]),
            mocap_noise_yaw_rad=math.radians(float(mocap["noise_yaw_deg"])),
            mocap_latency_s=float(mocap["latency_s"]),
        )
    except KeyError as exc:
        raise ScenarioError(f"{p}: missing key {exc}") from None
    except TypeError as exc:
        raise ScenarioError(f"{p}: {exc}") from None
    sc.validate_against_map()
    return sc
