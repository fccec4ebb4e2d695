"""ZenohIO against a real router on loopback: on the wall clock the samples are taken at the tick, on
the tick's thread (issue 13.8: no Python on Zenoh's receive threads); in lockstep they still arrive
by callback, without a tick (the SimClock wakes run_sim)."""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import zenoh
from test_pi_lap import free_port

from pi_runtime.config import config_from_dict
from pi_runtime.service import Service, ZenohIO
from protocol import zenoh_v1 as z

CAR = "io1"


class RecordingService(Service):
    """A Service that notes the thread each input handler ran on."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.threads: list[tuple[str, int]] = []

    def on_pose(self, payload: Any) -> None:
        self.threads.append(("pose", threading.get_ident()))
        super().on_pose(payload)

    def on_info(self, payload: Any, key: str | None = None) -> None:
        self.threads.append(("info", threading.get_ident()))
        super().on_info(payload, key)

    def on_fleet(self, payload: Any) -> None:
        self.threads.append(("fleet", threading.get_ident()))
        super().on_fleet(payload)

    def on_sim_clock(self, payload: Any) -> None:
        self.threads.append(("clock", threading.get_ident()))
        super().on_sim_clock(payload)


@contextmanager
def car_io(clock: str) -> Iterator[tuple[Any, RecordingService, ZenohIO]]:
    """A router (the test's session, to publish with) and the car's client session with its ZenohIO."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = config_from_dict({"id": CAR, "map": {"road": "main"}, "service": {"clock": clock}})
    with zenoh.open(z.make_config("router", listen=[endpoint])) as router, \
            zenoh.open(z.make_config("client", connect=[endpoint])) as session:
        svc = RecordingService(cfg, None)
        io = ZenohIO(cfg, session)
        io.attach(svc)
        try:
            yield router, svc, io
        finally:
            io.close()


def _info(car: str, t: float) -> bytes:
    return z.encode(z.InfoSet(car, t, "secondary", 0, "merge1", "approach", -1.0, 0.2, 0, 0, 0.0, 0.0, 0.0))


def _until(cond: Any, what: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_that_on_the_wall_clock_every_sample_is_handled_at_the_tick_on_its_thread() -> None:
    with car_io("wall") as (router, svc, _io):
        def publish() -> None:
            router.put(z.key_pose(CAR), z.encode(z.Pose(CAR, 1.0, 0.0, 0.0, 0.0)))
            router.put(z.key_info("other"), _info("other", 1.0))
            router.put(z.key_fleet_cmd(CAR), z.encode(z.FleetCommand("stop", 1.0, "test")))

        def arrived() -> bool:  # (until the car's subscriptions have reached the router)
            publish()
            time.sleep(0.05)
            svc.tick(1.0)
            return {k for k, _ in svc.threads} >= {"pose", "info", "fleet"}

        _until(arrived, "the subscriptions")
        svc.threads.clear()
        publish()
        time.sleep(0.3)  # delivered to the car's session by now: nothing has handled them yet
        assert svc.threads == []
        svc.tick(1.02)
        assert sorted(k for k, _ in svc.threads) == ["fleet", "info", "pose"]
        assert {t for _, t in svc.threads} == {threading.get_ident()}
        assert svc.controller.counters["fleet_stop"] >= 2
        assert "other" in svc._raw_infos  # kept undecoded for the controller's interest


def test_that_information_sets_received_before_an_interest_change_are_kept() -> None:
    """An information set that arrived before its car left the interest waits for it (as a callback
    would have kept it): the subscription is emptied before it is undeclared."""
    with car_io("wall") as (router, svc, io):
        io.set_info_interest(frozenset({"a"}))
        pub = router.declare_publisher(z.key_info("a"))
        _until(lambda: pub.matching_status.matching, "the router to have the new subscription")
        # (a first sample right after a new subscription may still be routed the old way, under load:
        # measured once in CI; the ring keeps the newest two, so the warm-up sample is pushed out)
        pub.put(_info("a", 0.98))
        time.sleep(0.2)
        pub.put(_info("a", 1.0))
        pub.put(_info("a", 1.02))
        time.sleep(0.3)  # delivered to the car's session
        assert "a" not in svc._raw_infos  # not polled yet
        io.set_info_interest(frozenset({"b"}))
        assert [z.decode(z.InfoSet, p).t_s for p, _ in svc._raw_infos["a"]] == [1.0, 1.02]


def test_that_in_lockstep_samples_arrive_by_callback_without_a_tick() -> None:
    with car_io("sim") as (router, svc, _io):
        def arrived() -> bool:  # no tick: run_sim only waits on this queue
            router.put(z.KEY_SIM_CLOCK_CARS, z.encode(z.SimClock(1, 0.02, 0.02)))
            try:
                return svc.sim_clocks.get(timeout=0.1).step == 1
            except queue.Empty:
                return False

        _until(arrived, "the SimClock")
        assert {k for k, _ in svc.threads} == {"clock"}
        assert threading.get_ident() not in {t for _, t in svc.threads}  # a Zenoh thread's callback
