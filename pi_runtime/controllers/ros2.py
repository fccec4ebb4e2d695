"""``ros2``: the decisions of a ROS 2 node the researcher writes, as a controller plugin.

Each tick in a zone the car publishes its :class:`~pi_runtime.controllers.api.ZoneContext` as JSON
on ``context_topic`` and waits, at most ``reply_timeout_s`` of wall-clock time (and never longer
than the car's ``[merging] decide_budget_s``), for the node's answer on ``decision_topic``. The
answer is used only if it names this car and echoes this tick's ``seq``: a reply to an earlier tick
(a late one) is dropped and counted, never driven. No answer in time, no node at all, or an answer
that is no decision makes ``decide`` raise; the sandbox (:mod:`pi_runtime.sandbox`) turns that into
a fault: the built-in ``baseline`` drives the rest of the pass, and the fault is counted
(``plugin_errors``, ``fallbacks``). The car's loop is never blocked longer than the timeout.

Both topics are ``std_msgs/String`` holding JSON, as the bridge's information sets are (no standard
message fits a zone context, the JSON needs no message package of ours on the node's side, and the
ROS user reads it with ``json.loads``): ``udssc.zone_context/1`` from the car (:func:`context_message`)
and ``udssc.decision/1`` from the node (:func:`decision_from_reply`); docs/ros2.md lists the fields.
They are shared by every car: one subscription and one publisher serve the whole fleet on the node's
side, and every endpoint exists from the car's start on, so DDS discovery is over before the first
zone (per-car topics could only be made once ``decide`` names the car, and their first requests
would be lost to discovery).

rclpy is imported when the controller is made (one ROS 2 context, node and executor thread per
process and topic pair, shared by the cars of a fast simulation), never at import of this module:
the car's install (``udssc[car]``) has no ROS. Unlike a pure plugin this one reads a clock (the
wall clock of its timeout) and talks to another process, so a simulation with it is repeatable
only as far as the node answers in time.
"""

from __future__ import annotations

import atexit
import dataclasses
import logging
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, replace
from typing import Any, Literal

import orjson

from mainframe.ros2 import names
from pi_runtime.controllers.api import Decision, Share, ZoneContext, ZoneController

log = logging.getLogger("udssc.plugin.ros2")

CONTEXT_SCHEMA = "udssc.zone_context/1"
DECISION_SCHEMA = "udssc.decision/1"
CONTEXT_TOPIC = f"{names.NAMESPACE}/controller/context"
DECISION_TOPIC = f"{names.NAMESPACE}/controller/decision"
# a keep-last history deep enough for every car of the fleet (35) asking in the same tick: a
# std_msgs/String topic has a single DDS instance, so a shallower history would drop requests
QOS_DEPTH = 64
_DECISION_KEYS = frozenset({"schema", "seq", "car_id", "u_mps2", "p_m", "v_mps", "share", "mode", "reason"})
_SHARE_TYPES: dict[str, type] = {"queue_i": int, "queue_j": int, "t_m_s": float, "t_f_s": float, "feasible": bool}


class Ros2Unavailable(ImportError):
    """rclpy or std_msgs (the ``ros2`` extra) cannot be imported."""


class NoDecision(RuntimeError):
    """No usable answer from the node this tick: none subscribed, none in time, or not a decision."""


@dataclass(frozen=True)
class Ros2Params:
    """``[controllers.ros2]``: where the node listens and answers, and how long the car waits."""

    context_topic: str = CONTEXT_TOPIC  # std_msgs/String, JSON udssc.zone_context/1, car -> node
    decision_topic: str = DECISION_TOPIC  # std_msgs/String, JSON udssc.decision/1, node -> car
    node_name: str = "udssc_controller"  # the car side's ROS 2 node (one per process)
    # wall-clock wait for the answer; at most [merging] decide_budget_s (the tick): the rest of the
    # tick is the car's own work, so keep this below it
    reply_timeout_s: float = 0.015
    # at the car's start, wall-clock wait for the node to be matched on both topics; after it the
    # car starts anyway (its passes fall back until the node is there)
    connect_timeout_s: float = 5.0
    # the other cars' information sets sent: "zone" only those about this car's zone (what a merging
    # decision needs; the request stays small when the fleet is large), "all" every one the car has
    infos: Literal["zone", "all"] = "zone"

    def __post_init__(self) -> None:
        for name in ("context_topic", "decision_topic"):
            topic = getattr(self, name)
            if not (topic.startswith("/") and len(topic) > 1):
                raise ValueError(f"{name} must be an absolute ROS 2 topic name, got {topic!r}")
        if self.context_topic == self.decision_topic:
            raise ValueError("context_topic and decision_topic must differ")
        if not self.node_name:
            raise ValueError("node_name must not be empty")
        if not (math.isfinite(self.reply_timeout_s) and 0.0 < self.reply_timeout_s <= 1.0):
            raise ValueError(f"reply_timeout_s must be in (0, 1] s, got {self.reply_timeout_s}")
        if not (math.isfinite(self.connect_timeout_s) and 0.0 <= self.connect_timeout_s <= 60.0):
            raise ValueError(f"connect_timeout_s must be in [0, 60] s, got {self.connect_timeout_s}")


@dataclass
class Ros2Memo:
    replan: bool = True  # the next context says "replan": a new pass, or the car overrode the last decision


# --------------------------------------------------------------------------- the messages (pure)


def _jsonable(value: Any) -> Any:
    """What orjson does not write itself: dataclasses it does not recognise (compiled ones), number types."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}
    if isinstance(value, int | float):
        return float(value)
    raise TypeError(f"{type(value).__name__} is not JSON")


def context_message(ctx: ZoneContext, seq: int, *, reply_within_s: float, all_infos: bool = False,
                    replan: bool = False) -> dict[str, Any]:
    """The ``udssc.zone_context/1`` request of one tick (a dict; JSON with :func:`encode_context`).
    Information sets, the queue, the lead's and the share are the contract's fields unchanged."""
    zone, pos, prm = ctx.pos.zone, ctx.pos, ctx.params
    b = prm.bounds
    infos = list(ctx.infos.values()) if all_infos else [i for i in ctx.infos.values() if i.zone_id == zone.id]
    queue = ctx.queue if ctx.queue is not None and ctx.queue.zone_id == zone.id else None
    return {
        "schema": CONTEXT_SCHEMA, "seq": seq, "car_id": ctx.car_id, "road": ctx.road_id, "lane": ctx.lane,
        "now_s": ctx.now_s, "ref_t_s": ctx.ref_t_s, "reply_within_s": reply_within_s, "replan": replan,
        "zone": {"id": zone.id, "control_length_m": zone.control_length_m, "length_m": zone.length_m,
                 "pass_length_m": pos.zone_pass.length_m,
                 "relations": {e.id: ctx.relation(e.id) for e in zone.entries if e.id != ctx.road_id}},
        "region": pos.region, "p_m": pos.p_m, "v_mps": ctx.v_mps, "p_est_m": ctx.p_est_m,
        "v_est_mps": ctx.v_est_mps,
        "entry": {"t0_s": ctx.entry.t0_s, "v0_mps": ctx.entry.v0_mps, "p0_m": ctx.entry.p0_m},
        "lead": None if ctx.lead is None else {"gap_m": ctx.lead[1], "info": ctx.lead[0]},
        "queue": queue, "infos": infos, "share": ctx.share, "mode": ctx.mode,
        "limits": {"u_min_mps2": b.u_min_mps2, "u_max_mps2": b.u_max_mps2, "v_min_mps": b.v_min_mps,
                   "v_max_mps": b.v_max_mps, "v_srz_mps": prm.v_srz_mps, "v_cruise_mps": prm.v_cruise_mps,
                   "delta_m": prm.delta_m, "car_length_m": prm.car_length_m},
        "road_length_m": ctx.road_length_m,
    }


def encode_context(message: dict[str, Any]) -> str:
    """JSON text of a context (orjson: a car encodes one every tick in a zone)."""
    return orjson.dumps(message, default=_jsonable, option=orjson.OPT_SERIALIZE_NUMPY).decode()


def _number(d: dict[str, Any], key: str) -> float:
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise NoDecision(f"decision field {key} must be a number, got {v!r}")
    return float(v)


def decision_from_reply(reply: dict[str, Any], share: Share) -> Decision:
    """The :class:`Decision` of a ``udssc.decision/1`` answer (its seq and car already matched);
    ``share`` is what the car announces now (the answer's ``share`` changes only the fields it names).
    Raises :class:`NoDecision` naming what is wrong; bounds and finiteness are the sandbox's."""
    unknown = sorted(set(reply) - _DECISION_KEYS)
    if unknown:
        raise NoDecision(f"decision has unknown fields {unknown} (known: {sorted(_DECISION_KEYS)})")
    if reply.get("schema", DECISION_SCHEMA) != DECISION_SCHEMA:
        raise NoDecision(f"decision schema must be {DECISION_SCHEMA!r}, got {reply.get('schema')!r}")
    if "u_mps2" not in reply:
        raise NoDecision("decision has no u_mps2")
    u = _number(reply, "u_mps2")
    p = None if reply.get("p_m") is None else _number(reply, "p_m")
    v = None if reply.get("v_mps") is None else _number(reply, "v_mps")
    new_share = None
    sh = reply.get("share")
    if sh is not None:
        if not isinstance(sh, dict):
            raise NoDecision(f"decision share must be an object, got {sh!r}")
        fields: dict[str, Any] = {}
        for k, val in sh.items():
            tp = _SHARE_TYPES.get(k)
            if tp is None:
                raise NoDecision(f"decision share has unknown field {k!r} (known: {sorted(_SHARE_TYPES)})")
            ok = (isinstance(val, bool) if tp is bool else
                  isinstance(val, int) and not isinstance(val, bool) if tp is int else
                  isinstance(val, int | float) and not isinstance(val, bool))
            if not ok:
                raise NoDecision(f"decision share.{k} must be {tp.__name__}, got {val!r}")
            fields[k] = float(val) if tp is float else val
        new_share = replace(share, **fields)
    mode, reason = reply.get("mode", "ros2"), reply.get("reason")
    if not isinstance(mode, str) or not (reason is None or isinstance(reason, str)):
        raise NoDecision(f"decision mode and reason must be strings, got {mode!r}, {reason!r}")
    # (a node's strings go into the car's telemetry and log lines: kept short)
    return Decision(u, p_m=p, v_mps=v, share=new_share, mode=mode[:32],
                    reason=None if reason is None else reason[:120])


# --------------------------------------------------------------------------- the ROS 2 side


@dataclass
class _Pending:
    seq: int
    done: threading.Event = dataclasses.field(default_factory=threading.Event)
    reply: dict[str, Any] | None = None


def _import_ros() -> tuple[Any, Any]:
    try:
        import rclpy
        from std_msgs.msg import String
    except ImportError as exc:
        raise Ros2Unavailable(f"the ros2 controller needs the ROS 2 wheels of the ros2 extra "
                              f"(pip install 'udssc[ros2]'): {exc}") from exc
    return rclpy, String


class Ros2Link:
    """One process's ROS 2 end of a topic pair: a context, a node, the context publisher and the
    decision subscription, an executor thread. The cars of the process ask through it; a reply is
    handed to the car whose request (car id, seq) is pending, anything else is counted stale."""

    def __init__(self, context_topic: str, decision_topic: str, node_name: str) -> None:
        rclpy, String = _import_ros()
        from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions

        self._String = String
        self.topics = (context_topic, decision_topic)
        self._lock = threading.Lock()
        # DDS matches of the context publisher ("readers": the nodes reading contexts) and of the
        # decision subscription ("writers": the nodes answering), from the matched events
        self._matched = {"readers": 0, "writers": 0}
        self._matched_cond = threading.Condition()
        self._pending: dict[str, _Pending] = {}
        self._stale: dict[str, int] = {}  # per car this process asked for: replies not for its pending request
        # what went through this link (diagnostics, measurements): requests, answered, timeouts, stale
        self.stats: Counter[str] = Counter()
        self.context = rclpy.Context()
        # no signal handlers: the car (or the simulator) handles its own SIGINT/SIGTERM
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        try:
            self.node = rclpy.create_node(node_name, context=self.context)
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=QOS_DEPTH,
                             reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
            self.pub = self.node.create_publisher(
                String, context_topic, qos,
                event_callbacks=PublisherEventCallbacks(matched=lambda info: self._on_matched("readers", info)))
            self.sub = self.node.create_subscription(
                String, decision_topic, self._on_decision, qos,
                event_callbacks=SubscriptionEventCallbacks(matched=lambda info: self._on_matched("writers", info)))
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except Exception:
            self.context.shutdown()
            raise
        self._thread = threading.Thread(target=self._spin, name="ros2-controller-executor", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception as exc:  # ExternalShutdownException at close; anything else ends the replies
            if self.context.ok():
                log.warning("ros2 controller: the ROS 2 executor ended (%s: %s); no decisions are received any "
                            "more, the cars drive their passes with the built-in fallback", type(exc).__name__, exc)
            else:
                log.debug("executor ended: %s", exc)

    def _on_matched(self, side: str, info: Any) -> None:
        with self._matched_cond:
            self._matched[side] = int(info.current_count)
            self._matched_cond.notify_all()

    def connected(self) -> bool:
        """A node reads the contexts and one publishes decisions (as DDS discovery has matched them)."""
        m = self._matched
        return m["readers"] > 0 and m["writers"] > 0

    def wait_connected(self, timeout_s: float) -> bool:
        """Wait (wall clock, at most ``timeout_s``) until :meth:`connected`."""
        with self._matched_cond:
            return self._matched_cond.wait_for(self.connected, timeout_s)

    def ask(self, car_id: str, seq: int, data: str, timeout_s: float) -> dict[str, Any] | None:
        """Publish one request and wait for its reply (None: none in ``timeout_s`` of wall clock)."""
        pending = _Pending(seq)
        with self._lock:
            self._pending[car_id] = pending  # replaces an earlier one: its reply, if it comes, is stale
            self._stale.setdefault(car_id, 0)
        got = False
        try:
            self.pub.publish(self._String(data=data))
            got = pending.done.wait(timeout_s)
        finally:
            with self._lock:
                if self._pending.get(car_id) is pending:
                    del self._pending[car_id]
                self.stats["requests"] += 1
                self.stats["answered" if got else "timeouts"] += 1
        return pending.reply if got else None

    def take_stale(self, car_id: str) -> int:
        """Replies for ``car_id`` dropped since the last call (late, duplicated, of another seq)."""
        with self._lock:
            n = self._stale.get(car_id, 0)
            if n:
                self._stale[car_id] = 0
            return n

    def _on_decision(self, msg: Any) -> None:
        try:
            reply = orjson.loads(msg.data)
        except orjson.JSONDecodeError:
            return  # not JSON: no car's decision (the car that waits for one times out)
        if not isinstance(reply, dict):
            return
        car_id, seq = reply.get("car_id"), reply.get("seq")
        with self._lock:
            pending = self._pending.get(car_id) if isinstance(car_id, str) else None
            if pending is None or seq != pending.seq or isinstance(seq, bool) or pending.done.is_set():
                if isinstance(car_id, str) and car_id in self._stale:  # a car of this process
                    self._stale[car_id] += 1
                    self.stats["stale"] += 1
                return
            pending.reply = reply
            pending.done.set()

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self._thread.join(timeout=5.0)
        self.node.destroy_node()
        if self.context.ok():
            self.context.shutdown()


_LINKS: dict[tuple[str, str, str], Ros2Link] = {}
_LINKS_LOCK = threading.Lock()


def link_for(params: Ros2Params) -> tuple[Ros2Link, bool]:
    """This process's link for the params' topics and node (made on first use); True if just made."""
    key = (params.context_topic, params.decision_topic, params.node_name)
    with _LINKS_LOCK:
        link = _LINKS.get(key)
        if link is not None:
            return link, False
        link = _LINKS[key] = Ros2Link(*key)
        return link, True


def shutdown() -> None:
    """Close every link of this process (at exit; tests between runs)."""
    with _LINKS_LOCK:
        links = list(_LINKS.values())
        _LINKS.clear()
    for link in links:
        try:
            link.close()
        except Exception as exc:  # at exit, a context rclpy already shut down
            log.debug("closing the ROS 2 link: %s", exc)


atexit.register(shutdown)


class Ros2Controller(ZoneController):
    """The decisions of a ROS 2 node: zone context out, decision back within the tick (docs/ros2.md)."""

    Params = Ros2Params
    Memo = Ros2Memo
    promises_bounds = False  # what the node decides is the node's; the sandbox refuses what leaves [u_min, u_max]

    def __init__(self, params: Ros2Params | None = None) -> None:
        super().__init__(params)
        prm: Ros2Params = self.params
        self.link, made = link_for(prm)
        if made and prm.connect_timeout_s > 0 and not self.link.wait_connected(prm.connect_timeout_s):
            log.warning("ros2 controller: no ROS 2 node subscribes %s and publishes %s after %.1f s; the car drives "
                        "its zone passes with the built-in fallback until one does", prm.context_topic,
                        prm.decision_topic, prm.connect_timeout_s)
        # request numbers start at the wall clock in µs and count ticks (50 a second): a restarted car
        # never reuses a number a node may still answer
        self._seq = time.time_ns() // 1000

    def decide(self, ctx: ZoneContext, memo: Ros2Memo) -> Decision:
        prm: Ros2Params = self.params
        counters = ctx.counters
        if not self.link.connected():  # nobody to ask: fail now rather than wait out the timeout
            counters["ros2_absent"] = counters.get("ros2_absent", 0) + 1
            raise NoDecision(f"no ROS 2 node subscribes {prm.context_topic} and publishes {prm.decision_topic}")
        self._seq += 1
        seq = self._seq
        timeout_s = min(prm.reply_timeout_s, ctx.params.decide_budget_s)
        data = encode_context(context_message(ctx, seq, reply_within_s=timeout_s, all_infos=prm.infos == "all",
                                              replan=memo.replan))
        counters["ros2_requests"] = counters.get("ros2_requests", 0) + 1
        try:
            reply = self.link.ask(ctx.car_id, seq, data, timeout_s)
        finally:
            stale = self.link.take_stale(ctx.car_id)  # dropped during this wait or since the last one
            if stale:
                counters["ros2_stale"] = counters.get("ros2_stale", 0) + stale
        if reply is None:
            counters["ros2_timeouts"] = counters.get("ros2_timeouts", 0) + 1
            raise NoDecision(f"no decision on {prm.decision_topic} within {1e3 * timeout_s:.0f} ms (seq {seq})")
        memo.replan = False
        return decision_from_reply(reply, ctx.share)

    def interrupt(self, memo: Ros2Memo) -> None:
        memo.replan = True
