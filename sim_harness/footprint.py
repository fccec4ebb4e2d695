"""Car footprints: oriented rectangles (length x width from the vehicle model) and their separation.

Two cars collide when their footprints overlap; a near miss is two footprints closer than a
threshold without touching. The separation of two convex polygons is the smallest vertex-to-edge
distance when they are apart, and minus the smallest penetration depth along the separating-axis
candidates (the rectangles' edge normals) when they overlap.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping

Pose = tuple[float, float, float]  # x, y, yaw (centre of the footprint)


def corners(pose: Pose, length_m: float, width_m: float) -> list[tuple[float, float]]:
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length_m / 2, width_m / 2
    return [(x + c * dx - s * dy, y + s * dx + c * dy) for dx, dy in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]


def _point_segment(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    t = ((p[0] - ax) * dx + (p[1] - ay) * dy) / (dx * dx + dy * dy)
    t = min(max(t, 0.0), 1.0)
    return math.hypot(p[0] - ax - t * dx, p[1] - ay - t * dy)


def separation_m(a: Pose, b: Pose, length_m: float, width_m: float) -> float:
    """Distance between two footprints; negative (minus the penetration depth) when they overlap."""
    ca, cb = corners(a, length_m, width_m), corners(b, length_m, width_m)
    depth = math.inf
    for yaw in (a[2], b[2]):
        for ux, uy in ((math.cos(yaw), math.sin(yaw)), (-math.sin(yaw), math.cos(yaw))):
            pa = [x * ux + y * uy for x, y in ca]
            pb = [x * ux + y * uy for x, y in cb]
            overlap = min(max(pa), max(pb)) - max(min(pa), min(pb))
            if overlap <= 0:
                depth = -1.0
                break
            depth = min(depth, overlap)
        if depth < 0:
            break
    if depth > 0:
        return -depth
    edges_a = list(zip(ca, ca[1:] + ca[:1], strict=True))
    edges_b = list(zip(cb, cb[1:] + cb[:1], strict=True))
    return min(min(_point_segment(p, *e) for p in ca for e in edges_b),
               min(_point_segment(p, *e) for p in cb for e in edges_a))


def overlapping_pairs(poses: Mapping[str, Pose], length_m: float, width_m: float,
                      threshold_m: float = 0.0) -> list[tuple[str, str, float]]:
    """Pairs whose footprints are closer than ``threshold_m`` (0: overlapping), closest first."""
    out = []
    reach = math.hypot(length_m, width_m) + threshold_m
    for (ia, pa), (ib, pb) in itertools.combinations(sorted(poses.items()), 2):
        if abs(pa[0] - pb[0]) > reach or abs(pa[1] - pb[1]) > reach:
            continue
        gap = separation_m(pa, pb, length_m, width_m)
        if gap < threshold_m:
            out.append((ia, ib, gap))
    return sorted(out, key=lambda r: r[2])
