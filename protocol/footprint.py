"""Car footprints: oriented rectangles (length x width from the vehicle model) and their separation.

Two cars collide when their footprints overlap; a near miss is two footprints closer than a
threshold without touching. The separation of two convex polygons is the smallest vertex-to-edge
distance when they are apart, and minus the smallest penetration depth along the separating-axis
candidates (the rectangles' edge normals) when they overlap.

``separation_m`` is the readable reference; ``separations_m`` computes the same numbers for whole
arrays of pose pairs (numpy), which is what the merge report needs for every pair of cars at every
sample (35 cars, 595 pairs, thousands of samples).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping

import numpy as np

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


def _overlap(r_self: np.ndarray | float, centre: np.ndarray, r_other: np.ndarray) -> np.ndarray:
    """Overlap of the intervals [-r_self, r_self] and [centre - r_other, centre + r_other]."""
    return np.minimum(r_self, centre + r_other) - np.maximum(-r_self, centre - r_other)


def _vertices_to_box(cx: np.ndarray, cy: np.ndarray, c: np.ndarray, s: np.ndarray, hl: float,
                     hw: float) -> np.ndarray:
    """Smallest distance from the 4 corners of a rectangle centred at (cx, cy), turned by (c, s) = (cos,
    sin) in the frame of an equal axis-aligned one, to that (filled) rectangle."""
    best = np.full(cx.shape, np.inf)
    for sx, sy in ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)):
        vx = cx + c * (sx * hl) - s * (sy * hw)
        vy = cy + s * (sx * hl) + c * (sy * hw)
        best = np.minimum(best, np.hypot(np.maximum(np.abs(vx) - hl, 0.0), np.maximum(np.abs(vy) - hw, 0.0)))
    return best


def separations_m(a: np.ndarray, b: np.ndarray, length_m: float, width_m: float) -> np.ndarray:
    """``separation_m`` for N pose pairs at once: a, b (N, 3) -> (N,), negative when overlapping.

    Same separating-axis test, written in each rectangle's own frame. When apart, the distance of
    two convex polygons is attained at a vertex of one of them, so it is the smallest distance of
    the 8 corners to the other (filled) rectangle."""
    a = np.asarray(a, dtype=float).reshape(-1, 3)
    b = np.asarray(b, dtype=float).reshape(-1, 3)
    hl, hw = length_m / 2, width_m / 2
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    ca, sa, cb, sb = np.cos(a[:, 2]), np.sin(a[:, 2]), np.cos(b[:, 2]), np.sin(b[:, 2])
    c, s = ca * cb + sa * sb, ca * sb - sa * cb  # cos, sin of yaw_b - yaw_a
    bx, by = ca * dx + sa * dy, -sa * dx + ca * dy  # b's centre in a's frame
    ax, ay = -(cb * dx + sb * dy), sb * dx - cb * dy  # a's centre in b's frame
    ext_l = hl * np.abs(c) + hw * np.abs(s)  # one rectangle's half extent along the other's length axis
    ext_w = hl * np.abs(s) + hw * np.abs(c)  # ... and along its width axis
    overlap = np.stack([_overlap(hl, bx, ext_l), _overlap(hw, by, ext_w),
                        _overlap(hl, ax, ext_l), _overlap(hw, ay, ext_w)])
    apart = np.any(overlap <= 0.0, axis=0)
    out = -overlap.min(axis=0)
    if apart.any():
        i = np.nonzero(apart)[0]
        out[i] = np.minimum(_vertices_to_box(bx[i], by[i], c[i], s[i], hl, hw),
                            _vertices_to_box(ax[i], ay[i], c[i], -s[i], hl, hw))
    return out
