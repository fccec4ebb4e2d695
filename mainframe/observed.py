"""What motion capture measures of the cars, relayed to the cars around each one.

A car's safety shield (:mod:`pi_runtime.shield`) must not rest on what other cars say about
themselves: a car that lies, or shares nothing (a human driver), is still seen by motion capture.
:class:`Observer` keeps each car's newest valid pose and its speed (over the poses of the last
``SPEED_WINDOW_S``), and gives every car an :class:`~protocol.zenoh_v1.Observed` of the cars
within ``radius_m`` of it, nearest first. It measures and relays; it decides nothing for a car.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Collection, Iterable

from protocol.zenoh_v1 import Observed, ObservedCar

SPEED_WINDOW_S = 0.04  # speed over the poses this far apart (4 samples at 100 Hz: mocap noise / 40 ms)
KEEP_S = 0.2  # poses kept per car for the speed


class Observer:
    def __init__(self, radius_m: float, max_cars: int) -> None:
        self.radius_m = radius_m
        self.max_cars = max_cars
        self._poses: dict[str, deque[tuple[float, float, float, float]]] = {}  # (t, x, y, yaw) per car

    def update(self, car_id: str, t_s: float, x_m: float, y_m: float, yaw_rad: float) -> None:
        """A valid pose of a car (in capture order)."""
        q = self._poses.get(car_id)
        if q is None:
            q = self._poses[car_id] = deque()
        if q and t_s <= q[-1][0]:
            return  # a repeat or an older capture: the newest stays
        q.append((t_s, x_m, y_m, yaw_rad))
        while len(q) > 2 and t_s - q[1][0] >= KEEP_S:
            q.popleft()

    def forget(self, car_id: str) -> None:
        self._poses.pop(car_id, None)

    def state(self, car_id: str) -> ObservedCar | None:
        """The car's newest measured pose and speed (None: never seen)."""
        q = self._poses.get(car_id)
        if not q:
            return None
        t, x, y, yaw = q[-1]
        v = 0.0
        for t0, x0, y0, _ in q:  # the oldest pose at least SPEED_WINDOW_S before the newest
            if t - t0 < SPEED_WINDOW_S:
                break
            v = math.hypot(x - x0, y - y0) / (t - t0)
        if v == 0.0 and len(q) > 1 and t > q[0][0]:  # not yet a window of poses: the whole of them
            t0, x0, y0, _ = q[0]
            v = math.hypot(x - x0, y - y0) / (t - t0)
        return ObservedCar(car_id, t, x, y, yaw, min(v, 10.0))

    def around(self, now_s: float, car_ids: Iterable[str], untrusted: Collection[str] = ()) -> list[Observed]:
        """For each of ``car_ids`` (the cars with a fresh pose), the others of them within the radius."""
        states = {c: s for c in sorted(car_ids) if (s := self.state(c)) is not None}
        r2 = self.radius_m * self.radius_m
        flagged = tuple(sorted(untrusted))
        out = []
        for cid, me in states.items():
            near = []
            for oid, o in states.items():
                if oid != cid:
                    d2 = (o.x_m - me.x_m) ** 2 + (o.y_m - me.y_m) ** 2
                    if d2 <= r2:
                        near.append((d2, oid, o))
            near.sort()
            out.append(Observed(cid, max(now_s, 0.0), tuple(o for _, _, o in near[:self.max_cars]), flagged))
        return out
