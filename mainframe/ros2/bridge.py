"""``udssc ros2 bridge``: the Zenoh contract as ROS 2 topics, fleet commands as ROS 2 services.

A ROS 2 node beside the mainframe. It subscribes (a client of the mainframe's router, or any
open Zenoh session) to the poses, information sets, telemetry, queues, fleet status, safety
events and the simulator's clock, and publishes them with ROS conventions
(:mod:`mainframe.ros2.messages` says which message for what, :mod:`mainframe.ros2.qos` which QoS,
:mod:`mainframe.ros2.names` the names). Its ``std_srvs/Trigger`` services ``/udssc/fleet/start``,
``stop`` and ``estop`` publish a FleetCommand to every car through the bridge's own Zenoh session,
as ``udssc estop`` does: under mTLS that session holds an operator certificate, so the router's
access control decides what the bridge may put, as for any operator tool.

Threads: Zenoh callbacks (``zenoh_v1.ordered``: arrival order, on the session's receive thread)
only enqueue the raw sample; one worker decodes, keeps the city state and publishes; an rclpy
executor thread serves the services. A burst (one simulation step of 35 poses) drains in one go
and its transforms leave in one ``/tf`` message.

Time: stamps are the contract's times. The contract carries the simulator's clock
(``udssc/v1/sim/clock/mainframe``); with ``clock="auto"`` (default) the bridge publishes it on
``/clock`` as soon as it arrives and sets its own ``use_sim_time``, so nodes started with
``use_sim_time:=true`` run on simulated time, in which the stamps are. ``clock="wall"`` ignores
the simulator's clock, ``clock="sim"`` sets ``use_sim_time`` from the start.

rclpy is imported when a bridge is made, never at import of this module.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Sequence
from typing import Any

from mainframe import scene
from mainframe.ros2 import messages as rm
from mainframe.ros2 import names
from protocol import zenoh_v1 as z
from protocol.citymap import CityMap

log = logging.getLogger(__name__)

CLOCK_MODES = ("auto", "sim", "wall")
# the contract keys the bridge takes (never udssc/v1/**: the simulator's mocap batches and the
# cars' lockstep traffic are no business of a ROS user, and would cross the network for nothing)
SUBSCRIBED_KEYS = (z.KEY_ALL_POSES, z.KEY_ALL_INFO, z.KEY_ALL_TELEMETRY, z.KEY_ALL_QUEUES, z.KEY_SAFETY_EVENTS,
                   z.KEY_FLEET_STATUS, z.KEY_SIM_CLOCK_MAINFRAME)
_STOP = object()


class RosUnavailable(ImportError):
    """rclpy or a message package of the ``ros2`` extra cannot be imported."""


def import_ros() -> dict[str, Any]:
    """rclpy and the message classes the bridge uses; RosUnavailable naming what is missing.
    ``tf2_msgs`` is optional (None: /tf is not published; ``python -m mainframe.ros2.msgs_build``)."""
    try:
        import rclpy
        from geometry_msgs.msg import PoseStamped, TransformStamped, TwistStamped
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import String
        from std_srvs.srv import Trigger
        from visualization_msgs.msg import MarkerArray
    except ImportError as exc:
        raise RosUnavailable(f"the ROS 2 bridge needs the ros2 extra (pip install 'udssc[ros2]'): {exc}") from exc
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        TFMessage = None
    return {"rclpy": rclpy, "PoseStamped": PoseStamped, "TransformStamped": TransformStamped,
            "TwistStamped": TwistStamped, "Clock": Clock, "String": String, "Trigger": Trigger,
            "MarkerArray": MarkerArray, "TFMessage": TFMessage}


_ELEMENT_CLASSES: dict[tuple[type, str], type] = {}


def _element_class(cls: type, field: str) -> type:
    """The message class of the items of a sequence field (``sequence<pkg/Type>``)."""
    key = (cls, field)
    elem = _ELEMENT_CLASSES.get(key)
    if elem is None:
        spec = cls.get_fields_and_field_types()[field]  # type: ignore[attr-defined]
        inner = spec[spec.index("<") + 1:].rstrip(">").split(",")[0]
        pkg, name = inner.split("/")
        elem = _ELEMENT_CLASSES[key] = getattr(importlib.import_module(f"{pkg}.msg"), name)
    return elem


def fill(msg: Any, fields: dict[str, Any]) -> Any:
    """Set an rclpy message's fields from a :mod:`mainframe.ros2.messages` dict (nested dicts fill
    nested messages, lists of dicts become lists of messages); returns ``msg``."""
    for k, v in fields.items():
        if isinstance(v, dict):
            fill(getattr(msg, k), v)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            elem = _element_class(type(msg), k)
            setattr(msg, k, [fill(elem(), item) for item in v])
        else:
            setattr(msg, k, v)
    return msg


def _stamp(stamp: Any, t_s: float) -> None:
    t = rm.time_msg(t_s)
    stamp.sec, stamp.nanosec = t["sec"], t["nanosec"]


def _set_pose(p: Any, x: float, y: float, q: dict[str, float]) -> None:
    """position/translation and orientation/rotation of a Pose or Transform (hot path: no dicts)."""
    a, b = (p.position, p.orientation) if hasattr(p, "position") else (p.translation, p.rotation)
    a.x, a.y, a.z = x, y, 0.0
    b.x, b.y, b.z, b.w = q["x"], q["y"], q["z"], q["w"]


class Ros2Bridge:
    """The bridge on an open Zenoh ``session`` (closed by the caller). ``start()``/``stop()``;
    ``stats`` counts what was received and published; ``node`` is the rclpy node."""

    def __init__(self, session: Any, city: CityMap, *, node_name: str = "udssc_bridge", clock: str = "auto",
                 cars_hz: float = 10.0, ros_args: Sequence[str] = ()) -> None:
        if clock not in CLOCK_MODES:
            raise ValueError(f"clock must be one of {CLOCK_MODES}, got {clock!r}")
        if not cars_hz > 0:
            raise ValueError(f"cars_hz must be > 0, got {cars_hz}")
        self.ros = import_ros()
        self.session, self.city, self.clock_mode = session, city, clock
        self._cars_period_s = 1.0 / cars_hz
        self._node_name, self._ros_args = node_name, list(ros_args)
        self.state = scene.CityState(city)
        self.decode_stats = z.DecodeStats()
        self.stats: Counter[str] = Counter()
        self.sim_time = clock == "sim"
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._ids = rm.MarkerIds()
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._last_cars_s = 0.0
        self._published = threading.Condition()
        self.context: Any = None
        self.node: Any = None
        self.executor: Any = None

    # ------------------------------------------------------------------ life cycle

    def start(self) -> Ros2Bridge:
        rclpy = self.ros["rclpy"]
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.parameter import Parameter

        from mainframe.ros2.qos import profiles

        self.qos = profiles()
        self.context = rclpy.Context()
        rclpy.init(args=["udssc-ros2-bridge", "--ros-args", *self._ros_args] if self._ros_args else None,
                   context=self.context)
        overrides = [Parameter("use_sim_time", Parameter.Type.BOOL, True)] if self.sim_time else []
        self.node = rclpy.create_node(self._node_name, context=self.context, parameter_overrides=overrides)
        self._pub(names.TOPIC_MAP_MARKERS, "MarkerArray", "LATCHED").publish(
            fill(self.ros["MarkerArray"](), rm.map_markers(self.city)))
        self.stats["map_markers"] += 1
        if self.ros["TFMessage"] is None:
            log.warning("tf2_msgs is not installed: no /tf (python -m mainframe.ros2.msgs_build builds it)")
        for cmd in names.FLEET_COMMANDS:
            self.node.create_service(self.ros["Trigger"], names.service_fleet(cmd),
                                     lambda req, resp, cmd=cmd: self._on_command(cmd, resp))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._threads = [threading.Thread(target=self._spin, name="ros2-bridge-executor", daemon=True),
                         threading.Thread(target=self._work, name="ros2-bridge-worker", daemon=True)]
        for t in self._threads:
            t.start()
        for key in SUBSCRIBED_KEYS:
            self._subs.append(self.session.declare_subscriber(key, z.ordered(self._on_sample)))
        return self

    def stop(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):  # the session may be closed already
                s.undeclare()
        self._subs.clear()
        self._q.put(_STOP)
        if self.executor is not None:
            self.executor.shutdown(timeout_sec=1.0)
        for t in self._threads:
            t.join(timeout=5.0)
        if self.node is not None:
            self.node.destroy_node()
        if self.context is not None and self.context.ok():
            self.context.shutdown()

    def __enter__(self) -> Ros2Bridge:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception as exc:  # ExternalShutdownException at stop
            log.debug("executor ended: %s", exc)

    # ------------------------------------------------------------------ Zenoh side

    def _on_sample(self, sample: Any) -> None:
        self._q.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    # ------------------------------------------------------------------ ROS side

    def _pub(self, topic: str, msg_type: str, qos: str) -> Any:
        pub = self._pubs.get(topic)
        if pub is None:
            pub = self._pubs[topic] = self.node.create_publisher(self.ros[msg_type], topic, self.qos[qos])
        return pub

    def _work(self) -> None:
        while True:
            item = self._q.get()
            batch = [item]
            while True:  # drain what has arrived: one /tf message per burst
                try:
                    batch.append(self._q.get_nowait())
                except queue.Empty:
                    break
            transforms: list[Any] = []
            for it in batch:
                if it is _STOP:
                    return
                try:
                    self._handle(*it, transforms)
                except Exception:  # a publishing error must not end the bridge
                    self.stats["errors"] += 1
                    log.exception("bridge: handling %s failed", it[0])
            if transforms and self.ros["TFMessage"] is not None:
                self._pub(names.TOPIC_TF, "TFMessage", "TF").publish(self.ros["TFMessage"](transforms=transforms))
                self.stats["tf"] += 1
            now = time.monotonic()
            if now - self._last_cars_s >= self._cars_period_s:
                self._last_cars_s = now
                self._publish_car_markers()
            with self._published:
                self._published.notify_all()

    def _handle(self, key: str, data: bytes, t_ns: int, transforms: list[Any]) -> None:
        self.stats["received"] += 1
        if key == z.KEY_SIM_CLOCK_MAINFRAME:
            self._on_sim_clock(data)
            return
        msg = scene.decode_sample(key, data, self.decode_stats)
        if msg is None:
            return
        self.state.apply(msg, t_ns, key)
        if isinstance(msg, z.Pose):
            if not msg.valid:
                self.stats["pose_flagged"] += 1
                return
            q = rm.yaw_quaternion(msg.yaw_rad)
            ps = self.ros["PoseStamped"]()
            _stamp(ps.header.stamp, msg.t_capture_s)
            ps.header.frame_id = names.FRAME_MAP
            _set_pose(ps.pose, msg.x_m, msg.y_m, q)
            self._pub(names.topic_pose(msg.car_id), "PoseStamped", "STREAM").publish(ps)
            self.stats["pose"] += 1
            if self.ros["TFMessage"] is not None:
                ts = self.ros["TransformStamped"]()
                ts.header = ps.header
                ts.child_frame_id = names.car_frame(msg.car_id)
                _set_pose(ts.transform, msg.x_m, msg.y_m, q)
                transforms.append(ts)
        elif isinstance(msg, z.InfoSet):
            self._pub(names.topic_speed(msg.car_id), "TwistStamped", "STREAM").publish(
                fill(self.ros["TwistStamped"](), rm.twist_stamped(msg)))
            self._publish_json(names.topic_info(msg.car_id), data, "STREAM")
            self.stats["info"] += 1
        elif isinstance(msg, z.QueueSnapshot):
            self._publish_json(names.topic_queue(msg.zone_id), data, "LATCHED")
            self.stats["queue"] += 1
        elif isinstance(msg, z.SafetyEvent):
            self._publish_json(names.TOPIC_SAFETY, data, "EVENTS")
            self.stats["safety"] += 1
            self._last_cars_s = 0.0  # draw it now
        elif isinstance(msg, z.FleetStatus):
            self._publish_json(names.TOPIC_FLEET_STATUS, data, "LATCHED")
            self.stats["fleet_status"] += 1

    def _publish_json(self, topic: str, data: bytes, qos: str) -> None:
        self._pub(topic, "String", qos).publish(self.ros["String"](data=rm.json_string(data)["data"]))

    def _publish_car_markers(self) -> None:
        if not self.state.cars and not self.state.queues:
            return
        times = [c.pose.t_capture_s for c in self.state.cars.values() if c.pose is not None]
        arr = rm.car_markers(self.state, self._ids, max(times, default=0.0), event_t_s=time.time_ns() / 1e9)
        self._pub(names.TOPIC_CAR_MARKERS, "MarkerArray", "STREAM").publish(fill(self.ros["MarkerArray"](), arr))
        self.stats["car_markers"] += 1

    def _on_sim_clock(self, data: bytes) -> None:
        if self.clock_mode == "wall":
            return
        clk = self.decode_stats.decode(z.SimClock, data)
        if clk is None:
            return
        if not self.sim_time:
            from rclpy.parameter import Parameter

            self.node.set_parameters([Parameter("use_sim_time", Parameter.Type.BOOL, True)])
            self.sim_time = True
            log.info("the simulator's clock is on the contract: publishing /clock, use_sim_time = true")
        self._pub(names.TOPIC_CLOCK, "Clock", "CLOCK").publish(fill(self.ros["Clock"](), rm.clock(clk)))
        self.stats["clock"] += 1

    def _on_command(self, cmd: str, response: Any) -> Any:
        from mainframe.fleet import make_command, send_command

        try:
            key = send_command(self.session, make_command(cmd, reason="ros2 bridge service"), None)
        except Exception as exc:  # zenoh.ZError: the session is gone
            response.success, response.message = False, f"{cmd} not sent: {exc}"
            self.stats["command_errors"] += 1
            return response
        response.success, response.message = True, f"{cmd} sent on {key}"
        self.stats[f"command_{cmd}"] += 1
        log.info("fleet command %s sent on %s (ROS 2 service)", cmd, key)
        return response

    def wait_published(self, pred: Any, timeout: float = 10.0) -> bool:
        """Block until ``pred(stats)`` holds after a batch was handled (tests, benchmarks)."""
        with self._published:
            return self._published.wait_for(lambda: pred(self.stats), timeout)
