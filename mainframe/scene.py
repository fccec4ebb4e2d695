"""The city as Foxglove sees it: the map and the contract's messages as well-known scene schemas.

Pure (no I/O, no clock): every function takes the time to stamp as ``t_ns``. The live view
(:mod:`mainframe.live`), the operator page (:mod:`mainframe.web`) and the recorder (through
:class:`SceneRecording`) all build what they show from here, so a live run and its recording
look the same.

What is drawn (frame ``city`` = map coordinates, z up; one frame ``car/<id>`` per car):

* ``/city/map`` (SceneUpdate, static): road surfaces, road edges, dashed lane centres, the
  control zones (amber outline) and merging zones (red outline) on every road of a zone.
* ``/tf`` (FrameTransforms): ``city`` -> ``car/<id>`` from the car's Pose (the mainframe's
  motion capture), or from its own CarTelemetry estimate while no Pose has arrived.
* ``/city/cars`` (SceneUpdate): per car a 0.13 x 0.105 x 0.045 m box in its own frame (frame
  locked, so it follows /tf), coloured by :func:`car_mode`, a white nose marking the front, a
  label ``id (i, j) t_m``, and its virtual robot (``InfoSet.p_ref_m`` along its road and lane)
  as a small sphere in the ``city`` frame.
* ``/city/zones`` (SceneUpdate): each zone's queue as text, safety events as red markers
  between the two cars (5 s lifetime).
* ``/car/<id>/speed`` (JSON, schema ``udssc.speed/1``): v_mps and v_ref_mps per InfoSet, to plot.

Times: every Foxglove timestamp is the *receive* time the caller passes (wall clock live, log
time in a recording), never the message's own ``t_s``: in simulation those are simulated
seconds from 0, which would put the scene in 1970 and apart from the receive-time timeline.
The message times stay visible in the labels and the speed JSON.
"""

from __future__ import annotations

import itertools
import json
import math
import threading
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

from foxglove.messages import (
    Color,
    CubePrimitive,
    Duration,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    TriangleListPrimitive,
    Vector3,
)

from protocol import zenoh_v1 as z
from protocol.citymap import CityMap, MergingZone, Road

# ---------------------------------------------------------------------------- names

FRAME_CITY = "city"
TOPIC_MAP = "/city/map"
TOPIC_CARS = "/city/cars"
TOPIC_ZONES = "/city/zones"
TOPIC_TF = "/tf"
SPEED_SCHEMA_NAME = "udssc.speed/1"
CAR_SIZE_M = (0.13, 0.105, 0.045)  # length, width, height of a Zumo 32U4 (sim_harness/vehicle_model.toml)
SAFETY_MARKER_S = 5.0  # how long a safety event stays drawn


def car_frame(car_id: str) -> str:
    """The Foxglove frame of one car (child of ``city`` in /tf)."""
    return f"car/{car_id}"


def topic_speed(car_id: str) -> str:
    """The plottable JSON channel of one car's speed and reference speed."""
    return f"/car/{car_id}/speed"


SPEED_JSON_SCHEMA: dict[str, Any] = {
    "title": SPEED_SCHEMA_NAME,
    "type": "object",
    "properties": {
        "car_id": {"type": "string"},
        "t_s": {"type": "number", "description": "InfoSet.t_s (the car's clock; simulated time in simulation)"},
        "v_mps": {"type": "number", "description": "estimated speed"},
        "v_ref_mps": {"type": "number", "description": "speed of the virtual robot the car tracks"},
        "u_ref_mps2": {"type": "number"},
        "p_m": {"type": "number"},
        "p_ref_m": {"type": "number"},
        "region": {"type": "string"},
    },
}

# ---------------------------------------------------------------------------- modes

# The car's own decision mode (pi_runtime/merging.py MergeState.mode) is not in the contract, so
# the colour is derived from what is on the wire, in this order (first match wins):
#   stopped  CarTelemetry.state is idle, stopped or fault, or FleetStatus says the car is not alive
#   brake    CarTelemetry.state is stopping (a stop/estop or a stale pose), or the virtual robot
#            decelerates at the cars' u_min (InfoSet.u_ref_mps2 <= BRAKE_U_MPS2: the rear-end monitor)
#   yield    in the control zone and holding (the virtual robot stands: v_ref ~ 0), or slowing down
#            without a plan (t_m_s = 0 and u_ref < 0: no queue place yet, waiting for the predecessor's
#            Y, or the baseline's stop line)
#   profile  in the control or merging zone with a merging time (InfoSet.t_m_s > 0): following the
#            energy-optimal profile to t_m, or crossing the zone
#   cruise   everything else (road speed, car following)
#   unknown  neither an InfoSet nor a CarTelemetry received yet
MODES = ("cruise", "profile", "yield", "brake", "stopped", "unknown")
BRAKE_U_MPS2 = -0.28  # just above the cars' u_min of -0.3 m/s^2 (pi_runtime/config.py limits.u_min_mps2)
STANDING_MPS = 0.005
MODE_COLORS: dict[str, tuple[float, float, float]] = {
    "cruise": (0.20, 0.70, 0.30),
    "profile": (0.20, 0.45, 0.95),
    "yield": (1.00, 0.70, 0.10),
    "brake": (0.90, 0.15, 0.15),
    "stopped": (0.45, 0.45, 0.45),
    "unknown": (0.85, 0.85, 0.85),
}


def car_mode(info: z.InfoSet | None, tel: z.CarTelemetry | None, alive: bool | None = None, *,
             brake_u_mps2: float = BRAKE_U_MPS2) -> str:
    """The colour class of a car from its latest InfoSet and CarTelemetry (rules in MODES' comment)."""
    if alive is False or (tel is not None and tel.state in ("idle", "stopped", "fault")):
        return "stopped"
    if tel is not None and tel.state == "stopping":
        return "brake"
    if info is None:
        return "unknown" if tel is None else "cruise"
    if info.u_ref_mps2 <= brake_u_mps2:
        return "brake"
    if info.region == "control" and (info.v_ref_mps <= STANDING_MPS
                                     or (info.t_m_s == 0.0 and info.u_ref_mps2 < 0.0)):
        return "yield"
    if info.region in ("control", "merge") and info.t_m_s > 0.0:
        return "profile"
    return "cruise"


LINK_ERROR_KEYS = ("link_ack_timeout", "link_ack_lost", "link_tx_error", "link_tx_dropped", "link_disconnects",
                   "link_open_failed", "link_hello_timeout", "link_configure_failed", "link_incompatible",
                   "tx_failed", "fw_watchdog_trips")


def link_errors(tel: z.CarTelemetry | None) -> int:
    """Link trouble of a car as one number: the firmware decoder's rejections (serial_err_*), nacks,
    and the link's timeouts, losses and reconnects (pi_runtime/link.py counters)."""
    if tel is None:
        return 0
    c = tel.counters
    return sum(v for k, v in c.items() if k.startswith(("serial_err_", "link_nack_"))) + \
        sum(c.get(k, 0) for k in LINK_ERROR_KEYS)


# ---------------------------------------------------------------------------- decoding by key

_CLASS_OF_LEAF = {"info": z.InfoSet, "telemetry": z.CarTelemetry}


def payload_class(key: str) -> type | None:
    """The contract class of a ``udssc/v1/...`` key that the city view shows, or None (sim, liveliness)."""
    parts = str(key).split("/")
    if len(parts) < 3 or "/".join(parts[:2]) != z.PREFIX:
        return None
    rest = parts[2:]
    if len(rest) == 2 and rest[0] == "pose":
        return z.Pose
    if len(rest) == 3 and rest[0] == "car":
        return _CLASS_OF_LEAF.get(rest[2])
    if len(rest) == 3 and rest[0] == "coord" and rest[2] == "queue":
        return z.QueueSnapshot
    if rest == ["fleet", "status"]:
        return z.FleetStatus
    if rest == ["events", "safety"]:
        return z.SafetyEvent
    if len(rest) == 3 and rest[:2] == ["fleet", "cmd"]:
        return z.FleetCommand
    return None


def decode_sample(key: str, payload: Any, stats: z.DecodeStats) -> Any:
    """Strictly decode a sample for the city view; None for keys it does not show or bad input
    (counted in ``stats``; a per-car payload whose id differs from its key's is a ``key`` rejection)."""
    cls = payload_class(key)
    if cls is None:
        return None
    msg = stats.decode(cls, payload)
    if msg is None:
        return None
    car_id = getattr(msg, "car_id", None)
    if car_id is not None and cls is not z.FleetStatus:
        try:
            key_car = z.car_id_from_key(key)
        except z.PayloadError:
            key_car = car_id
        if key_car != car_id:
            stats.ok -= 1
            stats.rejected["key"] += 1
            stats.last_error = f"{key}: payload car_id {car_id!r} is not the key's {key_car!r}"
            return None
    return msg


# ---------------------------------------------------------------------------- the state shown


@dataclass
class CarView:
    """What is known of one car: its latest messages of each kind."""

    car_id: str
    pose: z.Pose | None = None
    info: z.InfoSet | None = None
    telemetry: z.CarTelemetry | None = None
    fleet: z.FleetCar | None = None

    def position(self) -> tuple[float, float, float, str] | None:
        """(x, y, yaw, source): the mainframe's pose, else the car's own estimate."""
        if self.pose is not None:
            return self.pose.x_m, self.pose.y_m, self.pose.yaw_rad, "pose"
        if self.telemetry is not None:
            return self.telemetry.x_m, self.telemetry.y_m, self.telemetry.yaw_rad, "telemetry"
        return None

    def reference(self, city: CityMap) -> tuple[float, float, float] | None:
        """Where the virtual robot is now: its InfoSet carried to the car's newest Pose or telemetry time."""
        if self.info is None:
            return None
        times = [m.t_capture_s for m in (self.pose,) if m is not None] + \
                [m.t_s for m in (self.telemetry,) if m is not None]
        return reference_point(city, self.info, max(times) if times else None)

    @property
    def mode(self) -> str:
        return car_mode(self.info, self.telemetry, None if self.fleet is None else self.fleet.alive)


@dataclass
class CityState:
    """The latest message of every kind the city view shows; fed decoded messages, pure."""

    city: CityMap
    max_events: int = 50
    cars: dict[str, CarView] = field(default_factory=dict)
    queues: dict[str, z.QueueSnapshot] = field(default_factory=dict)
    fleet: z.FleetStatus | None = None
    events: deque[tuple[int, z.SafetyEvent]] = field(default_factory=deque)  # (receive ns, event)
    commands: deque[tuple[int, str, z.FleetCommand]] = field(default_factory=deque)  # (receive ns, key, cmd)

    def car(self, car_id: str) -> CarView:
        c = self.cars.get(car_id)
        if c is None:
            c = self.cars[car_id] = CarView(car_id)
        return c

    def apply(self, msg: Any, t_ns: int = 0, key: str = "") -> str:
        """Take one decoded message; returns what it changed: "pose", "car", "zones", "fleet", ""."""
        if isinstance(msg, z.Pose):
            self.car(msg.car_id).pose = msg
            return "pose"
        if isinstance(msg, z.InfoSet):
            self.car(msg.car_id).info = msg
            return "car"
        if isinstance(msg, z.CarTelemetry):
            self.car(msg.car_id).telemetry = msg
            return "car"
        if isinstance(msg, z.QueueSnapshot):
            self.queues[msg.zone_id] = msg
            return "zones"
        if isinstance(msg, z.FleetStatus):
            self.fleet = msg
            for fc in msg.cars:
                self.car(fc.car_id).fleet = fc
            return "car"
        if isinstance(msg, z.SafetyEvent):
            self.events.append((t_ns, msg))
            while len(self.events) > self.max_events:
                self.events.popleft()
            return "zones"
        if isinstance(msg, z.FleetCommand):
            if any(k == key and c.seq == msg.seq and c.cmd == msg.cmd for _, k, c in self.commands):
                return ""  # a repeat (send_command puts every command three times with one seq)
            self.commands.append((t_ns, key, msg))
            while len(self.commands) > 20:
                self.commands.popleft()
            return "fleet"
        return ""

    def car_ids(self) -> list[str]:
        return sorted(self.cars)

    def to_json(self) -> dict[str, Any]:
        """Everything the operator page shows, as JSON-able data."""
        cars = []
        for cid in self.car_ids():
            c = self.cars[cid]
            pos = c.position()
            info, tel, fc = c.info, c.telemetry, c.fleet
            ref = c.reference(self.city)
            cars.append({
                "id": cid, "mode": c.mode,
                "x": pos[0] if pos else None, "y": pos[1] if pos else None, "yaw": pos[2] if pos else None,
                "source": pos[3] if pos else "",
                "valid": c.pose.valid if c.pose is not None else None,
                "flags": list(c.pose.flags) if c.pose is not None else [],
                "road": info.road if info else "", "region": info.region if info else "",
                "queue_i": info.queue_i if info else 0, "queue_j": info.queue_j if info else 0,
                "t_m_s": info.t_m_s if info else 0.0, "v_mps": info.v_mps if info else (tel.v_mps if tel else None),
                "v_ref_mps": info.v_ref_mps if info else None,
                "ref": {"x": ref[0], "y": ref[1]} if ref else None,
                "state": tel.state if tel else (fc.state if fc else ""),
                "stop_reason": tel.stop_reason if tel else "",
                "battery_mv": tel.battery_mv if tel else (fc.battery_mv if fc else None),
                "fw_version": tel.fw_version if tel else (fc.fw_version if fc else ""),
                "sw_version": tel.sw_version if tel else (fc.sw_version if fc else ""),
                "link_ok": tel.link_ok if tel else None, "pose_fresh": tel.pose_fresh if tel else None,
                "link_errors": link_errors(tel),
                "alive": fc.alive if fc else None, "last_seen_s": fc.last_seen_s if fc else None,
            })
        return {
            "cars": cars,
            "fleet": asdict(self.fleet) if self.fleet else None,
            "queues": [asdict(q) for _, q in sorted(self.queues.items())],
            "events": [dict(asdict(e), received_ns=t) for t, e in reversed(self.events)],
            "commands": [dict(asdict(c), key=k, received_ns=t) for t, k, c in reversed(self.commands)],
        }


# ---------------------------------------------------------------------------- geometry


def lane_point(road: Road, s: float, offset: float) -> tuple[float, float, float]:
    """(x, y, heading) at station s, ``offset`` to the left of the road's centre line."""
    p = road.point_at(s)
    return p.x_m - offset * math.sin(p.heading_rad), p.y_m + offset * math.cos(p.heading_rad), p.heading_rad


def stations(road: Road, s0: float, s1: float, step: float) -> list[float]:
    """Stations from s0 to s1 (both included), at most ``step`` apart, evenly spaced."""
    n = max(1, math.ceil((s1 - s0) / step))
    return [s0 + (s1 - s0) * k / n for k in range(n + 1)]


def road_polyline(road: Road, offset: float = 0.0, step_m: float = 0.02) -> list[tuple[float, float]]:
    """Points of a road's line at a lateral offset (left +), one every ``step_m``; a closed road's
    last point is its first (draw it as a loop)."""
    pts = [lane_point(road, s, offset)[:2] for s in stations(road, 0.0, road.length_m, step_m)]
    return pts[:-1] if road.closed else pts


def road_half_width(city: CityMap, road: Road) -> float:
    return max(abs(o) for o in road.lanes) + city.lane_width_m / 2.0


def band_outline(city: CityMap, road: Road, s0: float, s1: float, step_m: float = 0.02) -> list[tuple[float, float]]:
    """The outline of a road's stretch [s0, s1] (stations, unwrapped): left edge forward, right edge back."""
    w = road_half_width(city, road)
    ss = stations(road, s0, s1, step_m)
    left = [lane_point(road, s, w)[:2] for s in ss]
    right = [lane_point(road, s, -w)[:2] for s in reversed(ss)]
    return left + right


def zone_bands(city: CityMap, zone: MergingZone) -> list[tuple[str, str, list[tuple[float, float]]]]:
    """(road, "control" | "merge", outline) of a zone on each of its roads."""
    out = []
    for e in zone.entries:
        road = city.road(e.road)
        out.append((e.road, "control", band_outline(city, road, e.merge_start_m - zone.control_length_m,
                                                     e.merge_start_m)))
        out.append((e.road, "merge", band_outline(city, road, e.merge_start_m, e.merge_start_m + zone.length_m)))
    return out


MAX_REF_AHEAD_S = 1.5  # how far the virtual robot is carried forward from its InfoSet (they come at 1 Hz
#                        outside a zone: drawn as published, it would lag a car at 0.2 m/s by up to 0.2 m)


def reference_p(info: z.InfoSet, t_s: float | None = None) -> float:
    """The virtual robot's p at ``t_s`` (same clock as ``info.t_s``): InfoSet.p_ref_m carried forward
    with its v_ref and u_ref for at most MAX_REF_AHEAD_S, never backwards (a braking robot stops)."""
    p = info.p_ref_m
    if t_s is None:
        return p
    dt = min(max(t_s - info.t_s, 0.0), MAX_REF_AHEAD_S)
    v, u = max(info.v_ref_mps, 0.0), info.u_ref_mps2
    if u < 0.0 and v + u * dt < 0.0:
        dt = -v / u
    return p + v * dt + 0.5 * u * dt * dt


def reference_point(city: CityMap, info: z.InfoSet, t_s: float | None = None) -> tuple[float, float, float] | None:
    """(x, y, heading) of the virtual robot a car tracks: :func:`reference_p` along the zone pass the
    car's p is measured on, from where the car is on its route (``d_m``; a car naming no route is on
    its road's own). None if the route is not on the map."""
    route_id = info.route or info.road
    if not city.has_route(route_id):
        return None
    route = city.route(route_id) if route_id in city.routes else city.road_route(route_id, _lane(city, info))
    p = city.route_point(route, info.d_m - info.p_m + reference_p(info, t_s))
    return p.x_m, p.y_m, p.heading_rad


def _lane(city: CityMap, info: z.InfoSet) -> int:
    return info.lane if 0 <= info.lane < len(city.roads[info.road].lanes) else 0


def city_bounds(city: CityMap, margin_m: float = 0.2) -> tuple[float, float, float, float]:
    """(x_min, y_min, x_max, y_max) of every road's edges plus a margin."""
    xs, ys = [], []
    for road in city.roads.values():
        w = road_half_width(city, road)
        for off in (w, -w):
            for x, y in road_polyline(road, off, 0.05):
                xs.append(x)
                ys.append(y)
    return min(xs) - margin_m, min(ys) - margin_m, max(xs) + margin_m, max(ys) + margin_m


def _mm(pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    return [(round(x, 4), round(y, 4)) for x, y in pts]


def map_json(city: CityMap, step_m: float = 0.03) -> dict[str, Any]:
    """The map as polylines for the operator page's SVG (same geometry as the 3D scene, 0.1 mm)."""
    roads = []
    for rid, road in sorted(city.roads.items()):
        w = road_half_width(city, road)
        roads.append({"id": rid, "closed": road.closed, "half_width_m": w,
                      "lanes": [_mm(road_polyline(road, o, step_m)) for o in road.lanes],
                      "edges": [_mm(road_polyline(road, w, step_m)), _mm(road_polyline(road, -w, step_m))]})
    zones = [{"id": zn.id, "bands": [{"road": r, "kind": k, "outline": _mm(o)} for r, k, o in zone_bands(city, zn)]}
             for zn in city.merging_zones]
    x0, y0, x1, y1 = city_bounds(city)
    return {"name": city.name, "lane_width_m": city.lane_width_m, "bounds": [x0, y0, x1, y1],
            "car_size_m": list(CAR_SIZE_M[:2]), "roads": roads, "zones": zones}


# ---------------------------------------------------------------------------- Foxglove messages


def timestamp(t_ns: int) -> Timestamp:
    t_ns = max(int(t_ns), 0)
    return Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _yaw_quat(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def _pose(x: float = 0.0, y: float = 0.0, zz: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=zz), orientation=_yaw_quat(yaw))


def _points(pts: Iterable[tuple[float, float]], zz: float = 0.0) -> list[Point3]:
    return [Point3(x=x, y=y, z=zz) for x, y in pts]


def _line(pts: list[tuple[float, float]], rgb: tuple[float, float, float], thickness: float, *, loop: bool = False,
          zz: float = 0.0, a: float = 1.0, kind: LinePrimitiveLineType | None = None) -> LinePrimitive:
    t = kind if kind is not None else (LinePrimitiveLineType.LineLoop if loop else LinePrimitiveLineType.LineStrip)
    return LinePrimitive(type=t, pose=_pose(), thickness=thickness, scale_invariant=False, points=_points(pts, zz),
                         color=_color(rgb, a))


def _text(text: str, x: float, y: float, zz: float, rgb: tuple[float, float, float] = (1, 1, 1),
          size: float = 14.0) -> TextPrimitive:
    return TextPrimitive(pose=_pose(x, y, zz), billboard=True, font_size=size, scale_invariant=True,
                         color=_color(rgb), text=text)


ROAD_RGB = (0.16, 0.16, 0.18)
EDGE_RGB = (0.75, 0.75, 0.78)
LANE_RGB = (0.95, 0.95, 0.95)
ZONE_RGB = {"control": (1.0, 0.65, 0.0), "merge": (0.95, 0.1, 0.1)}


def _surface(city: CityMap, road: Road, step_m: float) -> TriangleListPrimitive:
    w = road_half_width(city, road)
    ss = stations(road, 0.0, road.length_m, step_m)
    pts: list[Point3] = []
    for a, b in itertools.pairwise(ss):
        la, ra = lane_point(road, a, w), lane_point(road, a, -w)
        lb, rb = lane_point(road, b, w), lane_point(road, b, -w)
        for x, y, _ in (la, ra, lb, lb, ra, rb):
            pts.append(Point3(x=x, y=y, z=-0.002))
    return TriangleListPrimitive(pose=_pose(), points=pts, color=_color(ROAD_RGB))


def city_scene(city: CityMap, t_ns: int, step_m: float = 0.02) -> SceneUpdate:
    """The static map: one entity per road (surface, edges, dashed lane centres, name) and one per
    merging zone (control zones amber, merging zones red, outlined on every road of the zone)."""
    ts = timestamp(t_ns)
    entities = []
    for rid, road in sorted(city.roads.items()):
        w = road_half_width(city, road)
        lines = [_line(road_polyline(road, off, step_m), EDGE_RGB, 0.006, loop=road.closed) for off in (w, -w)]
        for o in road.lanes:  # dashes of 5 cm every 10 cm
            dash: list[tuple[float, float]] = []
            for s in stations(road, 0.0, road.length_m - 0.05, 0.1)[:-1]:
                dash += [lane_point(road, s, o)[:2], lane_point(road, s + 0.05, o)[:2]]
            lines.append(_line(dash, LANE_RGB, 0.004, zz=0.001, kind=LinePrimitiveLineType.LineList))
        x, y, _ = lane_point(road, 0.0, w + 0.08)
        entities.append(SceneEntity(timestamp=ts, frame_id=FRAME_CITY, id=f"road/{rid}", lines=lines,
                                    triangles=[_surface(city, road, max(step_m, 0.05))],
                                    texts=[_text(f"road {rid}", x, y, 0.02, EDGE_RGB, 12.0)]))
    for zn in city.merging_zones:
        lines = [_line(outline, ZONE_RGB[kind], 0.008, loop=True, zz=0.003)
                 for _, kind, outline in zone_bands(city, zn)]
        texts = []
        for e in zn.entries:
            road = city.road(e.road)
            x, y, _ = lane_point(road, e.merge_start_m - zn.control_length_m, road_half_width(city, road) + 0.06)
            texts.append(_text(f"{zn.id}: control L={zn.control_length_m:g} m", x, y, 0.02, ZONE_RGB["control"], 11.0))
        e0 = zn.entries[0]
        x, y, _ = lane_point(city.road(e0.road), e0.merge_start_m, road_half_width(city, city.road(e0.road)) + 0.06)
        texts.append(_text(f"{zn.id}: merging S={zn.length_m:g} m", x, y, 0.02, ZONE_RGB["merge"], 11.0))
        entities.append(SceneEntity(timestamp=ts, frame_id=FRAME_CITY, id=f"zone/{zn.id}", lines=lines, texts=texts))
    return SceneUpdate(entities=entities)


def car_label(c: CarView) -> str:
    """``id (i, j) t_m`` plus the mode: what an operator reads next to a car."""
    info = c.info
    q = f"({info.queue_i}, {info.queue_j})" if info and info.queue_i else "(-, -)"
    tm = f"t_m {info.t_m_s:.2f} s" if info and info.t_m_s > 0 else "t_m -"
    extra = "" if c.pose is None or c.pose.valid else f" pose {'/'.join(c.pose.flags) or 'invalid'}"
    return f"{c.car_id} {q} {tm}\n{c.mode}{extra}"


def car_entities(city: CityMap, c: CarView, t_ns: int) -> list[SceneEntity]:
    """A car's box (in its own frame, frame locked: it moves with /tf) and its virtual robot."""
    ts = timestamp(t_ns)
    mode = c.mode
    rgb = MODE_COLORS[mode]
    alpha = 0.95 if c.pose is None or c.pose.valid else 0.4
    length, width, height = CAR_SIZE_M
    body = CubePrimitive(pose=_pose(0.0, 0.0, height / 2.0), size=Vector3(x=length, y=width, z=height),
                         color=_color(rgb, alpha))
    nose = CubePrimitive(pose=_pose(length / 2.0 - 0.012, 0.0, height / 2.0 + 0.001),
                         size=Vector3(x=0.02, y=width * 0.8, z=height + 0.002), color=_color((1, 1, 1), alpha))
    out = [SceneEntity(timestamp=ts, frame_id=car_frame(c.car_id), id=f"car/{c.car_id}", frame_locked=True,
                       cubes=[body, nose], texts=[_text(car_label(c), 0.0, 0.0, 0.11)],
                       metadata=[])]
    ref = c.reference(city)
    if ref is not None:
        sphere = SpherePrimitive(pose=_pose(ref[0], ref[1], 0.02, ref[2]), size=Vector3(x=0.03, y=0.03, z=0.03),
                                 color=_color(tuple(0.5 + 0.5 * v for v in rgb), 0.9))  # type: ignore[arg-type]
        out.append(SceneEntity(timestamp=ts, frame_id=FRAME_CITY, id=f"ref/{c.car_id}", spheres=[sphere]))
    return out


def cars_scene(state: CityState, t_ns: int, car_ids: Iterable[str] | None = None) -> SceneUpdate:
    """Every car (or the given ones) that has a position: box, label, virtual robot."""
    ids = state.car_ids() if car_ids is None else car_ids
    entities: list[SceneEntity] = []
    for cid in ids:
        c = state.cars.get(cid)
        if c is not None and c.position() is not None:
            entities += car_entities(state.city, c, t_ns)
    return SceneUpdate(entities=entities)


def car_transform(c: CarView, t_ns: int) -> FrameTransform | None:
    pos = c.position()
    if pos is None:
        return None
    return FrameTransform(timestamp=timestamp(t_ns), parent_frame_id=FRAME_CITY, child_frame_id=car_frame(c.car_id),
                          translation=Vector3(x=pos[0], y=pos[1], z=0.0), rotation=_yaw_quat(pos[2]))


def transforms(state: CityState, t_ns: int, car_ids: Iterable[str] | None = None) -> FrameTransforms:
    """city -> car/<id> for every car (or the given ones) with a position."""
    ids = state.car_ids() if car_ids is None else car_ids
    tfs = [tf for cid in ids if cid in state.cars for tf in [car_transform(state.cars[cid], t_ns)] if tf is not None]
    return FrameTransforms(transforms=tfs)


def zones_scene(state: CityState, t_ns: int, marker_s: float = SAFETY_MARKER_S) -> SceneUpdate:
    """Each zone's queue as text next to its merging zone, and the recent safety events as markers
    (kept ``marker_s`` after they were received)."""
    ts = timestamp(t_ns)
    city = state.city
    entities = []
    for zn in city.merging_zones:
        q = state.queues.get(zn.id)
        rows = [f"{e.i}. {e.car_id} j={e.j} ({e.road})" for e in sorted(q.entries, key=lambda e: e.i)] if q else []
        text = f"queue {zn.id} (seq {q.seq if q else '-'})\n" + ("\n".join(rows) if rows else "empty")
        e0 = zn.entries[0]
        road = city.road(e0.road)
        x, y, _ = lane_point(road, e0.merge_start_m + zn.length_m / 2.0, road_half_width(city, road) + 0.35)
        entities.append(SceneEntity(timestamp=ts, frame_id=FRAME_CITY, id=f"queue/{zn.id}",
                                    texts=[_text(text, x, y, 0.05, (1.0, 0.85, 0.4), 12.0)]))
    for k, (t_rx, ev) in enumerate(state.events):
        age_s = (t_ns - t_rx) / 1e9
        if age_s > marker_s:
            continue
        a, b = state.cars.get(ev.car_a), state.cars.get(ev.car_b)
        pa, pb = (a.position() if a else None), (b.position() if b else None)
        if pa is None or pb is None:
            continue
        mx, my = (pa[0] + pb[0]) / 2.0, (pa[1] + pb[1]) / 2.0
        rgb = (1.0, 0.0, 0.0) if ev.kind == "collision" else (1.0, 0.5, 0.0)
        life = Duration.from_secs(max(marker_s - age_s, 0.001))
        entities.append(SceneEntity(
            timestamp=ts, frame_id=FRAME_CITY, id=f"safety/{ev.car_a}-{ev.car_b}-{k}", lifetime=life,
            spheres=[SpherePrimitive(pose=_pose(mx, my, 0.03), size=Vector3(x=0.2, y=0.2, z=0.02),
                                     color=_color(rgb, 0.5))],
            texts=[_text(f"{ev.kind} {ev.car_a}-{ev.car_b} {ev.distance_m:.3f} m", mx, my, 0.15, rgb, 13.0)]))
    return SceneUpdate(entities=entities)


def speed_json(info: z.InfoSet) -> dict[str, Any]:
    """The plot sample of one InfoSet (``udssc.speed/1``)."""
    return {"car_id": info.car_id, "t_s": info.t_s, "v_mps": info.v_mps, "v_ref_mps": info.v_ref_mps,
            "u_ref_mps2": info.u_ref_mps2, "p_m": info.p_m, "p_ref_m": info.p_ref_m, "region": info.region}


# ---------------------------------------------------------------------------- recordings


@dataclass(frozen=True)
class SceneMessage:
    """One well-known-schema message to write next to the contract's JSON in an MCAP file:
    register ``schema_name``/``schema_encoding``/``schema_data`` once, a channel per ``topic`` with
    ``message_encoding``, then add ``data``."""

    topic: str
    schema_name: str
    schema_encoding: str  # "protobuf" (Foxglove well-known schemas) or "jsonschema"
    schema_data: bytes
    message_encoding: str  # "protobuf" or "json"
    data: bytes


def _proto(topic: str, msg: Any) -> SceneMessage:
    schema = type(msg).get_schema()
    return SceneMessage(topic, schema.name, schema.encoding, bytes(schema.data), "protobuf", msg.encode())


_SPEED_SCHEMA_BYTES = json.dumps(SPEED_JSON_SCHEMA).encode()


def speed_message(info: z.InfoSet) -> SceneMessage:
    return SceneMessage(topic_speed(info.car_id), SPEED_SCHEMA_NAME, "jsonschema", _SPEED_SCHEMA_BYTES, "json",
                        json.dumps(speed_json(info), separators=(",", ":")).encode())


_POSE_PREFIX = z.PREFIX + "/pose/"


class SceneFeed:
    """The scene messages of a stream of contract samples, throttled by their (receive or log) time.

    One implementation for both consumers. The recorder calls :meth:`messages_for` with every
    sample it writes and writes what it returns in the same file at the same log time; the live
    view calls :meth:`ingest` for the samples of a tick, then :meth:`due`. What comes out: the map
    first and again every ``map_period_s`` (so a seek in Foxglove finds it), one speed sample per
    InfoSet, and -- only when something changed -- the transforms of the cars that moved at most
    ``tf_hz``, and the cars' and the zones' scenes at most ``scene_hz``. Bad payloads are counted
    in :attr:`stats` and produce nothing.
    """

    def __init__(self, city: CityMap, *, scene_hz: float = 20.0, tf_hz: float = 50.0,
                 map_period_s: float = 10.0) -> None:
        if not (scene_hz > 0 and tf_hz > 0 and map_period_s > 0):
            raise ValueError("scene_hz, tf_hz and map_period_s must be > 0")
        self.state = CityState(city)
        self.stats = z.DecodeStats()
        self._scene_ns = int(1e9 / scene_hz)
        self._tf_ns = int(1e9 / tf_hz)
        self._map_ns = int(map_period_s * 1e9)
        never = -(1 << 62)
        self._last_map = self._last_tf = self._last_cars = self._last_zones = never
        self._dirty_tf: set[str] = set()
        self._dirty_cars: set[str] = set()
        self._dirty_zones = False
        self._shown: set[str] = set()  # cars drawn at least once
        self._map: SceneMessage | None = None
        self._pending_poses: dict[str, tuple[bytes, int]] = {}  # pose key -> newest (payload, time)
        self._flush_ns = min(self._tf_ns, self._scene_ns)
        self._last_flush = never

    def ingest(self, topic: str, data: bytes, t_ns: int) -> list[SceneMessage]:
        """Take one sample; returns what is due at once (its speed sample, for an InfoSet). A Pose is
        only kept: the newest of each car is decoded when transforms or scenes are next due (poses
        come at 100 Hz per car, transforms go out at ``tf_hz``), so a bad Pose is counted only if it
        is the newest of its car then."""
        if str(topic).startswith(_POSE_PREFIX):
            self._pending_poses[topic] = (data, int(t_ns))
            return []
        return self._take(topic, data, t_ns)

    def _take(self, topic: str, data: bytes, t_ns: int) -> list[SceneMessage]:
        msg = decode_sample(topic, data, self.stats)
        if msg is None:
            return []
        car_id = getattr(msg, "car_id", None)
        before = self.state.cars.get(car_id) if car_id is not None else None
        was_valid = before.pose.valid if before is not None and before.pose is not None else None
        what = self.state.apply(msg, int(t_ns), topic)
        if car_id is not None and what in ("pose", "car"):
            c = self.state.cars[car_id]
            if what == "pose" or c.pose is None:  # the car's own estimate places it until a Pose arrives
                self._dirty_tf.add(car_id)
            if what == "car" or car_id not in self._shown or was_valid != msg.valid:
                self._dirty_cars.add(car_id)
        elif isinstance(msg, z.FleetStatus):
            self._dirty_cars.update(c.car_id for c in msg.cars)
        elif what == "zones":
            self._dirty_zones = True
        return [speed_message(msg)] if isinstance(msg, z.InfoSet) else []

    def due(self, t_ns: int, *, force: bool = False) -> list[SceneMessage]:
        """What is due at ``t_ns``; ``force``: everything now (a viewer just subscribed)."""
        t = int(t_ns)
        out: list[SceneMessage] = []
        if self._pending_poses and (force or t - self._last_flush >= self._flush_ns):
            self._last_flush = t
            pending, self._pending_poses = self._pending_poses, {}
            for topic, (data, t_rx) in pending.items():
                self._take(topic, data, t_rx)
        if force or t - self._last_map >= self._map_ns:
            self._last_map = t
            if self._map is None:  # static: built once (0.1 s of CPU), stamped with its first time
                self._map = _proto(TOPIC_MAP, city_scene(self.state.city, t))
            out.append(self._map)
        if force:
            self._dirty_tf.update(self.state.cars)
            self._dirty_cars.update(self.state.cars)
            self._dirty_zones = True
        if self._dirty_tf and (force or t - self._last_tf >= self._tf_ns):
            self._last_tf = t
            out.append(_proto(TOPIC_TF, transforms(self.state, t, sorted(self._dirty_tf))))
            self._dirty_tf.clear()
        if self._dirty_cars and (force or t - self._last_cars >= self._scene_ns):
            self._last_cars = t
            ids = sorted(cid for cid in self._dirty_cars if self.state.cars[cid].position() is not None)
            if ids:
                out.append(_proto(TOPIC_CARS, cars_scene(self.state, t, ids)))
            self._shown.update(ids)
            self._dirty_cars.difference_update(ids)
        if self._dirty_zones and (force or t - self._last_zones >= self._scene_ns):
            self._last_zones = t
            self._dirty_zones = any((t - t_rx) / 1e9 <= SAFETY_MARKER_S for t_rx, _ in self.state.events)
            out.append(_proto(TOPIC_ZONES, zones_scene(self.state, t)))
        return out

    def messages_for(self, topic: str, data: bytes, log_time_ns: int) -> list[SceneMessage]:
        """The scene messages to record after the sample ``data`` recorded on ``topic`` at ``log_time_ns``
        (the recorder's one call; see README "Seeing the city")."""
        return self.ingest(topic, data, log_time_ns) + self.due(log_time_ns)


# ---------------------------------------------------------------------------- between a view's ticks

EVERY_ONE_KEYS = (z.KEY_SAFETY_EVENTS, z.PREFIX + "/fleet/cmd/")  # kept one by one, not only the newest


class SampleBuffer:
    """What a view's Zenoh callback keeps until the view's next tick: the newest payload of each
    key, and every safety event and fleet command (at most ``keep_events``, the newest), with
    receive times. Thread-safe; the callback copies and stores, nothing else (decoding happens on
    the view's thread). The lockstep's ``sim/`` and the liveliness keys are not views' business."""

    def __init__(self, clock_ns: Callable[[], int], keep_events: int) -> None:
        self._clock_ns = clock_ns
        self._keep = keep_events
        self._lock = threading.Lock()
        self._latest: dict[str, tuple[bytes, int]] = {}
        self._events: list[tuple[str, bytes, int]] = []
        self.stored = 0  # grows with every sample kept (a view's "something changed" version)

    def on_sample(self, sample: Any) -> None:
        try:
            key = str(sample.key_expr)
            if not key.startswith(z.PREFIX + "/") or "/sim/" in key or "/alive/" in key:
                return
            item = (sample.payload.to_bytes(), self._clock_ns())
        except Exception:
            return  # unreadable: nothing to show
        with self._lock:
            if key.startswith(EVERY_ONE_KEYS):
                self._events.append((key, *item))
                del self._events[:-self._keep]  # the view has not looked for a long time: keep the newest
            else:
                self._latest[key] = item
            self.stored += 1

    def take(self) -> list[tuple[str, bytes, int]]:
        """Everything kept since the last call, (key, payload, receive ns) in receive order."""
        with self._lock:
            latest, self._latest = self._latest, {}
            events, self._events = self._events, []
        return sorted([*events, *((k, d, t) for k, (d, t) in latest.items())], key=lambda it: it[2])
