"""Fixtures: a fleet PKI made by ``mainframe.pki`` and a secured router (mTLS + access control)
on a free loopback port, opened the way the mainframe opens it (``mainframe.router``)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # sec_helpers, next to this file (tests/ is not a package)
from sec_helpers import Router, free_port

from mainframe.config import RouterConfig
from mainframe.pki import init_ca, issue
from mainframe.router import open_router, security_from_pki

CARS = ("m1", "s1")


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fleet CA and the certificates of the mainframe, an operator, the simulator and two cars."""
    d = tmp_path_factory.mktemp("pki")
    init_ca(d)
    issue(d, ["mainframe", "operator", "sim", *CARS])
    return d


@pytest.fixture(scope="module")
def rogue(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another CA with a certificate named like a real car: what a stranger on the Wi-Fi can make."""
    d = tmp_path_factory.mktemp("rogue")
    init_ca(d)
    issue(d, ["m1"])
    return d


@pytest.fixture
def open_secure_router(pki: Path) -> Iterator[Callable[..., Router]]:
    routers: list[Any] = []

    def start(*, simulators: tuple[str, ...] = ()) -> Router:
        port = free_port()
        security = security_from_pki(pki, cars=CARS, simulators=simulators)
        session = open_router(RouterConfig(listen=(f"tls/localhost:{port}",)), security)
        routers.append(session)
        return Router(session, port, pki)

    yield start
    for s in routers:
        s.close()


@pytest.fixture
def router(open_secure_router: Callable[..., Router]) -> Router:
    return open_secure_router()


@pytest.fixture
def sessions() -> Iterator[list[Any]]:
    """Sessions appended here are closed at teardown, before the router."""
    opened: list[Any] = []
    yield opened
    for s in reversed(opened):
        s.close()
