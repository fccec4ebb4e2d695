"""Topic, frame and service names of the bridge and the bag (one place; docs/ros2.md lists them).

Frames follow REP 105: ``map`` is the city's map frame (x east, y north, z up: the map's own
coordinates), each car is ``<car id>/base_link`` (x forward, REP 103). Car and zone ids may hold
characters a ROS 2 topic name may not (``-``, a leading digit), so topic names use
:func:`ros_token`; frame ids are plain strings in tf and keep the id as it is.
"""

from __future__ import annotations

FRAME_MAP = "map"
NAMESPACE = "/udssc"

TOPIC_TF = "/tf"
TOPIC_CLOCK = "/clock"
TOPIC_MAP_MARKERS = f"{NAMESPACE}/map/markers"
TOPIC_CAR_MARKERS = f"{NAMESPACE}/cars/markers"
TOPIC_SAFETY = f"{NAMESPACE}/safety/events"
TOPIC_FLEET_STATUS = f"{NAMESPACE}/fleet/status"
FLEET_COMMANDS = ("start", "stop", "estop")


def ros_token(name: str) -> str:
    """A contract id as one ROS 2 name token: ``-`` becomes ``_``, a leading digit gets ``n``."""
    token = "".join(c if c.isascii() and (c.isalnum() or c == "_") else "_" for c in name) or "_"
    return f"n{token}" if token[0].isdigit() else token


def car_frame(car_id: str) -> str:
    return f"{car_id}/base_link"


def topic_pose(car_id: str) -> str:
    return f"{NAMESPACE}/{ros_token(car_id)}/pose"


def topic_speed(car_id: str) -> str:
    return f"{NAMESPACE}/{ros_token(car_id)}/speed"


def topic_info(car_id: str) -> str:
    return f"{NAMESPACE}/{ros_token(car_id)}/info"


def topic_queue(zone_id: str) -> str:
    return f"{NAMESPACE}/zones/{ros_token(zone_id)}/queue"


def service_fleet(cmd: str) -> str:
    """``/udssc/fleet/start|stop|estop`` (std_srvs/Trigger: every car)."""
    if cmd not in FLEET_COMMANDS:
        raise ValueError(f"fleet command must be one of {FLEET_COMMANDS}, got {cmd!r}")
    return f"{NAMESPACE}/fleet/{cmd}"
