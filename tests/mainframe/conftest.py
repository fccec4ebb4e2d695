"""Fixtures: a free loopback endpoint and an in-process mainframe (a real Zenoh router)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # mf_helpers, next to this file (tests/ is not a package)
from mf_helpers import free_port

from mainframe.app import Mainframe
from mainframe.config import MainframeConfig, RouterConfig


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def start_mainframe(endpoint: str) -> Iterator[Callable[..., Mainframe]]:
    """Start a Mainframe listening on ``endpoint``; every one started is stopped at teardown."""
    started: list[Mainframe] = []

    def start(config: MainframeConfig | None = None, **kw: Any) -> Mainframe:
        config = config or MainframeConfig()
        config = replace(config, router=replace(config.router, listen=(endpoint,)) if config.router.listen
                         == RouterConfig().listen else config.router)
        mf = Mainframe(config, **kw).start()
        started.append(mf)
        return mf

    yield start
    for mf in started:
        mf.stop()
