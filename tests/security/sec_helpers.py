"""Helpers for the security tests: free ports, an ordered inbox, waiting for a matching subscriber."""

from __future__ import annotations

import socket
import threading
from pathlib import Path
from typing import Any

import zenoh

from mainframe.pki import files_for
from mainframe.router import client_config
from mainframe.router import wait_matching as router_wait_matching
from protocol.zenoh_v1 import TlsFiles


def free_port() -> int:
    """A TCP port nobody listens on right now (bound then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Inbox:
    """Key expressions of the samples one subscriber received, in order; waits on a condition."""

    def __init__(self) -> None:
        self.keys: list[str] = []
        self.payloads: list[bytes] = []
        self._cond = threading.Condition()

    def __call__(self, sample: Any) -> None:
        with self._cond:
            self.keys.append(str(sample.key_expr))
            self.payloads.append(sample.payload.to_bytes())
            self._cond.notify_all()

    def wait_for_key(self, key: str, timeout: float = 5.0, count: int = 1) -> bool:
        """Until ``count`` samples on ``key`` have arrived."""
        with self._cond:
            return self._cond.wait_for(lambda: self.keys.count(key) >= count, timeout)


def wait_matching(publisher: Any, timeout: float = 5.0) -> bool:
    """Until the publisher knows a matching subscriber (what it puts before is dropped at the source)."""
    return router_wait_matching(publisher, timeout)


class Router:
    """A secured router session and how to reach it."""

    def __init__(self, session: Any, port: int, pki: Path) -> None:
        self.session = session
        self.port = port
        self.endpoint = f"tls/localhost:{port}"
        self.pki = pki

    def client_conf(self, name: str | None, *, endpoint: str | None = None, tls: TlsFiles | None = None) -> Any:
        """A tool-style client config (1 s connect limit) with ``name``'s certificate."""
        if tls is None and name is not None:
            tls = files_for(self.pki, name)
        return client_config([endpoint or self.endpoint], connect_timeout_ms=1000, tls=tls)

    def open(self, name: str) -> Any:
        return zenoh.open(self.client_conf(name))
