#!/usr/bin/env python3
"""A merging controller as a plain ROS 2 node, for udssc's ``ros2`` controller plugin.

Every car in a zone publishes its zone context (``std_msgs/String``, JSON ``udssc.zone_context/1``)
on ``/udssc/controller/context`` each tick and waits a few milliseconds for the answer
(``udssc.decision/1``) on ``/udssc/controller/decision``; one node answers the whole fleet. The
answer echoes the request's ``car_id`` and ``seq`` (the car drops any other). Needs only rclpy and
std_msgs, not udssc: copy this file and change :func:`decide`.

The law here is car following toward the merging zone's speed v_srz, taking turns by the
coordinator's first-come queue: the car ahead in the queue, whichever road it comes from, is
followed as if it drove on this car's lane at the same distance to the merging zone (a "virtual
leader"): at the rear-end gap delta behind one of the same road, at the merging-zone length S plus
a margin behind one of a conflicting road, so it has left the zone when this car enters. A car with
no place in the queue yet, or whose conflicting virtual leader has not left the merging zone, stops
short of it. Everything is IDM (the car's own following model), clamped to [u_min, u_max]. The car
keeps its own monitors and shield whatever this node answers.

    python follow_node.py                      # beside `udssc car` / `udssc sim merge --controller ros2`
    python follow_node.py --ros-args -p headway_s:=0.4 -p context_topic:=/lab/context
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

CONTEXT_SCHEMA = "udssc.zone_context/1"
DECISION_SCHEMA = "udssc.decision/1"
# the car's QoS (pi_runtime/controllers/ros2.py): reliable, volatile, a history for the whole fleet
QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=64, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.VOLATILE)
DEFAULTS = {"a_max_mps2": 0.3, "b_mps2": 0.3, "headway_s": 0.5, "s0_m": 0.05, "lateral_margin_m": 0.05,
            "hold_m": 0.05}


def idm(v: float, v_want: float, gap_m: float | None, dv: float, p: dict[str, float]) -> float:
    """IDM acceleration toward ``v_want`` behind a leader ``gap_m`` ahead (bumper gap; None: free road)."""
    free = 1.0 - (max(v, 0.0) / v_want) ** 4
    if gap_m is None:
        return p["a_max_mps2"] * free
    s_star = p["s0_m"] + max(0.0, v * p["headway_s"] + v * dv / (2.0 * math.sqrt(p["a_max_mps2"] * p["b_mps2"])))
    return p["a_max_mps2"] * (free - (s_star / max(gap_m, 1e-3)) ** 2)


def decide(ctx: dict[str, Any], p: dict[str, float]) -> dict[str, Any]:
    """The decision for one context: ``u_mps2``, ``mode``, ``reason``, ``share`` (queue place)."""
    lim, zone = ctx["limits"], ctx["zone"]
    v, pos = ctx["v_mps"], ctx["p_m"]
    L, S = zone["control_length_m"], zone["length_m"]
    v_want = lim["v_srz_mps"]  # the speed the merging zone is crossed at
    lead = ctx["lead"]  # the car physically ahead (centre distance), as the car found it
    gap = None if lead is None else lead["gap_m"] - lim["car_length_m"]
    u = idm(v, v_want, gap, 0.0 if lead is None else v - lead["info"]["v_mps"], p)
    out: dict[str, Any] = {"mode": "follow", "reason": None}
    if ctx["region"] == "control":
        queue = ctx["queue"]["entries"] if ctx["queue"] else []
        me = next((e for e in queue if e["car_id"] == ctx["car_id"]), None)
        stop_m = L - p["hold_m"] - pos  # to a stop line short of the merging zone
        if me is None:  # no place in the queue yet: do not enter the merging zone
            u = min(u, idm(v, v_want, max(stop_m, 0.0), v, p))
            out.update(mode="wait_queue", reason="no place in the queue yet")
        else:
            out["share"] = {"queue_i": me["i"], "queue_j": me["j"]}
            pred = next((e for e in queue if e["i"] == me["i"] - 1), None)
            infos = {i["car_id"]: i for i in ctx["infos"]}
            info = infos.get(pred["car_id"]) if pred is not None else None
            if info is not None and info["region"] in ("control", "merge"):
                # the virtual leader: its p extrapolated over the age of its information set
                p_pred = info["p_m"] + max(info["v_mps"], 0.0) * max(ctx["now_s"] - info["t_s"], 0.0)
                merging = zone["relations"].get(info["road"], "same_road") == "merging"
                wanted = S + p["lateral_margin_m"] if merging else lim["delta_m"]
                u = min(u, idm(v, v_want, p_pred - pos - wanted + p["s0_m"], v - info["v_mps"], p))
                out.update(mode="platoon", reason=f"virtual leader {info['car_id']}")
                if merging and p_pred < L + S + p["lateral_margin_m"] and stop_m > 0:
                    u = min(u, idm(v, v_want, stop_m, v, p))
                    out.update(mode="hold", reason=f"{info['car_id']} not out of the merging zone")
    out["u_mps2"] = min(max(u, lim["u_min_mps2"]), lim["u_max_mps2"])
    return out


class FollowNode(Node):
    """Answers every car's zone context with :func:`decide`'s decision."""

    def __init__(self) -> None:
        super().__init__("udssc_follow_controller")
        context_topic = self.declare_parameter("context_topic", "/udssc/controller/context").value
        decision_topic = self.declare_parameter("decision_topic", "/udssc/controller/decision").value
        self.law = {k: float(self.declare_parameter(k, v).value) for k, v in DEFAULTS.items()}
        self.pub = self.create_publisher(String, decision_topic, QOS)
        self.create_subscription(String, context_topic, self.on_context, QOS)
        self.answered = 0
        self.get_logger().info(f"answering {context_topic} on {decision_topic}")

    def on_context(self, msg: String) -> None:
        ctx = json.loads(msg.data)
        if ctx.get("schema") != CONTEXT_SCHEMA:
            return
        reply = {"schema": DECISION_SCHEMA, "seq": ctx["seq"], "car_id": ctx["car_id"], **decide(ctx, self.law)}
        self.pub.publish(String(data=json.dumps(reply)))
        self.answered += 1


def main(argv: list[str] | None = None) -> int:
    rclpy.init(args=sys.argv if argv is None else argv)
    node = FollowNode()
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
