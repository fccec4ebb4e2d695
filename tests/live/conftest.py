"""Fixtures: a real Zenoh router on a free loopback port (opened as the mainframe opens it) and a
client of it that publishes the contract's messages; a headless Debian Chromium for the page."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # live_helpers, next to this file (tests/ is not a package)
sys.path.insert(0, str(Path(__file__).parent.parent / "mainframe"))  # mf_helpers
from live_helpers import Publisher, chromium
from mf_helpers import free_port, open_client

from mainframe.config import RouterConfig
from mainframe.router import open_router


@pytest.fixture
def router() -> Iterator[tuple[Any, str]]:
    """(router session, endpoint): what ``udssc mainframe`` runs, without the mainframe."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_router(RouterConfig(listen=(endpoint,)))
    yield session, endpoint
    session.close()


@pytest.fixture
def client(router: tuple[Any, str]) -> Iterator[Any]:
    """A client session of the router (what the simulator, a car or a tool opens)."""
    session = open_client(router[1])
    yield session
    session.close()


@pytest.fixture
def pub(client: Any) -> Iterator[Publisher]:
    p = Publisher(client)
    yield p
    p.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Headless Chromium through chromedriver (Debian's packages; nothing is downloaded)."""
    driver = chromium(1600, 1000)
    yield driver
    driver.quit()
