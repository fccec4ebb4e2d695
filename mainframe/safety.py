"""Safety monitor: the cars' footprints at their poses → collision and near-miss events, once per episode.

Two footprints (oriented rectangles, :class:`mainframe.config.SafetyConfig`) that overlap are a
collision; closer than ``near_miss_m`` apart, a near miss: the rules of the simulation report
(which applies them to the true poses, this monitor to the motion capture's). An episode of a pair starts when its
footprints come closer than ``near_miss_m`` and ends when they are farther than ``near_miss_m +
clear_margin_m`` (the margin keeps noise at the threshold from producing a stream of events).
Inside one episode a pair reports at most one near miss and one collision. Pure: poses and time
come in as arguments.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping

from mainframe.config import SafetyConfig
from protocol.footprint import separation_m
from protocol.zenoh_v1 import SafetyEvent

log = logging.getLogger(__name__)

Pose2D = tuple[float, float, float]  # x, y, yaw of a car's footprint centre


class SafetyMonitor:
    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self._episodes: dict[tuple[str, str], set[str]] = {}  # pair → kinds already reported
        self.events: list[SafetyEvent] = []

    def step(self, t_s: float, poses: Mapping[str, Pose2D]) -> list[SafetyEvent]:
        """Check every pair of the given (valid, fresh) poses (x, y, yaw); returns the new events.
        An event's ``distance_m`` is the footprints' separation, 0 when they overlap."""
        cfg = self.config
        ids = sorted(poses)
        out: list[SafetyEvent] = []
        clear_m = cfg.near_miss_m + cfg.clear_margin_m
        # footprints this far apart or more have centres at least a diagonal farther: only the pairs of
        # closer centres are measured
        reach_m = math.hypot(cfg.car_length_m, cfg.car_width_m) + clear_m
        close = {}
        for pair in _close_pairs(ids, poses, reach_m):
            sep = separation_m(poses[pair[0]], poses[pair[1]], cfg.car_length_m, cfg.car_width_m)
            if sep < clear_m:
                close[pair] = sep
        # an episode ends when both cars are visible and clear; a car out of sight keeps it open
        for pair in list(self._episodes):
            if pair not in close and pair[0] in poses and pair[1] in poses:
                del self._episodes[pair]
        for pair, sep in close.items():
            reported = self._episodes.get(pair)
            if reported is None:
                if sep >= cfg.near_miss_m:
                    continue  # in the hysteresis band without an episode: nothing new
                reported = self._episodes[pair] = set()
            kinds = []
            if sep < cfg.near_miss_m and "near_miss" not in reported:
                kinds.append("near_miss")
            if sep < 0.0 and "collision" not in reported:
                kinds.append("collision")
            for kind in kinds:
                reported.add(kind)
                gap = max(sep, 0.0)
                ev = SafetyEvent(kind, t_s, pair[0], pair[1], gap)  # type: ignore[arg-type]
                log.warning("safety: %s between %s and %s, footprints %.3f m apart (t=%.3f s)", kind, pair[0],
                            pair[1], gap, t_s)
                out.append(ev)
        self.events.extend(out)
        return out


def _close_pairs(ids: list[str], positions: Mapping[str, tuple[float, ...]], clear_m: float,
                 ) -> dict[tuple[str, str], float]:
    """Every pair (a, b) of ``ids`` (sorted; a before b) closer than ``clear_m``, with its centre distance,
    in the order of ``ids`` (by a, then b). A sweep along x: a pair whose x differ by ``clear_m`` or more
    cannot be closer, so few pairs are measured (a numpy distance matrix cost more than this whole
    step at ten cars, and grows with the square of the fleet)."""
    pts = [(float(positions[c][0]), float(positions[c][1])) for c in ids]
    by_x = sorted(range(len(pts)), key=lambda k: pts[k][0])
    found = []
    for n, i in enumerate(by_x):
        xi = pts[i][0]
        for j in by_x[n + 1:]:
            if pts[j][0] - xi >= clear_m:
                break
            a, b = (i, j) if i < j else (j, i)
            d = math.hypot(pts[a][0] - pts[b][0], pts[a][1] - pts[b][1])
            if d < clear_m:
                found.append((a, b, d))
    found.sort()
    return {(ids[a], ids[b]): d for a, b, d in found}
