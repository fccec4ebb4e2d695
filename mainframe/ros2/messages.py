"""The contract's payloads as ROS 2 messages, written as plain dicts with the ROS field names.

Pure (no ROS import, no clock): the bag exporter writes these dicts as CDR (mcap-ros2-support),
the bridge fills rclpy messages from them (:func:`mainframe.ros2.bridge.fill`). One function per
ROS message made, so what the bridge publishes and what a bag holds cannot drift apart.

Stamps are the contract's own times (``Pose.t_capture_s``: when motion capture saw the car,
REP 105's "time of the measurement"; ``InfoSet.t_s``; …): Unix time on the testbed, simulated
seconds in simulation, where ``/clock`` carries the simulator's time (``use_sim_time``).

Which message for what (docs/ros2.md):

* pose -> ``geometry_msgs/PoseStamped`` in ``map`` and a ``geometry_msgs/TransformStamped``
  ``map`` -> ``<car>/base_link`` on ``/tf``; only valid poses (a ``missing``/``jump`` pose
  repeats the last good one, which a ROS consumer would take as a fresh measurement).
* speed -> ``geometry_msgs/TwistStamped`` in ``<car>/base_link``, ``linear.x`` = ``InfoSet.v_mps``
  (REP 103: x forward); the reference speed is in the information set.
* information set, queue, fleet status, safety event -> ``std_msgs/String`` holding the
  contract's JSON unchanged (no standard message fits them; the JSON is lossless, its schema
  named in its ``schema`` field and documented in protocol/README.md, and a ROS user needs no
  message package of ours). The queue and events are also drawn as markers.
* map and zones, cars -> ``visualization_msgs/MarkerArray``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable
from typing import Any

from mainframe import scene
from mainframe.ros2 import names
from protocol import zenoh_v1 as z
from protocol.citymap import CityMap

# visualization_msgs/Marker constants
CUBE, SPHERE, LINE_STRIP, LINE_LIST, TEXT_VIEW_FACING, TRIANGLE_LIST = 1, 2, 4, 5, 9, 11
ADD, DELETE = 0, 2


def time_msg(t_s: float) -> dict[str, int]:
    """builtin_interfaces/Time of seconds (negative or not finite: 0)."""
    if not (math.isfinite(t_s) and t_s > 0):
        return {"sec": 0, "nanosec": 0}
    ns = round(t_s * 1e9)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def header(t_s: float, frame_id: str) -> dict[str, Any]:
    return {"stamp": time_msg(t_s), "frame_id": frame_id}


def yaw_quaternion(yaw_rad: float) -> dict[str, float]:
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw_rad / 2.0), "w": math.cos(yaw_rad / 2.0)}


def pose_stamped(pose: z.Pose) -> dict[str, Any]:
    """geometry_msgs/PoseStamped of a car in ``map`` (z = 0: the mat)."""
    return {"header": header(pose.t_capture_s, names.FRAME_MAP),
            "pose": {"position": {"x": pose.x_m, "y": pose.y_m, "z": 0.0}, "orientation": yaw_quaternion(pose.yaw_rad)}}


def transform_stamped(pose: z.Pose) -> dict[str, Any]:
    """geometry_msgs/TransformStamped ``map`` -> ``<car>/base_link``."""
    return {"header": header(pose.t_capture_s, names.FRAME_MAP), "child_frame_id": names.car_frame(pose.car_id),
            "transform": {"translation": {"x": pose.x_m, "y": pose.y_m, "z": 0.0},
                          "rotation": yaw_quaternion(pose.yaw_rad)}}


def tf_message(poses: Iterable[z.Pose]) -> dict[str, Any]:
    """tf2_msgs/TFMessage of the valid poses."""
    return {"transforms": [transform_stamped(p) for p in poses if p.valid]}


def twist_stamped(info: z.InfoSet) -> dict[str, Any]:
    """geometry_msgs/TwistStamped: the car's speed along its heading, in its own frame."""
    return {"header": header(info.t_s, names.car_frame(info.car_id)),
            "twist": {"linear": {"x": info.v_mps, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}}


def json_string(payload: bytes | bytearray | memoryview | str) -> dict[str, str]:
    """std_msgs/String holding a contract payload's JSON as it was on the wire."""
    text = payload if isinstance(payload, str) else bytes(payload).decode("utf-8", errors="replace")
    return {"data": text}


def clock(clk: z.SimClock) -> dict[str, Any]:
    """rosgraph_msgs/Clock of the simulator's step time."""
    return {"clock": time_msg(clk.t_s)}


# ---------------------------------------------------------------------------- markers


def _color(rgb: Iterable[float], a: float = 1.0) -> dict[str, float]:
    r, g, b = rgb
    return {"r": float(r), "g": float(g), "b": float(b), "a": float(a)}


def _point(x: float, y: float, zz: float = 0.0) -> dict[str, float]:
    return {"x": float(x), "y": float(y), "z": float(zz)}


def _marker(ns: str, mid: int, kind: int, *, t_s: float = 0.0, frame: str = names.FRAME_MAP, **fields: Any) -> dict:
    m: dict[str, Any] = {"header": header(t_s, frame), "ns": ns, "id": mid, "type": kind, "action": ADD,
                         "pose": {"position": _point(0.0, 0.0), "orientation": yaw_quaternion(0.0)},
                         "scale": {"x": 1.0, "y": 1.0, "z": 1.0}}
    m.update(fields)
    return m


def _line(ns: str, mid: int, pts: list[tuple[float, float]], rgb: Iterable[float], width: float, *, loop: bool = False,
          zz: float = 0.0, kind: int = LINE_STRIP) -> dict:
    if loop and pts:
        pts = [*pts, pts[0]]
    return _marker(ns, mid, kind, scale={"x": width, "y": 0.0, "z": 0.0}, color=_color(rgb),
                   points=[_point(x, y, zz) for x, y in pts])


def _text(ns: str, mid: int, text: str, x: float, y: float, zz: float, rgb: Iterable[float], height: float,
          *, t_s: float = 0.0, lifetime_s: float = 0.0) -> dict:
    return _marker(ns, mid, TEXT_VIEW_FACING, t_s=t_s, pose={"position": _point(x, y, zz),
                   "orientation": yaw_quaternion(0.0)}, scale={"x": 0.0, "y": 0.0, "z": height},
                   color=_color(rgb), text=text, lifetime=_duration(lifetime_s))


def _duration(s: float) -> dict[str, int]:
    ns = max(0, round(s * 1e9))
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def map_markers(city: CityMap, step_m: float = 0.02) -> dict[str, Any]:
    """The static city (visualization_msgs/MarkerArray in ``map``): per road its surface, edges,
    dashed lane centres and name (ns ``roads``); per zone the control zones (amber) and merging
    zones (red) outlined on every road of the zone, with their L and S (ns ``zones``). The same
    drawing as the Foxglove scene (mainframe/scene.py)."""
    markers: list[dict] = []
    mid = 0

    def nid() -> int:
        nonlocal mid
        mid += 1
        return mid

    for rid, road in sorted(city.roads.items()):
        w = scene.road_half_width(city, road)
        tri: list[tuple[float, float]] = []
        ss = scene.stations(road, 0.0, road.length_m, max(step_m, 0.05))
        for a, b in itertools.pairwise(ss):
            la, ra = scene.lane_point(road, a, w)[:2], scene.lane_point(road, a, -w)[:2]
            lb, rb = scene.lane_point(road, b, w)[:2], scene.lane_point(road, b, -w)[:2]
            tri += [la, ra, lb, lb, ra, rb]
        markers.append(_marker("roads", nid(), TRIANGLE_LIST, color=_color(scene.ROAD_RGB),
                               points=[_point(x, y, -0.002) for x, y in tri]))
        for off in (w, -w):
            markers.append(_line("roads", nid(), scene.road_polyline(road, off, step_m), scene.EDGE_RGB, 0.006,
                                 loop=road.closed))
        for o in road.lanes:  # dashes of 5 cm every 10 cm
            dash: list[tuple[float, float]] = []
            for s in scene.stations(road, 0.0, road.length_m - 0.05, 0.1)[:-1]:
                dash += [scene.lane_point(road, s, o)[:2], scene.lane_point(road, s + 0.05, o)[:2]]
            markers.append(_line("roads", nid(), dash, scene.LANE_RGB, 0.004, zz=0.001, kind=LINE_LIST))
        x, y, _ = scene.lane_point(road, 0.0, w + 0.08)
        markers.append(_text("roads", nid(), f"road {rid}", x, y, 0.02, scene.EDGE_RGB, 0.05))
    for zn in city.merging_zones:
        for _, kind, outline in scene.zone_bands(city, zn):
            markers.append(_line("zones", nid(), outline, scene.ZONE_RGB[kind], 0.008, loop=True, zz=0.003))
        for e in zn.entries:
            road = city.road(e.road)
            x, y, _ = scene.lane_point(road, e.merge_start_m - zn.control_length_m,
                                        scene.road_half_width(city, road) + 0.06)
            markers.append(_text("zones", nid(), f"{zn.id}: control L={zn.control_length_m:g} m", x, y, 0.02,
                                 scene.ZONE_RGB["control"], 0.04))
        e0 = zn.entries[0]
        road0 = city.road(e0.road)
        x, y, _ = scene.lane_point(road0, e0.merge_start_m, scene.road_half_width(city, road0) + 0.06)
        markers.append(_text("zones", nid(), f"{zn.id}: merging S={zn.length_m:g} m", x, y, 0.02,
                             scene.ZONE_RGB["merge"], 0.04))
    return {"markers": markers}


class MarkerIds:
    """A stable marker id per name (rviz2 replaces a marker by (ns, id))."""

    def __init__(self) -> None:
        self._ids: dict[str, int] = {}

    def __call__(self, name: str) -> int:
        mid = self._ids.get(name)
        if mid is None:
            mid = self._ids[name] = len(self._ids) + 1
        return mid


def car_markers(state: scene.CityState, ids: MarkerIds, t_s: float, *, event_t_s: float | None = None,
                marker_s: float = scene.SAFETY_MARKER_S) -> dict[str, Any]:
    """The cars (visualization_msgs/MarkerArray in ``map``, stamped ``t_s``): per car a 0.13 x 0.105 x
    0.045 m box at its pose coloured by mode (translucent while its pose is flagged), a label
    ``id (i, j) t_m`` + mode (ns ``labels``), its virtual robot as a sphere (ns ``refs``); each
    zone's queue as text at the zone (ns ``queues``); safety events of the last ``marker_s``
    seconds of receive time (``event_t_s`` = now, in the events' receive ns / 1e9) as red spheres
    between the two cars, with that lifetime (ns ``safety``)."""
    markers: list[dict] = []
    length, width, height = scene.CAR_SIZE_M
    for cid in state.car_ids():
        c = state.cars[cid]
        pos = c.position()
        if pos is None:
            continue
        x, y, yaw, _ = pos
        rgb = scene.MODE_COLORS[c.mode]
        alpha = 0.95 if c.pose is None or c.pose.valid else 0.4
        mid = ids(cid)
        markers.append(_marker("cars", mid, CUBE, t_s=t_s,
                               pose={"position": _point(x, y, height / 2.0), "orientation": yaw_quaternion(yaw)},
                               scale={"x": length, "y": width, "z": height}, color=_color(rgb, alpha)))
        markers.append(_text("labels", mid, scene.car_label(c), x, y, 0.12, (1.0, 1.0, 1.0), 0.035, t_s=t_s))
        ref = c.reference(state.city)
        if ref is not None:
            markers.append(_marker("refs", mid, SPHERE, t_s=t_s, pose={"position": _point(ref[0], ref[1], 0.02),
                                   "orientation": yaw_quaternion(ref[2])}, scale={"x": 0.03, "y": 0.03, "z": 0.03},
                                   color=_color([0.5 + 0.5 * v for v in rgb], 0.9)))
        else:
            markers.append({**_marker("refs", mid, SPHERE, t_s=t_s), "action": DELETE})
    for zn in state.city.merging_zones:
        q = state.queues.get(zn.id)
        e0 = zn.entries[0]
        road0 = state.city.road(e0.road)
        x, y, _ = scene.lane_point(road0, e0.merge_start_m + zn.length_m / 2.0,
                                    -scene.road_half_width(state.city, road0) - 0.12)
        rows = [f"{e.i},{e.j} {e.car_id} ({e.road})" for e in q.entries] if q is not None else []
        text = f"{zn.id} queue (seq {q.seq if q else '-'})\n" + ("\n".join(rows) if rows else "empty")
        markers.append(_text("queues", ids(f"zone/{zn.id}"), text, x, y, 0.05, scene.ZONE_RGB["merge"], 0.035,
                             t_s=t_s))
    if event_t_s is not None:
        for t_ns, ev in state.events:
            left = marker_s - (event_t_s - t_ns / 1e9)
            if left <= 0:
                continue
            a, b = state.cars.get(ev.car_a), state.cars.get(ev.car_b)
            pa, pb = (a.position() if a else None), (b.position() if b else None)
            if pa is None or pb is None:
                continue
            rgb = (0.95, 0.1, 0.1) if ev.kind == "collision" else (1.0, 0.6, 0.0)
            key = f"event/{t_ns}/{ev.car_a}/{ev.car_b}"
            markers.append(_marker("safety", ids(key), SPHERE, t_s=t_s,
                                   pose={"position": _point((pa[0] + pb[0]) / 2, (pa[1] + pb[1]) / 2, 0.06),
                                         "orientation": yaw_quaternion(0.0)},
                                   scale={"x": 0.08, "y": 0.08, "z": 0.08}, color=_color(rgb, 0.6),
                                   lifetime=_duration(left)))
    return {"markers": markers}
