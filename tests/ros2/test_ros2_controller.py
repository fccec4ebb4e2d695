"""The ``ros2`` controller with the real rclpy: a car's zone context out on a ROS 2 topic, the node's
decision back within the tick, driven by the car; a node that never answers, one that is not there
and one that answers a tick late end as the sandbox's fallback, counted, and never as a crash, a hang
or a stale decision driven. Then the seed's ten-car merge in the fast engine with the example node
(``examples/ros2_controller/follow_node.py``) as its own process."""

from __future__ import annotations

import copy
import dataclasses
import importlib.util
import json
import subprocess
import sys
import threading
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from types import MappingProxyType, ModuleType
from typing import Any

import pytest
from ros2_helpers import RosProbe, stop_process
from std_msgs.msg import String

from pi_runtime.controllers import installed
from pi_runtime.controllers import ros2 as r2
from pi_runtime.controllers.api import Pass, Share, ZoneContext
from pi_runtime.controllers.baseline import BaselineController
from pi_runtime.merging import Bounds, IdmParams, MergeController, MergeParams
from pi_runtime.path import Path as RoutePath
from protocol import zenoh_v1 as z
from protocol.citymap import ZonePos, load_map
from sim_harness.engines import run_scenario
from sim_harness.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
NODE = ROOT / "examples" / "ros2_controller" / "follow_node.py"
CMAP = load_map("merge")
BOUNDS = Bounds(-0.3, 0.3, 0.05, 0.4)
WAIT_S = 60.0  # the longest any condition is waited for (discovery and a node's start on a busy machine)
# a reply timeout for tests that need the answer: long, so that a busy machine does not fail them
PATIENT_S = 1.0
ENTRY_POINT = "ros2 = pi_runtime.controllers.ros2:Ros2Controller"  # what pyproject.toml registers


def topics() -> tuple[str, str]:
    """A topic pair of this test alone (other tests and people may use ROS 2 on this machine)."""
    tag = uuid.uuid4().hex[:10]
    return f"/udssc_test_{tag}/context", f"/udssc_test_{tag}/decision"


def params(ctx_topic: str, dec_topic: str, **kw: Any) -> r2.Ros2Params:
    return r2.Ros2Params(context_topic=ctx_topic, decision_topic=dec_topic, **{"connect_timeout_s": WAIT_S, **kw})


def merge_params(budget_s: float = PATIENT_S) -> MergeParams:
    return MergeParams(v_srz_mps=0.3, v_cruise_mps=0.2, delta_m=0.3, bounds=BOUNDS, idm=IdmParams(), controller="ros2",
                       decide_budget_s=budget_s)


def place(road: str, p_m: float) -> ZonePos:
    """Where a car ``p_m`` from its road's control-zone entry is."""
    route = CMAP.road_route(road)
    pos = RoutePath(CMAP, route).zone_at(route.normalize(CMAP.zone_passes(route)[0].control_start_m + p_m))
    assert pos is not None
    return pos


def info(car: str, road: str, region: str, p_m: float, v_mps: float, t_s: float = 10.0) -> z.InfoSet:
    route = CMAP.road_route(road)
    zp = CMAP.zone_passes(route)[0]
    return z.InfoSet(car, t_s, road, 0, zp.zone.id, region, p_m, v_mps, 0, 0, 0.0, 0.0, 0.0,  # type: ignore[arg-type]
                     route=route.id, d_m=route.normalize(zp.control_start_m + p_m))


def queue(*cars: tuple[str, int, str]) -> z.QueueSnapshot:
    return z.QueueSnapshot("merge1", 10.0, 1, tuple(z.QueueEntry(c, k + 1, j, road, 9.0)
                                                    for k, (c, j, road) in enumerate(cars)))


def zone_ctx(counters: dict[str, int], *, now_s: float = 10.02, budget_s: float = PATIENT_S) -> ZoneContext:
    """Car b in the main road's control zone, second in the queue behind s1 of the other road, which
    is in the merging zone (its information set 0.02 s old)."""
    pos = place("main", 0.3)
    others = {"s1": info("s1", "secondary", "merge", 1.2, 0.25, t_s=now_s - 0.02)}
    return ZoneContext("b", "main", 0, now_s, now_s - 0.02, pos, 0.2, 0.3, 0.2, Pass(9.0, 0.2, 0.0),
                       queue(("s1", 1, "secondary"), ("b", 2, "main")), MappingProxyType(others), None, Share(),
                       "follow", merge_params(budget_s), counters)


def load_example() -> ModuleType:
    """The example node's module (its decision law, to compute what the node must answer)."""
    spec = importlib.util.spec_from_file_location("follow_node", NODE)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


EXAMPLE = load_example()


@pytest.fixture(autouse=True)
def _close_links() -> Iterator[None]:
    yield
    r2.shutdown()  # each test's topics have their own link: close it with the test


@pytest.fixture(scope="module")
def follow_node(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    """The example node as its own process, on topics of its own; yields (context, decision) topic."""
    ctx_topic, dec_topic = topics()
    log = (tmp_path_factory.mktemp("node") / "node.log").open("w")
    proc = subprocess.Popen([sys.executable, str(NODE), "--ros-args", "-p", f"context_topic:={ctx_topic}",
                             "-p", f"decision_topic:={dec_topic}"], stdout=log, stderr=subprocess.STDOUT)
    try:
        yield ctx_topic, dec_topic
    finally:
        stop_process(proc)
        log.close()


class Responder:
    """A scripted node in this process (the probe's node): ``answer(context)`` gives the replies it
    publishes, in order, for each context it reads (None: it has no decision publisher at all); it
    records the contexts."""

    def __init__(self, probe: RosProbe, ctx_topic: str, dec_topic: str,
                 answer: Callable[[dict[str, Any]], list[dict[str, Any]]] | None) -> None:
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=r2.QOS_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        self.answer = answer
        self.contexts: list[dict[str, Any]] = []
        self._cond = threading.Condition()
        self.pub = probe.node.create_publisher(String, dec_topic, qos) if answer is not None else None
        probe.node.create_subscription(String, ctx_topic, self._on, qos)

    def _on(self, msg: String) -> None:
        ctx = json.loads(msg.data)
        with self._cond:
            self.contexts.append(ctx)
            self._cond.notify_all()
        if self.pub is not None and self.answer is not None:
            for out in self.answer(ctx):
                self.pub.publish(String(data=json.dumps(out)))

    def wait_for(self, pred: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
        """The first context read that satisfies ``pred`` (waiting for it)."""
        with self._cond:
            ok = self._cond.wait_for(lambda: any(pred(c) for c in self.contexts), WAIT_S)
            assert ok, f"no such context among the {len(self.contexts)} read"
            return next(c for c in self.contexts if pred(c))


def reply(ctx: dict[str, Any], u: float, **kw: Any) -> dict[str, Any]:
    return {"schema": r2.DECISION_SCHEMA, "seq": ctx["seq"], "car_id": ctx["car_id"], "u_mps2": u, **kw}


def answered(controller: r2.Ros2Controller, counters: dict[str, int], attempts: int = 20) -> None:
    """Ask until the node has answered once: DDS has matched both sides, and the node's reader has
    matched the car's writer too (the car sees only its own side's matches)."""
    for _ in range(attempts):
        try:
            controller.decide(zone_ctx(counters), r2.Ros2Memo())
            return
        except r2.NoDecision:
            continue
    raise AssertionError(f"the node never answered in {attempts} requests: {counters}")


# ------------------------------------------------------------------ the messages


def test_that_the_context_carries_the_zone_the_queue_and_the_other_cars_as_the_contract_has_them() -> None:
    ctx = zone_ctx({})
    msg = json.loads(r2.encode_context(r2.context_message(ctx, 7, reply_within_s=0.015, replan=True)))
    assert msg["schema"] == r2.CONTEXT_SCHEMA and msg["seq"] == 7 and msg["car_id"] == "b" and msg["replan"]
    assert msg["zone"] == {"id": "merge1", "control_length_m": 1.0, "length_m": 0.4,
                           "pass_length_m": pytest.approx(0.4), "relations": {"secondary": "merging"}}
    assert (msg["region"], msg["p_m"], msg["v_mps"], msg["reply_within_s"]) == ("control", ctx.pos.p_m, 0.2, 0.015)
    assert [e["car_id"] for e in msg["queue"]["entries"]] == ["s1", "b"]
    (s1,) = msg["infos"]
    assert s1 == {k: v for k, v in json.loads(z.encode(ctx.infos["s1"])).items() if k != "schema"}
    assert msg["limits"]["u_min_mps2"] == -0.3 and msg["limits"]["v_srz_mps"] == 0.3
    assert msg["share"] == dataclasses.asdict(Share())


@pytest.mark.parametrize(("bad", "why"), [
    ({"seq": 1, "car_id": "b"}, "no u_mps2"),
    ({"seq": 1, "car_id": "b", "u": 0.1}, "unknown fields ['u']"),
    ({"seq": 1, "car_id": "b", "u_mps2": "fast"}, "must be a number"),
    ({"seq": 1, "car_id": "b", "u_mps2": 0.1, "share": {"t_m": 3.0}}, "unknown field 't_m'"),
    ({"seq": 1, "car_id": "b", "u_mps2": 0.1, "share": {"queue_i": 1.5}}, "share.queue_i must be int"),
    ({"seq": 1, "car_id": "b", "u_mps2": 0.1, "schema": "udssc.decision/9"}, "schema"),
])
def test_that_a_reply_that_is_no_decision_is_refused_naming_what_is_wrong(bad: dict, why: str) -> None:
    with pytest.raises(r2.NoDecision, match=why.replace("[", r"\[").replace("]", r"\]")):
        r2.decision_from_reply(bad, Share())


def test_that_a_reply_changes_only_the_share_fields_it_names() -> None:
    d = r2.decision_from_reply({"seq": 1, "car_id": "b", "u_mps2": 0.1, "p_m": 0.5, "v_mps": 0.2,
                                "share": {"t_m_s": 12.5}, "mode": "mine"}, Share(queue_i=3, queue_j=1))
    assert (d.u_mps2, d.p_m, d.v_mps, d.mode, d.reason) == (0.1, 0.5, 0.2, "mine", None)
    assert d.share == Share(queue_i=3, queue_j=1, t_m_s=12.5)


def test_that_without_the_ros2_extra_the_controller_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "rclpy", None)  # what a car's install (udssc[car]) is: no rclpy
    with pytest.raises(r2.Ros2Unavailable, match=r"pip install 'udssc\[ros2\]'"):
        r2.Ros2Controller(params(*topics()))


# ------------------------------------------------------------------ with a ROS 2 node


def test_that_the_car_drives_the_example_nodes_decision(follow_node: tuple[str, str], probe: RosProbe) -> None:
    ctx_topic, dec_topic = follow_node
    seen = Responder(probe, ctx_topic, dec_topic, None)  # a second reader: what the car sent
    controller = r2.Ros2Controller(params(ctx_topic, dec_topic, reply_timeout_s=PATIENT_S))
    assert controller.link.connected()
    answered(controller, {})

    # the node's answer, for exactly this context, is what decide returns
    counters: dict[str, int] = {}
    d = controller.decide(zone_ctx(counters, now_s=30.02), r2.Ros2Memo())
    sent = seen.wait_for(lambda c: c["now_s"] == 30.02)
    want = EXAMPLE.decide(sent, EXAMPLE.DEFAULTS)
    assert d.u_mps2 == want["u_mps2"] and 0 < abs(d.u_mps2) < BOUNDS.u_max_mps2  # the node's number, not a bound
    assert (d.mode, d.reason) == ("hold", "s1 not out of the merging zone") == (want["mode"], want["reason"])
    assert d.share == Share(queue_i=2, queue_j=2)
    assert counters == {"ros2_requests": 1}

    # and through the car's own sandbox: the car drives it, no fallback
    mc = MergeController("b", CMAP, "main", 0, merge_params(), controller=controller)
    pos = place("main", 0.3)
    q = queue(("s1", 1, "secondary"), ("b", 2, "main"))
    others = {"s1": info("s1", "secondary", "merge", 1.2, 0.25, t_s=40.0)}
    out = mc.step(40.02, pos, 0.2, pos.p_m, 0.2, q, others, ref_t_s=40.0)
    sent = seen.wait_for(lambda c: c["now_s"] == 40.02)
    want = EXAMPLE.decide(sent, EXAMPLE.DEFAULTS)
    assert not mc.in_fallback and out.u_mps2 == want["u_mps2"] and mc.state.mode == want["mode"] == "hold"
    assert sent["replan"] and sent["lead"]["info"]["car_id"] == "s1"  # a pass's first tick; s1 ahead in the zone
    st = mc.state.counters
    assert st["ros2_requests"] == 1 and "plugin_errors" not in st and "fallbacks" not in st
    assert (mc.state.queue_i, mc.state.queue_j) == (2, 2)


def _fallback_u(pos: ZonePos, q: z.QueueSnapshot) -> float:
    """What the built-in fallback (baseline) drives on the same tick."""
    mc = MergeController("b", CMAP, "main", 0, dataclasses.replace(merge_params(), controller="baseline"),
                         controller=BaselineController())
    return mc.step(10.02, pos, 0.2, pos.p_m, 0.2, q, {}, ref_t_s=10.0).u_mps2


def test_that_a_node_that_never_answers_ends_as_the_fallback_counted(probe: RosProbe) -> None:
    ctx_topic, dec_topic = topics()
    talks = {"yes": True}  # it answers until both sides are matched, then never again
    node = Responder(probe, ctx_topic, dec_topic, lambda ctx: [reply(ctx, 0.0)] if talks["yes"] else [])
    answered(r2.Ros2Controller(params(ctx_topic, dec_topic, reply_timeout_s=PATIENT_S)), {})
    talks["yes"] = False
    controller = r2.Ros2Controller(params(ctx_topic, dec_topic, reply_timeout_s=0.05))
    assert controller.link.connected()
    mc = MergeController("b", CMAP, "main", 0, merge_params(0.020), controller=controller)
    pos = place("main", 0.3)
    q = queue(("b", 1, "main"))
    out = mc.step(50.02, pos, 0.2, pos.p_m, 0.2, q, {}, ref_t_s=50.0)
    for k in range(1, 4):  # the rest of the pass: the fallback drives, the node is not asked again
        mc.step(50.02 + 0.02 * k, pos, 0.2, pos.p_m, 0.2, q, {}, ref_t_s=50.0 + 0.02 * k)
    st = mc.state.counters
    assert mc.in_fallback and mc.state.mode == "fallback"
    assert st["plugin_errors"] == 1 and st["fallbacks"] == 1 and st["ros2_timeouts"] == 1 and st["ros2_requests"] == 1
    assert "no decision on" in mc.state.reason and "within 20 ms" in mc.state.reason  # capped at decide_budget_s
    assert out.u_mps2 == _fallback_u(pos, q)
    node.wait_for(lambda c: c["now_s"] == 50.02)  # it was asked


def test_that_no_node_at_all_ends_as_the_fallback_at_once() -> None:
    ctx_topic, dec_topic = topics()
    controller = r2.Ros2Controller(params(ctx_topic, dec_topic, connect_timeout_s=0.0))
    assert not controller.link.connected()
    mc = MergeController("b", CMAP, "main", 0, merge_params(), controller=controller)
    pos = place("main", 0.3)
    q = queue(("b", 1, "main"))
    out = mc.step(10.02, pos, 0.2, pos.p_m, 0.2, q, {}, ref_t_s=10.0)
    st = mc.state.counters
    assert mc.in_fallback and st["plugin_errors"] == 1 and st["fallbacks"] == 1 and st["ros2_absent"] == 1
    assert "ros2_requests" not in st  # nothing was published: nobody to read it
    assert "no ROS 2 node subscribes" in mc.state.reason and out.u_mps2 == _fallback_u(pos, q)


def test_that_a_stale_reply_is_never_used(probe: RosProbe) -> None:
    ctx_topic, dec_topic = topics()
    late_for = {"n": -1}  # -1: answer (until both sides are matched); then two requests get only the
    #                       reply to the tick before them

    def answer(ctx: dict[str, Any]) -> list[dict[str, Any]]:
        if late_for["n"] < 0:
            return [reply(ctx, 0.0, mode="warm-up")]
        stale = reply(ctx, 0.25, mode="stale")
        stale["seq"] = ctx["seq"] - 1
        if late_for["n"] > 0:
            late_for["n"] -= 1
            return [stale]
        # then: the previous tick's reply, another car's, and this one's, in that order
        return [stale, reply(ctx, 0.2, mode="other car") | {"car_id": "b2"}, reply(ctx, -0.1, mode="fresh")]

    Responder(probe, ctx_topic, dec_topic, answer)
    hasty = r2.Ros2Controller(params(ctx_topic, dec_topic, reply_timeout_s=0.1))
    patient = r2.Ros2Controller(params(ctx_topic, dec_topic, reply_timeout_s=PATIENT_S))
    assert patient.link is hasty.link  # one link per process and topic pair
    answered(patient, {})
    patient.link.take_stale("b")  # (a warm-up reply that came after its timeout: read before the answered one)
    late_for["n"] = 2

    counters: dict[str, int] = {}
    for _ in range(2):  # answered a tick late: a timeout, never the late reply
        with pytest.raises(r2.NoDecision, match="no decision on"):
            hasty.decide(zone_ctx(counters, budget_s=0.1), r2.Ros2Memo())
    d = patient.decide(zone_ctx(counters), r2.Ros2Memo())
    assert (d.u_mps2, d.mode) == (-0.1, "fresh")
    # the node's writer delivers in order: by the fresh reply, the car has read all three stale ones
    # (the two late ones and the one just before it); the other car's is not this car's business
    assert counters["ros2_stale"] == 3 and counters["ros2_timeouts"] == 2 and counters["ros2_requests"] == 3


# ------------------------------------------------------------------ the ten-car merge


@pytest.fixture
def ros2_registered(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The controller registered as ``ros2``: udssc's own entry point once pyproject.toml has it, else
    a distribution of this test's (dist-info with that one entry point) on sys.path."""
    if "ros2" in installed():
        return
    info_dir = tmp_path / "ep" / "udssc_ros2_test-0.1.dist-info"
    info_dir.mkdir(parents=True)
    (info_dir / "METADATA").write_text("Metadata-Version: 2.1\nName: udssc-ros2-test\nVersion: 0.1\n")
    (info_dir / "entry_points.txt").write_text(f"[udssc.controllers]\n{ENTRY_POINT}\n")
    monkeypatch.syspath_prepend(str(tmp_path / "ep"))


@pytest.mark.slow
def test_that_ten_cars_merge_without_collisions_on_the_example_nodes_decisions(
        ros2_registered: None, follow_node: tuple[str, str], tmp_path: Path) -> None:
    ctx_topic, dec_topic = follow_node
    sc = load_scenario("merge")
    car = copy.deepcopy(sc.car)
    # a patient car: on this busy machine a late answer would only make its pass fall back (counted)
    car.setdefault("controllers", {})["ros2"] = {"context_topic": ctx_topic, "decision_topic": dec_topic,
                                                "reply_timeout_s": PATIENT_S, "connect_timeout_s": WAIT_S}
    car.setdefault("merging", {})["decide_budget_s"] = PATIENT_S
    sc = dataclasses.replace(sc, car=car)
    assert sc.main.cars + sc.secondary.cars == 10
    rep = run_scenario(sc, controller="ros2", engine="fast", out_dir=tmp_path, record=False)
    assert rep["controller"] == "ros2" and rep["all_merged"]
    assert rep["collisions"] == 0 and rep["lateral_conflicts"] == 0
    link, made = r2.link_for(r2.Ros2Params(context_topic=ctx_topic, decision_topic=dec_topic))
    assert not made  # the cars' link
    assert link.stats["answered"] > 0  # the node decided (10 cars x ~6 s in the zones x 50 Hz, less fallbacks)
    drove = [v for v in rep["vehicles"] if v["fallbacks"] == 0]
    assert drove, "every pass fell back: the node never drove a car"
