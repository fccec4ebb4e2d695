"""Safety monitor: pairwise centre distances → collision and near-miss events, once per episode.

An episode of a pair starts when it comes closer than ``near_miss_m`` and ends when it is
farther than ``near_miss_m + clear_margin_m`` (the margin keeps noise at the threshold from
producing a stream of events). Inside one episode a pair reports at most one near miss and
one collision. Pure: poses and time come in as arguments.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np

from mainframe.config import SafetyConfig
from protocol.zenoh_v1 import SafetyEvent

log = logging.getLogger(__name__)


class SafetyMonitor:
    def __init__(self, config: SafetyConfig) -> None:
        self.config = config
        self._episodes: dict[tuple[str, str], set[str]] = {}  # pair → kinds already reported
        self.events: list[SafetyEvent] = []

    def step(self, t_s: float, positions: Mapping[str, tuple[float, float]]) -> list[SafetyEvent]:
        """Check every pair of the given (valid, fresh) positions; returns the new events."""
        ids = sorted(positions)
        out: list[SafetyEvent] = []
        if len(ids) >= 2:
            xy = np.array([positions[c] for c in ids], dtype=float)
            d = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
            clear = self.config.near_miss_m + self.config.clear_margin_m
            ia, ib = np.nonzero(np.triu(d < clear, k=1))
            close = {(ids[a], ids[b]): float(d[a, b]) for a, b in zip(ia.tolist(), ib.tolist(), strict=True)}
        else:
            close = {}
        # an episode ends when both cars are visible and clear; a car out of sight keeps it open
        for pair in list(self._episodes):
            if pair not in close and pair[0] in positions and pair[1] in positions:
                del self._episodes[pair]
        for pair, dist in close.items():
            reported = self._episodes.get(pair)
            if reported is None:
                if dist >= self.config.near_miss_m:
                    continue  # in the hysteresis band without an episode: nothing new
                reported = self._episodes[pair] = set()
            kinds = []
            if dist < self.config.near_miss_m and "near_miss" not in reported:
                kinds.append("near_miss")
            if dist < self.config.collision_m and "collision" not in reported:
                kinds.append("collision")
            for kind in kinds:
                reported.add(kind)
                ev = SafetyEvent(kind, t_s, pair[0], pair[1], dist)  # type: ignore[arg-type]
                log.warning("safety: %s between %s and %s at %.3f m (t=%.3f s)", kind, pair[0], pair[1], dist, t_s)
                out.append(ev)
        self.events.extend(out)
        return out
