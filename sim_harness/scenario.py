"""The merge scenario file (``scenarios/merge.toml``): one validated set of parameters.

Every car parameter comes from the car's own configuration (:class:`pi_runtime.config.CarConfig`):
the scenario's ``[car]`` table has the same sections (``limits``, ``idm``, ``tracking``,
``estimator``, ``merging``, ``vehicle``, ``serial``, ``service``, ``controllers``) and is applied to every
car, so a scenario can set anything a car can be configured with, and nothing is defined twice.
(``[params]``, the older name of ``[car.limits]``, is still read.) The top-level ``controller`` names
the controller plugin a run uses when the command line names none (``udssc controllers``); its
parameters are ``[car.controllers.<name>]``.

Cars are placed per road either by ``cars``/``lead_station_m``/``spacing_m`` or by an explicit
``stations_m`` list (randomized sweeps write those). A scenario whose cars overlap at the start
is refused (footprints from the vehicle model).
"""

from __future__ import annotations

import copy
import itertools
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pi_runtime.config import CarConfig, ConfigError, LimitsConfig, config_from_dict
from protocol.citymap import CityMap, load_map

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
SCHEMA = "udssc.scenario/1"
MAX_CARS = 35  # the UDSSC fleet
LOOP_FOLLOW_MARGIN_M = 0.03  # Scenario.loop_capacity: slack a queued car keeps beyond delta
CAR_SECTIONS = ("serial", "vehicle", "limits", "tracking", "estimator", "idm", "merging", "service", "controllers")
# per-car keys the simulator sets itself (one car's identity, port, endpoint, place, clock)
_SIM_OWNED = {"service": {"clock", "controller"}}


class ScenarioError(ValueError):
    """The scenario file is invalid; the message names the key."""


@dataclass(frozen=True)
class RoadGroup:
    road: str
    cars: int
    lead_station_m: float = 0.0
    spacing_m: float = 0.6
    stations_m: tuple[float, ...] | None = None  # explicit placements (lead first); overrides the above

    def __post_init__(self) -> None:
        if self.stations_m is not None:
            if len(self.stations_m) != self.cars:
                raise ScenarioError(f"{self.road}.stations_m has {len(self.stations_m)} entries for {self.cars} cars")
            if not all(math.isfinite(s) for s in self.stations_m):
                raise ScenarioError(f"{self.road}.stations_m must be finite numbers")
        if not isinstance(self.cars, int) or self.cars < 0:
            raise ScenarioError(f"{self.road}.cars must be an integer >= 0, got {self.cars!r}")
        for name in ("lead_station_m", "spacing_m"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ScenarioError(f"{self.road}.{name} must be a finite number, got {v}")
        if self.spacing_m <= 0:
            raise ScenarioError(f"{self.road}.spacing_m must be > 0, got {self.spacing_m}")

    def stations(self) -> list[float]:
        if self.stations_m is not None:
            return list(self.stations_m)
        return [self.lead_station_m - k * self.spacing_m for k in range(self.cars)]


@dataclass(frozen=True)
class Scenario:
    name: str
    map_name: str
    seed: int
    control_hz: float
    duration_s: float
    max_duration_s: float
    settle_s: float
    main: RoadGroup
    secondary: RoadGroup
    mocap_rate_hz: float
    mocap_noise_pos_m: float
    mocap_noise_yaw_rad: float
    mocap_latency_s: float
    car: dict[str, Any] = field(default_factory=dict)  # CarConfig sections applied to every car
    controller: str = "optimal"  # the controller plugin run when the command line names none

    def city(self) -> CityMap:
        return load_map(self.map_name)

    def car_config(self, car_id: str = "m1", **overrides: Any) -> CarConfig:
        """The validated configuration of one car (the scenario's ``[car]`` plus ``overrides``)."""
        data = deep_merge(copy.deepcopy(self.car), overrides)
        data["id"] = car_id
        try:
            return config_from_dict(data)
        except ConfigError as exc:
            raise ScenarioError(f"car.{exc}") from None

    @property
    def limits(self) -> LimitsConfig:
        return self.car_config().limits

    def with_cars(self, main: int | None = None, secondary: int | None = None) -> Scenario:
        def group(g: RoadGroup, n: int | None) -> RoadGroup:
            return g if n is None else replace(g, cars=n, stations_m=None)

        return replace(self, main=group(self.main, main), secondary=group(self.secondary, secondary))

    def with_spacing(self, spacing_m: float) -> Scenario:
        return replace(self, main=replace(self.main, spacing_m=spacing_m, stations_m=None),
                       secondary=replace(self.secondary, spacing_m=spacing_m, stations_m=None))

    def with_car(self, section: str, **values: Any) -> Scenario:
        """A copy with ``[car.<section>]`` values set (e.g. ``with_car("limits", v_srz_mps=0.25)``)."""
        return replace(self, car=deep_merge(copy.deepcopy(self.car), {section: values}))

    def report_params(self) -> dict:
        """The report's ``params``: L, S, delta, v_srz, v_min, v_max, u_min, u_max, v_cruise (SI units) and
        settle_s (when the start command comes: the report counts bound violations and stalls from then)."""
        zone = self.city().merging_zones[0]
        p = self.limits
        return {"L": zone.control_length_m, "S": zone.length_m, "delta": p.delta_m, "v_srz": p.v_srz_mps,
                "v_min": p.v_min_mps, "v_max": p.v_max_mps, "u_min": p.u_min_mps2, "u_max": p.u_max_mps2,
                "v_cruise": p.v_cruise_mps, "settle_s": self.settle_s}

    def loop_capacity(self, road_id: str, v_srz_mps: float | None = None) -> int | None:
        """How many cars a loop through the merging zone carries without a stop inside the zones
        (None: the road is not such a loop); ``v_srz_mps`` defaults to the scenario's.

        The cars of a loop that wait for the other road queue on their approach, at least delta
        (+ LOOP_FOLLOW_MARGIN_M of following slack) apart. Once that queue is longer than the road
        outside the zones, less what a car leaving the merging zone at v_srz needs to brake
        behind its tail (v_srz^2 / (2|u_min|)), it reaches back into the merging zone, and the
        cars behind it must stop in the control zone: v >= v_min (seed eq. speed_accel) cannot
        hold, whatever the controller. So n (delta + margin) <= loop - L - S - v_srz^2/(2|u_min|).
        On the merge map (delta = 0.3 m, v_srz <= 0.35 m/s): main 22 cars, secondary 8."""
        city = self.city()
        road = city.road(road_id)
        zone = city.merging_zones[0]
        if not road.closed or zone.entry_for(road_id) is None:
            return None
        lim = self.limits
        v = lim.v_srz_mps if v_srz_mps is None else v_srz_mps
        room = road.length_m - zone.control_length_m - zone.length_m - v * v / (2.0 * -lim.u_min_mps2)
        return max(0, math.floor(room / (lim.delta_m + LOOP_FOLLOW_MARGIN_M) + 1e-9))

    def validate(self) -> None:
        """Everything checkable before a car moves: counts, parameters, map fit."""
        n = self.main.cars + self.secondary.cars
        if n < 1:
            raise ScenarioError("the scenario has no cars (main.cars + secondary.cars = 0)")
        if n > MAX_CARS:
            raise ScenarioError(f"{n} cars: at most {MAX_CARS} (the UDSSC fleet)")
        for name in ("control_hz", "max_duration_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ScenarioError(f"{name} must be a finite number > 0, got {v}")
        if not (math.isfinite(self.duration_s) and self.duration_s >= 0):
            raise ScenarioError(f"duration_s must be >= 0 (0: until every car has merged), got {self.duration_s}")
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ScenarioError(f"settle_s must be >= 0, got {self.settle_s}")
        from pi_runtime.controllers import UnknownController, check_name

        try:
            check_name(self.controller)
        except UnknownController as exc:
            raise ScenarioError(f"controller: {exc}") from None
        lim = self.limits  # validates [car] (and its [car.controllers.<name>] tables)
        city = self.city()
        for group in (self.main, self.secondary):
            road = city.road(group.road)
            st = sorted(road.normalize(s) for s in group.stations())
            if group.cars and group.stations_m is None and (group.cars - 1) * group.spacing_m >= road.length_m:
                raise ScenarioError(f"{group.road}: {group.cars} cars at {group.spacing_m} m do not fit the loop")
            gaps = [b - a for a, b in itertools.pairwise(st)]
            if road.closed and len(st) > 1:
                gaps.append(st[0] + road.length_m - st[-1])
            if gaps and min(gaps) < lim.delta_m - 1e-9:
                raise ScenarioError(f"{group.road}: cars {min(gaps):.3f} m apart, closer than car.limits.delta_m "
                                    f"= {lim.delta_m} m")
        self._check_no_overlap(city)

    def _check_no_overlap(self, city: CityMap) -> None:
        from sim_harness.footprint import overlapping_pairs

        poses = {}
        for cid, road_id, s in self.placements():
            pt = city.road(road_id).point_at(s)
            poses[cid] = (pt.x_m, pt.y_m, pt.heading_rad)
        from sim_harness.vehicle_model import load_vehicle_model

        model = load_vehicle_model()
        pairs = overlapping_pairs(poses, model.body_length_m, model.body_width_m)
        if pairs:
            a, b, gap = pairs[0]
            raise ScenarioError(f"cars {a} and {b} overlap at the start ({-gap * 1000:.0f} mm): move them apart "
                                f"({len(pairs)} overlapping pair(s))")

    def placements(self) -> list[tuple[str, str, float]]:
        """(car id, road, start station) of every car, in the simulator's order."""
        city = self.city()
        out = []
        for group, prefix in ((self.main, "m"), (self.secondary, "s")):
            road = city.road(group.road)
            for k, station in enumerate(group.stations()):
                out.append((f"{prefix}{k + 1}", group.road, road.normalize(station)))
        return out

    def to_toml_dict(self) -> dict[str, Any]:
        """The scenario as a TOML document (``load_scenario`` reads it back to an equal Scenario)."""
        def group(g: RoadGroup) -> dict[str, Any]:
            d: dict[str, Any] = {"cars": g.cars, "lead_station_m": g.lead_station_m, "spacing_m": g.spacing_m}
            if g.stations_m is not None:
                d["stations_m"] = list(g.stations_m)
            return d

        return {"schema": SCHEMA, "name": self.name, "map": self.map_name, "seed": self.seed,
                "controller": self.controller, "control_hz": self.control_hz, "duration_s": self.duration_s,
                "max_duration_s": self.max_duration_s,
                "settle_s": self.settle_s, "car": copy.deepcopy(self.car), "main": group(self.main),
                "secondary": group(self.secondary),
                "mocap": {"rate_hz": self.mocap_rate_hz, "noise_pos_m": self.mocap_noise_pos_m,
                          "noise_yaw_deg": math.degrees(self.mocap_noise_yaw_rad), "latency_s": self.mocap_latency_s}}


def deep_merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            deep_merge(base[k], v)
        else:
            base[k] = copy.deepcopy(v)
    return base


def _car_table(d: dict[str, Any], where: Path) -> dict[str, Any]:
    car = copy.deepcopy(d.get("car", {}))
    if not isinstance(car, dict):
        raise ScenarioError(f"{where}: [car] must be a table")
    if "params" in d:  # the older name of [car.limits]
        car.setdefault("limits", {}).update(d["params"])
    for key in car:
        if key not in CAR_SECTIONS:
            raise ScenarioError(f"{where}: car.{key}: unknown section (known: {', '.join(CAR_SECTIONS)})")
    for section, keys in _SIM_OWNED.items():
        for k in keys & set(car.get(section, {})):
            hint = "a top-level `controller = NAME`, or --controller" if k == "controller" else "the command line"
            raise ScenarioError(f"{where}: car.{section}.{k} is set by the simulator (use {hint})")
    return car


def scenario_from_dict(d: dict[str, Any], where: Path | str = "scenario") -> Scenario:
    where = Path(where)
    if d.get("schema") != SCHEMA:
        raise ScenarioError(f"{where}: schema must be {SCHEMA!r}")
    try:
        mocap = d["mocap"]

        def group(road: str) -> RoadGroup:
            g = dict(d[road])
            if "stations_m" in g:
                g["stations_m"] = tuple(float(s) for s in g["stations_m"])
            return RoadGroup(road, **g)

        sc = Scenario(
            name=d["name"], map_name=d["map"], seed=int(d["seed"]), control_hz=float(d["control_hz"]),
            duration_s=float(d["duration_s"]), max_duration_s=float(d["max_duration_s"]),
            settle_s=float(d["settle_s"]), car=_car_table(d, where),
            main=group("main"), secondary=group("secondary"),
            mocap_rate_hz=float(mocap["rate_hz"]), mocap_noise_pos_m=float(mocap["noise_pos_m"]),
            mocap_noise_yaw_rad=math.radians(float(mocap["noise_yaw_deg"])),
            mocap_latency_s=float(mocap["latency_s"]), controller=str(d.get("controller", "optimal")),
        )
    except KeyError as exc:
        raise ScenarioError(f"{where}: missing key {exc}") from None
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ScenarioError):
            raise
        raise ScenarioError(f"{where}: {exc}") from None
    sc.validate()
    return sc


def read_named_toml(path: str | Path, folder: Path, what: str, error: type[Exception]) -> tuple[dict, Path]:
    """A TOML file by path, or by name in ``folder``; a missing or invalid file raises ``error``."""
    p = Path(path)
    if not p.exists():
        p = folder / f"{path}.toml"
    try:
        return tomllib.loads(p.read_text()), p
    except FileNotFoundError:
        raise error(f"no {what} {str(path)!r} (looked for {p})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{p}: not valid TOML ({exc})") from None


def load_scenario(path: str | Path = "merge") -> Scenario:
    d, p = read_named_toml(path, SCENARIO_DIR, "scenario", ScenarioError)
    return scenario_from_dict(d, p)
