"""The QoS profiles of the bridge's topics (docs/ros2.md has the table).

Every topic is RELIABLE: a reliable publisher matches both reliable and best-effort subscribers
(rviz2, ``ros2 topic echo``, a node with SensorDataQoS), a best-effort one only the latter.

* ``STREAM`` (poses, speeds, information sets, car markers): reliable, volatile, keep last 10.
  A late subscriber wants the next sample, not old ones; 10 absorbs a burst of one simulation step.
* ``TF``: what tf2 uses for ``/tf``: reliable, volatile, keep last 100.
* ``LATCHED`` (the map, each zone's queue, the fleet status): reliable, transient local, keep last
  1 -- a subscriber that starts later gets the last one at once (ROS 1's latched topics).
  Subscribers must ask for transient local too to get it (rviz2: Durability Policy).
* ``EVENTS`` (safety events): reliable, transient local, keep last 100, so an operator who opens
  rviz2 after a near miss still sees the recent ones.
* ``CLOCK``: ``/clock`` as rclpy's time source subscribes to it (reliable, volatile, keep last 1).
"""

from __future__ import annotations

from typing import Any


def profiles() -> dict[str, Any]:
    """The profiles by name: STREAM, TF, LATCHED, EVENTS, CLOCK (rclpy imported here, not at import)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    def p(depth: int, durability: Any) -> QoSProfile:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                          durability=durability)

    return {
        "STREAM": p(10, DurabilityPolicy.VOLATILE),
        "TF": p(100, DurabilityPolicy.VOLATILE),
        "LATCHED": p(1, DurabilityPolicy.TRANSIENT_LOCAL),
        "EVENTS": p(100, DurabilityPolicy.TRANSIENT_LOCAL),
        "CLOCK": p(1, DurabilityPolicy.VOLATILE),
    }
