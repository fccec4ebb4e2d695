"""Helpers of the ROS 2 tests: free ports, and a plain rclpy node that records what it receives."""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Callable
from typing import Any

import rclpy

SIM_CARS = ("m1", "m2", "s1", "s2")


def stop_process(proc: subprocess.Popen) -> None:
    """SIGTERM, then SIGKILL if it has not ended within 15 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        threading.Event().wait(0.1)  # polling a port that is not open yet: nothing to wait on
    return False


class RosProbe:
    """A plain rclpy node (own context, spun in a thread) that records what it receives."""

    def __init__(self, name: str = "probe") -> None:
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received: dict[str, list[Any]] = {}
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        with contextlib.suppress(Exception):  # ExternalShutdownException at close
            self.executor.spin()

    def subscribe(self, topic: str, msg_type: type, qos: Any) -> None:
        def on_msg(msg: Any) -> None:
            with self._cond:
                self.received.setdefault(topic, []).append((time.time_ns(), msg))
                self._cond.notify_all()

        self.node.create_subscription(msg_type, topic, on_msg, qos)

    def wait_for(self, pred: Callable[[dict[str, list[Any]]], bool], timeout: float = 30.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: pred(self.received), timeout)

    def topics(self) -> dict[str, list[str]]:
        return dict(self.node.get_topic_names_and_types())

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.shutdown()
        self._thread.join(timeout=5.0)


def call_trigger(client: Any, request: Any, attempts: int = 3, timeout_s: float = 15.0) -> Any:
    """A service call's response, asking again when none comes: a response the server sends before the
    client's reply reader has been matched is lost (a discovery race of DDS services that
    ``wait_for_service`` does not cover). For idempotent calls (start, stop, estop) only."""
    for _ in range(attempts):
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _f, done=done: done.set())
        if done.wait(timeout_s):
            return future.result()
    raise AssertionError(f"no response to {attempts} calls of {timeout_s} s each")
