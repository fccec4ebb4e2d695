"""Helpers for the security tests: free ports, an ordered inbox, waiting for a matching subscriber,
log lines and link events waited on by condition, a router re-opened on a revocation."""

from __future__ import annotations

import logging
import socket
import threading
from pathlib import Path
from typing import Any

import zenoh

from mainframe.config import RouterConfig, SecurityConfig
from mainframe.pki import files_for
from mainframe.router import client_config, open_router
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


class LogLines(logging.Handler):
    """The records one logger emits (from any thread), waited on by condition."""

    def __init__(self, logger: str) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []
        self._cond = threading.Condition()
        self._logger = logging.getLogger(logger)

    def __enter__(self) -> LogLines:
        self._logger.addHandler(self)
        return self

    def __exit__(self, *exc: object) -> None:
        self._logger.removeHandler(self)

    def emit(self, record: logging.LogRecord) -> None:
        with self._cond:
            self.records.append(record)
            self._cond.notify_all()

    def matching(self, *words: str) -> list[str]:
        with self._cond:
            return [m for m in (r.getMessage() for r in self.records) if all(w in m for w in words)]

    def wait_for(self, *words: str, timeout: float = 10.0) -> str | None:
        """The first message holding every word, once one is logged (None after ``timeout``)."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self.matching(*words)), timeout)
        found = self.matching(*words)
        return found[0] if found else None


class Links:
    """A session's link events (opened, closed) with the certificate name of the other side."""

    def __init__(self, session: Any, *, history: bool = True) -> None:
        self.events: list[tuple[str, str | None]] = []
        self._cond = threading.Condition()
        self._listener = session.info.declare_link_events_listener(self._on_event, history=history)

    def _on_event(self, event: Any) -> None:
        with self._cond:
            kind = "open" if event.kind == zenoh.SampleKind.PUT else "closed"
            self.events.append((kind, event.link.auth_identifier))
            self._cond.notify_all()

    def wait(self, kind: str, name: str | None = None, *, count: int = 1, timeout: float = 10.0) -> bool:
        """Until ``count`` links (of ``name``, if given) have opened or closed."""
        def seen() -> bool:
            return sum(k == kind and (name is None or n == name) for k, n in self.events) >= count

        with self._cond:
            return self._cond.wait_for(seen, timeout)


class ReopeningRouter:
    """A secured router whose owner re-opens it when a name it admits is revoked: what a running
    mainframe does with ``open_router(on_revoked=...)`` (closing drops every link; the revoked
    car's reconnect gets no rights)."""

    def __init__(self, config: RouterConfig, security: SecurityConfig) -> None:
        self._config, self._security = config, security
        self.reopened = threading.Event()
        self.revoked: list[str] = []
        self.session = open_router(config, security, on_revoked=self._reopen)

    def _reopen(self, revoked: list[Any]) -> None:
        self.revoked += [r.name for r in revoked]
        self.session.close()
        self.session = open_router(self._config, self._security, on_revoked=self._reopen)
        self.reopened.set()

    def close(self) -> None:
        self.session.close()
