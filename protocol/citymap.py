"""The city map: roads as sequences of straight segments and tangent arcs (seed §II.C).

One JSON format (``schema: udssc.map/1``), loaded by every component. Each segment stores
its absolute start pose, so a map that was drawn or edited by hand is checked for continuity:
a gap over 1 mm or a heading jump over 0.1° between consecutive segments is rejected,
naming the segment. Two roads whose centre lines come closer than ``car_width_m`` (optional
top-level field, default 0.105 m, the car's body width) outside a merging zone both take part in
are rejected too, naming the roads and stations: there, cars on the two roads could touch without
the merging controller knowing they conflict. Stations ``s`` run along a road from its first
segment; a closed road wraps at its length.
"""

from __future__ import annotations

import bisect
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Literal

MAX_GAP_M = 1e-3
MAX_HEADING_JUMP_RAD = math.radians(0.1)
DEFAULT_CAR_WIDTH_M = 0.105  # body width of a car (sim_harness/vehicle_model.toml)
CLEARANCE_STEP_M = 0.0025  # sampling step of the clearance check (misses at most half of it)


class MapError(ValueError):
    """The map file is malformed or geometrically inconsistent."""


def wrap_angle(a: float) -> float:
    """Wrap to (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True)
class LanePoint:
    x_m: float
    y_m: float
    heading_rad: float
    curvature_1pm: float


@dataclass(frozen=True)
class Projection:
    """A pose expressed in lane coordinates."""

    station_m: float
    lateral_m: float  # left of the lane centre is positive
    heading_error_rad: float  # pose heading minus lane heading, wrapped
    segment_index: int


@dataclass(frozen=True)
class Segment:
    """A line (curvature 0) or an arc of signed curvature (left turn positive)."""

    kind: str  # "line" | "arc"
    x0_m: float
    y0_m: float
    heading0_rad: float
    length_m: float
    curvature_1pm: float

    @cached_property
    def _geom(self) -> tuple[float, float, float, float, float, float, float]:
        # (cos h0, sin h0, centre x, centre y, start angle, |k|, swept angle): constants of the
        # segment, computed once with the same expressions as before (every car projects every tick)
        c, s = math.cos(self.heading0_rad), math.sin(self.heading0_rad)
        k = self.curvature_1pm
        if k == 0.0:
            return c, s, 0.0, 0.0, 0.0, 0.0, 0.0
        r = 1.0 / k  # signed: centre lies to the left for k > 0
        cx, cy = self.x0_m - r * s, self.y0_m + r * c
        return c, s, cx, cy, math.atan2(self.y0_m - cy, self.x0_m - cx), abs(k), self.length_m * abs(k)

    def point_at(self, ds: float) -> LanePoint:
        k = self.curvature_1pm
        h = self.heading0_rad + k * ds
        c0, s0 = self._geom[0], self._geom[1]
        if k == 0.0:
            x = self.x0_m + ds * c0
            y = self.y0_m + ds * s0
        else:
            x = self.x0_m + (math.sin(h) - s0) / k
            y = self.y0_m - (math.cos(h) - c0) / k
        return LanePoint(x, y, h, k)

    def end(self) -> LanePoint:
        return self.point_at(self.length_m)

    def closest(self, x: float, y: float) -> tuple[float, float, float]:
        """(ds along this segment, signed lateral offset, distance) of the closest point, ds clamped."""
        ds, lateral, dist, _ = self._closest(x, y)
        return ds, lateral, dist

    def _closest(self, x: float, y: float) -> tuple[float, float, float, float]:
        """:meth:`closest` plus the heading there, in one pass (the point is computed once)."""
        k = self.curvature_1pm
        c, s, cx, cy, a0, abs_k, total = self._geom
        if k == 0.0:
            ds = (x - self.x0_m) * c + (y - self.y0_m) * s
            ds = min(max(ds, 0.0), self.length_m)
            px, py = self.x0_m + ds * c, self.y0_m + ds * s
            h, sh, ch = self.heading0_rad + k * ds, s, c
        else:
            # angle swept from the start radius vector to the point's radius vector
            ap = math.atan2(y - cy, x - cx)
            sweep = ((ap - a0) if k > 0 else (a0 - ap)) % (2 * math.pi)
            if sweep > total:
                # beyond the arc's end or before its start: the nearer end (in angle)
                sweep = total if sweep - total <= 2 * math.pi - sweep else 0.0
            ds = sweep / abs_k
            h = self.heading0_rad + k * ds
            sh, ch = math.sin(h), math.cos(h)
            px, py = self.x0_m + (sh - s) / k, self.y0_m - (ch - c) / k
        lateral = -(x - px) * sh + (y - py) * ch
        return ds, lateral, math.hypot(x - px, y - py), h


@dataclass(frozen=True)
class Road:
    id: str
    closed: bool
    segments: tuple[Segment, ...]
    lanes: tuple[float, ...] = (0.0,)  # lateral offsets of lane centres, m

    @cached_property
    def length_m(self) -> float:
        return sum(seg.length_m for seg in self.segments)

    def _starts(self) -> list[float]:
        return self._segment_starts

    @cached_property
    def _segment_starts(self) -> list[float]:
        # computed once: a road is immutable, and every car projects onto it at every tick
        out, acc = [], 0.0
        for seg in self.segments:
            out.append(acc)
            acc += seg.length_m
        return out

    def normalize(self, s: float) -> float:
        """Wrap a station onto [0, length) for a closed road; clamp for an open one."""
        length = self.length_m
        if self.closed:
            return s % length
        return min(max(s, 0.0), length)

    @cached_property
    def _spans(self) -> tuple[tuple[Segment, float, float], ...]:
        return tuple((seg, s0, s0 + seg.length_m) for seg, s0 in zip(self.segments, self._starts(), strict=True))

    @cached_property
    def _ends(self) -> list[float]:
        return [b for _, _, b in self._spans]

    def _near_segments(self, s: float, w: float) -> Sequence[int]:
        """Indices, in order, of every segment that can lie within ``w`` of station s (a superset of
        those :meth:`station_distance` puts within it: its intervals widened by 1e-9 m, far more
        than rounding), found by bisection instead of testing every segment."""
        n, length = len(self.segments), self.length_m
        if self.closed and not (0.0 <= s < length and 2.0 * w + 1e-8 < length):
            return range(n)  # an unusual query: test every segment
        lo, hi = s - w - 1e-9, s + w + 1e-9
        starts, ends = self._starts(), self._ends
        near: Sequence[int] = range(bisect.bisect_left(ends, lo), bisect.bisect_right(starts, hi))
        if self.closed and (lo < 0.0 or hi > length):  # the window wraps past station 0
            wrapped = (range(bisect.bisect_left(ends, lo + length), n) if lo < 0.0
                       else range(bisect.bisect_right(starts, hi - length)))
            near = sorted({*near, *wrapped})
        return near

    def point_at(self, s: float) -> LanePoint:
        """Station -> (x, y, heading, curvature) on the road centre line."""
        s = self.normalize(s)
        starts = self._starts()
        i = bisect.bisect_right(starts, s) - 1  # the last segment starting at or before s
        if i >= 0:
            return self.segments[i].point_at(min(s - starts[i], self.segments[i].length_m))
        return self.segments[0].point_at(0.0)

    def project(self, x: float, y: float, heading_rad: float = 0.0, near_s: float | None = None,
                window_m: float | None = None) -> Projection:
        """Closest point of the road to (x, y); with ``near_s`` only segments within ``window_m``."""
        best: tuple[float, float, float, int, float] | None = None
        closed, length, spans = self.closed, self.length_m, self._spans
        windowed = False  # test each candidate against the window below
        s = w = 0.0
        order: Sequence[int] = range(len(spans))
        if near_s is not None and window_m is not None:
            if math.isfinite(near_s) and 0.0 <= window_m < math.inf:
                windowed, s, w = True, near_s, window_m
                order = self._near_segments(s, w)
            else:  # NaN, inf or a negative window: the definition itself
                order = [i for i, (_, a, b) in enumerate(spans) if not self.station_distance(near_s, a, b) > window_m]
        for i in order:
            seg, a, b = spans[i]
            # station_distance(near_s, a, b) > window_m, inlined: the same test for finite values
            if windowed and not (a <= s <= b or abs(s - a) <= w or abs(s - b) <= w or (closed and (
                    abs(s + length - a) <= w or abs(s - length - b) <= w
                    or abs(s - length - a) <= w or abs(s + length - b) <= w))):
                continue
            ds, lat, dist, h = seg._closest(x, y)
            if best is None or dist < best[4] - 1e-12:
                best = (a + ds, lat, h, i, dist)
        if best is None:
            return self.project(x, y, heading_rad)
        s, lat, h, i, _ = best
        return Projection(self.normalize(s) if closed else s, lat, wrap_angle(heading_rad - h), i)

    def station_distance(self, s: float, a: float, b: float) -> float:
        """Distance from station s to the interval [a, b] along the road (wrapping if closed)."""
        if a <= s <= b:
            return 0.0
        d = min(abs(s - a), abs(s - b))
        if self.closed:
            length = self.length_m
            d = min(d, abs(s + length - a), abs(s - length - b), abs(s - length - a), abs(s + length - b))
        return d

    def advance(self, s_from: float, s_to: float) -> float:
        """Forward distance travelled from s_from to s_to (wrapping once on a closed road)."""
        d = s_to - s_from
        if self.closed and d < 0:
            d += self.length_m
        return d


@dataclass(frozen=True)
class ZoneEntry:
    road: str
    merge_start_m: float  # station where the merging zone begins on this road
    # how far before the merging zone a car can wait without touching traffic on the other road
    # (the roads converge: closer than this they are less than a lane width apart)
    stop_line_m: float = 0.05


@dataclass(frozen=True)
class MergingZone:
    """A merging zone of length S and its control zones of length L on each road (seed §III.A)."""

    id: str
    length_m: float  # S
    control_length_m: float  # L
    entries: tuple[ZoneEntry, ...]

    def entry_for(self, road: str) -> ZoneEntry | None:
        return next((e for e in self.entries if e.road == road), None)


Region = Literal["approach", "control", "merge", "exit"]
EXIT_LENGTH_M = 1.0  # after the merging zone: the "exit" region, then "approach" again on a loop


@dataclass(frozen=True)
class ZonePos:
    """A car's place relative to a merging zone (seed §III.A)."""

    zone: MergingZone
    region: Region
    p_m: float  # from the control-zone entry; negative while approaching


@dataclass(frozen=True)
class CityMap:
    name: str
    lane_width_m: float
    roads: dict[str, Road]
    merging_zones: tuple[MergingZone, ...]

    def road(self, road_id: str) -> Road:
        try:
            return self.roads[road_id]
        except KeyError:
            raise MapError(f"map {self.name!r} has no road {road_id!r} (roads: {sorted(self.roads)})") from None

    def zone_pos(self, road_id: str, s_m: float) -> ZonePos | None:
        """Where station s of a road lies relative to its (first) merging zone: the one zone geometry.

        p = 0 at the control-zone entry, L at the merging zone, L + S at its exit (seed §III.A);
        a car within EXIT_LENGTH_M after the exit is in "exit"; elsewhere on a loop it is
        "approach" with p < 0 (the distance still to go, negative). None: the road has no zone.
        Cars, coordinator, simulator and report all place a car with this function.
        """
        road = self.road(road_id)
        for zone, start, big_l, big_s in self._zones_of.get(road_id, ()):
            p = road.advance(start, road.normalize(s_m)) if road.closed else s_m - start
            if 0.0 <= p < big_l:
                return ZonePos(zone, "control", p)
            if big_l <= p < big_l + big_s:
                return ZonePos(zone, "merge", p)
            if big_l + big_s <= p < big_l + big_s + EXIT_LENGTH_M:
                return ZonePos(zone, "exit", p)
            if road.closed and p > 0:
                p -= road.length_m
            return ZonePos(zone, "approach" if p < 0 else "exit", p)
        return None

    @cached_property
    def _zones_of(self) -> dict[str, list[tuple[MergingZone, float, float, float]]]:
        # per road, its zones as (zone, control-zone start station (normalized on a loop), L, S):
        # the constant part of zone_pos, which cars, coordinator and report call several times a tick
        out: dict[str, list[tuple[MergingZone, float, float, float]]] = {}
        for zone in self.merging_zones:
            for entry in zone.entries:
                if entry.road not in self.roads or zone.entry_for(entry.road) is not entry:
                    continue
                road = self.roads[entry.road]
                start = entry.merge_start_m - zone.control_length_m
                out.setdefault(entry.road, []).append(
                    (zone, road.normalize(start) if road.closed else start, zone.control_length_m, zone.length_m))
        return out

    def zone_position(self, road_id: str, s: float) -> tuple[MergingZone, str, float] | None:
        """(zone, region, p) while station s is in a control or merging zone, else None."""
        pos = self.zone_pos(road_id, s)
        if pos is None or pos.region not in ("control", "merge"):
            return None
        return pos.zone, pos.region, pos.p_m

    def first_entry_station(self, road_id: str, s_start_m: float) -> float:
        """Unwrapped station of the first control-zone entry at or after ``s_start_m`` (a run's
        p = unwrapped station - this, for a car that started at ``s_start_m``)."""
        road = self.road(road_id)
        zone = self.merging_zones[0]
        entry = zone.entry_for(road_id)
        if entry is None:
            raise MapError(f"road {road_id!r} has no merging zone")
        start = entry.merge_start_m - zone.control_length_m
        k = math.ceil((s_start_m - start) / road.length_m) if road.closed else 0
        return start + k * road.length_m


def _segment_from_json(road_id: str, index: int, d: dict) -> Segment:
    where = f"road {road_id!r} segment {index}"
    try:
        x0, y0 = (float(v) for v in d["start"])
        h0 = math.radians(float(d["heading_deg"]))
        kind = d["type"]
        if kind == "line":
            length, k = float(d["length_m"]), 0.0
        elif kind == "arc":
            radius = float(d["radius_m"])
            sweep = math.radians(float(d["sweep_deg"]))  # positive = left turn
            if radius <= 0:
                raise MapError(f"{where}: radius_m must be > 0 (got {radius})")
            length, k = radius * abs(sweep), math.copysign(1.0 / radius, sweep)
        else:
            raise MapError(f"{where}: type must be 'line' or 'arc', got {kind!r}")
    except (KeyError, TypeError, ValueError) as exc:
        if isinstance(exc, MapError):
            raise
        raise MapError(f"{where}: malformed ({exc})") from None
    if not length > 0:
        raise MapError(f"{where}: length must be > 0")
    return Segment(kind, x0, y0, h0, length, k)


def _check_continuity(road_id: str, segs: list[Segment], closed: bool) -> None:
    pairs = list(zip(range(len(segs) - 1), range(1, len(segs)), strict=True))
    if closed:
        pairs.append((len(segs) - 1, 0))
    for a, b in pairs:
        e, n = segs[a].end(), segs[b]
        gap = math.hypot(e.x_m - n.x0_m, e.y_m - n.y0_m)
        jump = abs(wrap_angle(e.heading_rad - n.heading0_rad))
        if gap > MAX_GAP_M:
            raise MapError(f"road {road_id!r} segment {b}: starts {gap * 1000:.2f} mm from the end of segment {a}")
        if jump > MAX_HEADING_JUMP_RAD:
            raise MapError(
                f"road {road_id!r} segment {b}: heading jumps {math.degrees(jump):.3f}° from the end of segment {a}"
            )


def _segment_bbox(seg: Segment) -> tuple[float, float, float, float]:
    """(x_min, y_min, x_max, y_max) of a segment: its ends, plus an arc's axis-extreme points."""
    pts = [seg.point_at(0.0), seg.end()]
    k = seg.curvature_1pm
    if k != 0.0:
        h0, h1 = seg.heading0_rad, seg.heading0_rad + k * seg.length_m
        lo, hi = min(h0, h1), max(h0, h1)
        n = math.ceil(lo / (math.pi / 2))
        while n * math.pi / 2 <= hi:
            pts.append(seg.point_at((n * math.pi / 2 - h0) / k))
            n += 1
    xs, ys = [p.x_m for p in pts], [p.y_m for p in pts]
    return min(xs), min(ys), max(xs), max(ys)


def _boxes_near(a: tuple[float, float, float, float], b: tuple[float, float, float, float], d: float) -> bool:
    return a[0] - d <= b[2] and b[0] - d <= a[2] and a[1] - d <= b[3] and b[1] - d <= a[3]


def _in_shared_zone(road: Road, s: float, spans: list[tuple[float, float]]) -> bool:
    """Whether station s lies in one of the (merge_start, S) spans of this road (wrapping if closed)."""
    for start, length in spans:
        if road.closed:
            if road.advance(road.normalize(start), road.normalize(s)) <= length + 1e-9:
                return True
        elif start - 1e-9 <= s <= start + length + 1e-9:
            return True
    return False


def _widest_lane(road: Road) -> float:
    return max((abs(v) for v in road.lanes), default=0.0)


def _check_clearance(roads: dict[str, Road], zones: list[MergingZone], car_width_m: float) -> None:
    """Reject two roads closer than a car's width (plus their lanes' offsets) outside a merging zone
    of both: every point of each road, sampled every CLEARANCE_STEP_M, against the other's segments."""
    ids = sorted(roads)
    for i, here_id in enumerate(ids):
        for there_id in ids[i + 1:]:
            for a_id, b_id in ((here_id, there_id), (there_id, here_id)):
                a, b = roads[a_id], roads[b_id]
                limit = car_width_m + _widest_lane(a) + _widest_lane(b)
                spans = []
                for z in zones:
                    ea, eb = z.entry_for(a_id), z.entry_for(b_id)
                    if ea is not None and eb is not None:
                        spans.append((ea.merge_start_m, z.length_m))
                b_boxes = [(seg, s0, _segment_bbox(seg)) for seg, s0 in zip(b.segments, b._starts(), strict=True)]
                for seg, s0 in zip(a.segments, a._starts(), strict=True):
                    box = _segment_bbox(seg)
                    near = [(sb, s0b) for sb, s0b, bb in b_boxes if _boxes_near(box, bb, limit)]
                    if not near:
                        continue
                    steps = max(1, math.ceil(seg.length_m / CLEARANCE_STEP_M))
                    for j in range(steps + 1):
                        ds = seg.length_m * j / steps
                        p = seg.point_at(ds)
                        dist, s_b = min((c[2], s0b + c[0]) for sb, s0b in near for c in [sb.closest(p.x_m, p.y_m)])
                        if dist < limit and not _in_shared_zone(a, s0 + ds, spans):
                            raise MapError(
                                f"roads {a_id!r} and {b_id!r} come {dist:.4f} m apart (closer than car_width_m "
                                f"{car_width_m} m plus lane offsets) outside a merging zone of both: {a_id!r} "
                                f"station {s0 + ds:.4f} m, {b_id!r} station {s_b:.4f} m")


def parse_map(data: dict) -> CityMap:
    """Build a CityMap from ``udssc.map/1`` data, refusing what would mislead a car: gaps, heading
    jumps, zones that do not fit, and roads closer than a car's width outside a merging zone."""
    if data.get("schema") != "udssc.map/1":
        raise MapError(f"unsupported map schema {data.get('schema')!r} (expected 'udssc.map/1')")
    roads: dict[str, Road] = {}
    for r in data.get("roads", []):
        rid = r["id"]
        segs = [_segment_from_json(rid, i, d) for i, d in enumerate(r["segments"])]
        if not segs:
            raise MapError(f"road {rid!r} has no segments")
        closed = bool(r.get("closed", False))
        _check_continuity(rid, segs, closed)
        lanes = tuple(float(v) for v in r.get("lane_offsets_m", [0.0]))
        roads[rid] = Road(rid, closed, tuple(segs), lanes)
    zones = []
    for z in data.get("merging_zones", []):
        entries = tuple(ZoneEntry(e["road"], float(e["merge_start_m"]), float(e.get("stop_line_m", 0.05)))
                        for e in z["entries"])
        zone = MergingZone(z["id"], float(z["length_m"]), float(z["control_length_m"]), entries)
        if not 0 < zone.length_m < zone.control_length_m:
            raise MapError(f"merging zone {zone.id!r}: need 0 < S < L (seed §III.A)")
        for e in entries:
            if e.road not in roads:
                raise MapError(f"merging zone {zone.id!r}: unknown road {e.road!r}")
            road = roads[e.road]
            if not road.closed and e.merge_start_m < zone.control_length_m:
                raise MapError(f"merging zone {zone.id!r}: control zone on {e.road!r} starts before the road")
        zones.append(zone)
    try:
        car_width_m = float(data.get("car_width_m", DEFAULT_CAR_WIDTH_M))
    except (TypeError, ValueError):
        raise MapError(f"car_width_m must be a number, got {data.get('car_width_m')!r}") from None
    if not (math.isfinite(car_width_m) and car_width_m > 0):
        raise MapError(f"car_width_m must be > 0, got {car_width_m}")
    _check_clearance(roads, zones, car_width_m)
    return CityMap(data.get("name", "unnamed"), float(data.get("lane_width_m", 0.1524)), roads, tuple(zones))


def load_map(path_or_name: str | Path) -> CityMap:
    """Load a map file, or a bundled map by name (e.g. ``"merge"``)."""
    p = Path(path_or_name)
    if p.suffix != ".json" and not p.exists():
        text = resources.files("protocol").joinpath("maps", f"{path_or_name}.json").read_text()
    else:
        text = p.read_text()
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MapError(f"{path_or_name}: not JSON ({exc})") from None
    return parse_map(data)
