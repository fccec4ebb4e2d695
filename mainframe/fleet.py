"""The fleet view (who is alive, what it runs, how full its battery is) and fleet commands.

:class:`FleetTracker` is pure bookkeeping fed from liveliness tokens and CarTelemetry.
:func:`send_command` is the publishing side of ``udssc estop`` / ``udssc mainframe start|stop``:
the car side (wheels to zero within 100 ms) belongs to the Pi runtime.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

from mainframe.router import wait_matching
from protocol.zenoh_v1 import CarTelemetry, FleetCar, FleetCommand, FleetStatus, encode, key_fleet_cmd


@dataclass
class _CarView:
    alive: bool = False
    fw_version: str = ""
    sw_version: str = ""
    battery_mv: int = 0
    state: str = "unknown"
    last_seen_s: float = 0.0


class FleetTracker:
    """Cars seen through liveliness or telemetry; a car that left stays listed with alive=False."""

    def __init__(self) -> None:
        self._cars: dict[str, _CarView] = {}

    def _car(self, car_id: str) -> _CarView:
        c = self._cars.get(car_id)
        if c is None:
            c = self._cars[car_id] = _CarView()
        return c

    def on_liveliness(self, car_id: str, alive: bool, t_s: float) -> None:
        c = self._car(car_id)
        c.alive = alive
        c.last_seen_s = max(c.last_seen_s, t_s)
        if not alive:
            c.state = "gone"

    def on_telemetry(self, tel: CarTelemetry, t_s: float) -> None:
        c = self._car(tel.car_id)
        c.fw_version, c.sw_version, c.battery_mv, c.state = tel.fw_version, tel.sw_version, tel.battery_mv, tel.state
        c.last_seen_s = max(c.last_seen_s, t_s)

    def alive(self) -> list[str]:
        return sorted(k for k, c in self._cars.items() if c.alive)

    def status(self, t_s: float) -> FleetStatus:
        cars = tuple(
            FleetCar(k, c.alive, c.fw_version, c.sw_version, c.battery_mv, c.state, c.last_seen_s)
            for k, c in sorted(self._cars.items())
        )
        return FleetStatus(t_s, cars)


def make_command(cmd: str, *, scenario: str = "", reason: str = "", seq: int | None = None,
                 t_s: float | None = None) -> FleetCommand:
    """A FleetCommand; ``seq`` defaults to the wall time in ms so separate invocations differ."""
    now = time.time() if t_s is None else t_s
    return FleetCommand(cmd, now, reason, scenario, int(now * 1000) if seq is None else seq)  # type: ignore[arg-type]


def send_command(session: Any, command: FleetCommand, car_id: str | None = None, *, repeat: int = 3,
                 interval_s: float = 0.02, match_timeout_s: float = 0.5) -> str:
    """Publish a fleet command (to one car or all), repeated with the same seq so a lost
    sample on Wi-Fi does not lose an estop; cars act on the first and ignore repeats."""
    import zenoh

    key = key_fleet_cmd(car_id)
    payload = encode(command)
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                    priority=zenoh.Priority.REAL_TIME, express=True)
    try:
        wait_matching(pub, match_timeout_s)  # a client drops samples put before it knows any subscriber
        pause = threading.Event()  # interruptible pacing, never set
        for k in range(max(1, repeat)):
            if k:
                pause.wait(interval_s)
            pub.put(payload)
    finally:
        pub.undeclare()
    return key

