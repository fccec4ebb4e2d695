"""Helpers for the mainframe tests: free ports, client sessions, and event-based collectors."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from mainframe.router import client_config
from protocol.citymap import load_map
from protocol.zenoh_v1 import DecodeStats, Pose


def free_port() -> int:
    """A TCP port nobody listens on right now (bound then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_client(endpoint: str, **kw: Any) -> Any:
    return zenoh.open(client_config([endpoint], **kw))


class Collector:
    """Collects decoded samples of one payload type from a subscriber; waits on a condition."""

    def __init__(self, cls: type | None = None) -> None:
        self.cls = cls
        self.items: list[Any] = []
        self.keys: list[str] = []
        self.stats = DecodeStats()
        self._cond = threading.Condition()

    def __call__(self, sample: Any) -> None:
        data = sample.payload.to_bytes()
        item = self.stats.decode(self.cls, data) if self.cls else data
        if item is None:
            return
        with self._cond:
            self.items.append(item)
            self.keys.append(str(sample.key_expr))
            self._cond.notify_all()

    def wait_for(self, pred: Callable[[list[Any]], bool], timeout: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: pred(self.items), timeout)

    def snapshot(self) -> list[Any]:
        with self._cond:
            return list(self.items)


def wait_matching(publisher: Any, timeout: float = 5.0) -> bool:
    """Block until the publisher has a matching subscriber (so the first sample is not lost)."""
    ev = threading.Event()

    def on_status(status: Any) -> None:
        if status.matching:
            ev.set()

    listener = publisher.declare_matching_listener(on_status)
    try:
        return publisher.matching_status.matching or ev.wait(timeout)
    finally:
        listener.undeclare()


def wait_router_sees_subscriber(router_session: Any, key: str, timeout: float = 5.0) -> bool:
    """Block until the router knows a (remote) subscriber for ``key``, so what it publishes there arrives."""
    pub = router_session.declare_publisher(key)
    try:
        return wait_matching(pub, timeout)
    finally:
        pub.undeclare()


CITY = load_map("merge")
ZONE = CITY.merging_zones[0]


def zone_pose(car: str, road: str, p: float, t: float) -> Pose:
    entry = ZONE.entry_for(road)
    assert entry is not None
    pt = CITY.road(road).point_at(entry.merge_start_m - ZONE.control_length_m + p)
    return Pose(car, t, pt.x_m, pt.y_m, math.atan2(math.sin(pt.heading_rad), math.cos(pt.heading_rad)))


def share_info(session: Any, mainframe: Any, car_id: str, road: str, timeout_s: float = 5.0) -> bool:
    """Publish an information set of ``car_id`` on ``road`` (a car that shares takes part in the
    coordination: only such a car gets queue identities) and wait until the mainframe has it."""
    from protocol.zenoh_v1 import InfoSet, encode, key_info

    info = InfoSet(car_id, 0.0, road, 0, CITY.merging_zones[0].id, "approach", -1.0, 0.0, 0, 0, 0.0, 0.0, 0.0, True)
    pause = threading.Event()  # never set: paces the retries
    coordinator = mainframe.core.coordinator
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        session.put(key_info(car_id), encode(info))
        if coordinator.road_of(car_id) == road:
            return True
        pause.wait(0.05)
    return coordinator.road_of(car_id) == road
