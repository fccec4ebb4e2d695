"""``udssc map show NAME``: draw a city map to PNG — roads, lanes, zones, approaches, conflicts, routes.

A map is data that every component trusts (the loader checks it, but only a picture shows a
researcher whether the zones sit where they expect, or which route turns where). This module
only reads a :class:`~protocol.citymap.CityMap`; it uses matplotlib's object API (no pyplot), so
it can run in any process without touching a global backend.

    udssc map show city --out city.png                  # roads, lanes, zones labelled, approaches
    udssc map show city --conflicts --routes --road-ids # plus conflict lines, every route, road ids
    udssc map show merge --routes hw_to_east            # a map by name or a path to its JSON
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from protocol.citymap import CityMap, MapError, Road, Route, load_map

SAMPLE_M = 0.01  # drawing resolution along a road
CONFLICT_COLOURS = {"same_lane": "#1f77b4", "merging": "#ff7f0e", "crossing": "#d62728"}


def _samples(road: Road, s0: float, s1: float, offset: float = 0.0) -> tuple[list[float], list[float]]:
    """Points of the road from s0 to s1 (unwrapped on a loop), ``offset`` to the left."""
    n = max(2, math.ceil(abs(s1 - s0) / SAMPLE_M) + 1)
    xs, ys = [], []
    for i in range(n):
        p = road.point_at(s0 + (s1 - s0) * i / (n - 1))
        xs.append(p.x_m - offset * math.sin(p.heading_rad))
        ys.append(p.y_m + offset * math.cos(p.heading_rad))
    return xs, ys


def _band(road: Road, s0: float, s1: float, centre: float, width: float) -> list[tuple[float, float]]:
    """The polygon of a strip ``width`` wide around lateral offset ``centre`` from s0 to s1."""
    lx, ly = _samples(road, s0, s1, centre + width / 2)
    rx, ry = _samples(road, s0, s1, centre - width / 2)
    return list(zip(lx, ly, strict=True)) + list(zip(reversed(rx), reversed(ry), strict=True))


def _extent(city: CityMap) -> tuple[float, float, float, float]:
    xs, ys = [], []
    for road in city.roads.values():
        x, y = _samples(road, 0.0, road.length_m)
        xs += x
        ys += y
    pad = city.lane_width_m * 2
    return min(xs) - pad, min(ys) - pad, max(xs) + pad, max(ys) + pad


def render(city: CityMap, out: str | Path, *, routes: bool | Sequence[str] = False, conflicts: bool = False,
           road_ids: bool = False, dpi: int = 150) -> Path:
    """Draw the map to a PNG file and return its path.

    Roads are grey lanes (``lane_width_m`` wide) with their centre lines and driving direction;
    every zone is shaded in its own colour over each approach's stretch and labelled with its id
    (kind and approach count); a triangle marks where each approach enters. ``conflicts`` draws a
    line between the middles of every related pair of approaches (blue same_lane, orange merging,
    red crossing); ``routes`` (True for all, or route ids) draws routes with their ids."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon

    x0, y0, x1, y1 = _extent(city)
    width_in = 12.0
    fig = Figure(figsize=(width_in, max(3.0, width_in * (y1 - y0) / (x1 - x0)) + 0.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.set_aspect("equal")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_facecolor("#e8efe3")
    lane_w = city.lane_width_m
    for road in city.roads.values():
        for off in road.lanes:
            ax.add_patch(Polygon(_band(road, 0.0, road.length_m, off, lane_w), closed=True, facecolor="#b9b9b9",
                                 edgecolor="none", zorder=1))
    for road in city.roads.values():
        for off in road.lanes:
            xs, ys = _samples(road, 0.0, road.length_m, off)
            ax.plot(xs, ys, color="white", lw=0.6, ls=(0, (4, 3)), zorder=2)
            step = 0.8
            n = max(1, int(road.length_m / step))
            for k in range(n):
                s = (k + 0.5) * road.length_m / n
                p = road.point_at(s)
                ax.annotate("", xy=(p.x_m + 0.05 * math.cos(p.heading_rad), p.y_m + 0.05 * math.sin(p.heading_rad)),
                            xytext=(p.x_m, p.y_m), zorder=3,
                            arrowprops={"arrowstyle": "-|>", "color": "#555555", "lw": 0.6, "mutation_scale": 7})
        if road_ids:
            p = road.point_at(road.length_m * 0.5)
            ax.text(p.x_m, p.y_m, road.id, fontsize=5, color="#333333", ha="center", va="center", zorder=8,
                    rotation=(math.degrees(p.heading_rad) + 90) % 180 - 90, rotation_mode="anchor",
                    bbox={"boxstyle": "round,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.6})
    cmap = _colours(len(city.merging_zones))
    mids: dict[tuple[str, str], tuple[float, float]] = {}
    road_pts = _road_points(city)
    placed: list[tuple[float, float]] = []
    for zi, zone in enumerate(city.merging_zones):
        colour = cmap[zi]
        cx, cy = [], []
        for e in zone.approaches:
            road = city.road(e.road)
            s0 = e.merge_start_m
            s1 = s0 + zone.span_m(e)
            ax.add_patch(Polygon(_band(road, s0, s1, 0.0, lane_w * 1.05), closed=True, facecolor=colour,
                                 edgecolor=colour, lw=0.4, alpha=0.45, zorder=4))
            p = road.point_at(s0)
            ax.plot([p.x_m], [p.y_m], marker=(3, 0, math.degrees(p.heading_rad) - 90), ms=5, color=colour,
                    mec="black", mew=0.4, zorder=6)
            m = road.point_at((s0 + s1) / 2)
            mids[(zone.id, e.id)] = (m.x_m, m.y_m)
            cx.append(m.x_m)
            cy.append(m.y_m)
        lx, ly = _label_spot(sum(cx) / len(cx), sum(cy) / len(cy), road_pts, placed, lane_w)
        placed.append((lx, ly))
        ax.text(lx, ly, f"{zone.id}\n{zone.kind}, {len(zone.approaches)} appr.", fontsize=6,
                ha="center", va="center", zorder=9, color="black",
                bbox={"boxstyle": "round,pad=0.2", "fc": colour, "ec": "black", "lw": 0.4, "alpha": 0.85})
        if conflicts:
            for c in zone.conflicts:
                (ax_, ay_), (bx_, by_) = mids[(zone.id, c.a)], mids[(zone.id, c.b)]
                ax.plot([ax_, bx_], [ay_, by_], color=CONFLICT_COLOURS[c.kind], lw=0.5, alpha=0.7, zorder=7)
    handles = []
    if conflicts:
        handles += [Line2D([], [], color=col, lw=1.2, label=f"conflict: {kind}")
                    for kind, col in CONFLICT_COLOURS.items()]
    if routes:
        wanted = list(city.routes) if routes is True else list(routes)
        handles += _draw_routes(ax, city, [city.route(r) for r in wanted])
    if handles:
        ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=6, frameon=False)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"map {city.name!r}: {len(city.roads)} roads, {len(city.merging_zones)} zones, "
                 f"{len(city.routes)} routes (lane {lane_w:.4f} m, car width {city.car_width_m} m)", fontsize=9)
    ax.grid(True, color="white", lw=0.4, alpha=0.6)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    return out


def _road_points(city: CityMap) -> np.ndarray:
    pts = []
    for road in city.roads.values():
        xs, ys = _samples(road, 0.0, road.length_m)
        pts += list(zip(xs, ys, strict=True))
    return np.asarray(pts)


def _label_spot(x: float, y: float, road_pts: np.ndarray, placed: list[tuple[float, float]],
                lane_w: float) -> tuple[float, float]:
    """Where a zone's label goes: of 16 spots around its zone, the one clearest of roads and of the
    labels already placed (so the labels of neighbouring roundabout zones do not cover each other)."""
    best, best_score = (x, y), -math.inf
    for radius in (2.2 * lane_w, 3.2 * lane_w):
        for k in range(8):
            a = math.pi / 2 - k * math.pi / 4
            cx, cy = x + radius * math.cos(a), y + radius * math.sin(a)
            road_gap = float(np.min(np.hypot(road_pts[:, 0] - cx, road_pts[:, 1] - cy)))
            label_gap = min((math.hypot(cx - px, cy - py) for px, py in placed), default=math.inf)
            score = min(road_gap, lane_w * 1.2) + min(label_gap, 4 * lane_w) - 0.1 * radius
            if score > best_score:
                best, best_score = (cx, cy), score
    return best


def _colours(n: int) -> list[tuple[float, float, float, float]]:
    from matplotlib import colormaps

    base = colormaps["tab20"]
    return [base(i % 20) for i in range(n)]


def _draw_routes(ax, city: CityMap, routes: Iterable[Route]) -> list:
    """Each route as a thin coloured line a third of a lane to the left of its lanes, id at its start."""
    from matplotlib import colormaps
    from matplotlib.lines import Line2D

    base = colormaps["Dark2"]
    handles = []
    for k, r in enumerate(routes):
        colour = base(k % 8)
        off = city.lane_width_m * (0.15 + 0.25 * (k % 3) / 2)
        xs, ys = [], []
        for leg in r.legs:
            road = city.road(leg.road)
            lx, ly = _samples(road, leg.from_m, leg.to_m, road.lanes[leg.lane] + off)
            xs += lx
            ys += ly
        ax.plot(xs, ys, color=colour, lw=0.9, alpha=0.9, zorder=5)
        ax.plot([xs[0]], [ys[0]], "o", color=colour, ms=3, zorder=5)
        ax.text(xs[0], ys[0], f" {r.id}", fontsize=5, color=colour, zorder=9, va="bottom")
        handles.append(Line2D([], [], color=colour, lw=1.2,
                              label=f"route {r.id} ({len(city.zone_passes(r))} zones)"))
    return handles


def main(argv: list[str] | None = None) -> int:
    """``udssc map show NAME [--out FILE.png] [--routes [ID ...]] [--conflicts] [--road-ids]``."""
    parser = argparse.ArgumentParser(prog="udssc map", description="city maps: render one to PNG")
    sub = parser.add_subparsers(dest="cmd", required=True)
    show = sub.add_parser("show", help="render a map (a bundled name such as 'city', or a .json path) to PNG")
    show.add_argument("name", help="bundled map name (merge, city) or path to a map JSON")
    show.add_argument("--out", type=Path, default=None, help="PNG to write (default: NAME.png here)")
    show.add_argument("--routes", nargs="*", default=None, metavar="ID",
                      help="draw routes: every route, or the ids given")
    show.add_argument("--conflicts", action="store_true", help="draw the conflict relation between approaches")
    show.add_argument("--road-ids", action="store_true", help="label every road with its id")
    show.add_argument("--dpi", type=int, default=150)
    args = parser.parse_args(argv)
    try:
        city = load_map(args.name)
    except (MapError, FileNotFoundError) as exc:
        print(f"udssc map: {exc}", file=sys.stderr)
        return 1
    routes: bool | list[str] = False if args.routes is None else (args.routes or True)
    try:
        out = render(city, args.out or Path(f"{Path(args.name).stem}.png"), routes=routes,
                     conflicts=args.conflicts, road_ids=args.road_ids, dpi=args.dpi)
    except MapError as exc:
        print(f"udssc map: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
