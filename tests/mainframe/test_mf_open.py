"""`udssc mainframe` opens its router or says at once, naming the endpoint, why it cannot (a real
process; a real router holding the port)."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from mainframe.config import RouterConfig
from mainframe.router import open_router
from protocol import zenoh_v1 as z


def _mainframe(tmp_path: Path, endpoint: str) -> subprocess.CompletedProcess[str]:
    cfg = tmp_path / "mainframe.toml"
    cfg.write_text('map = "merge"\n')
    try:
        return subprocess.run([sys.executable, "-m", "udssc.cli", "mainframe", "--config", str(cfg), "--listen",
                               endpoint], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(f"udssc mainframe --listen {endpoint} kept running: {exc.stderr!r}") from None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("endpoint", "why"), [("tcp/127.0.0.1:99999", "invalid port 99999: outside 0..65535"),
                                               ("tcp/192.0.2.1:7447", "Cannot assign requested address")])
def test_that_a_router_that_cannot_listen_exits_1_naming_the_endpoint_and_why(tmp_path: Path, endpoint: str,
                                                                             why: str) -> None:
    r = _mainframe(tmp_path, endpoint)
    assert r.returncode == 1, r.stderr
    assert f"cannot open the router on {endpoint}" in r.stderr and why in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and " at /" not in r.stderr  # no Rust source paths either


@pytest.mark.timeout(120)
def test_that_a_port_in_use_is_refused_at_once(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(z.make_config("router", listen=[endpoint])):
        r = _mainframe(tmp_path, endpoint)
    assert r.returncode == 1 and "Address already in use" in r.stderr and endpoint in r.stderr, r.stderr


def test_that_open_router_raises_a_zenoh_error_for_an_endpoint_that_cannot_be_one() -> None:
    with pytest.raises(zenoh.ZError, match=r"tcp/127\.0\.0\.1:70000.*invalid port 70000: outside 0\.\.65535"):
        open_router(RouterConfig(listen=("tcp/127.0.0.1:70000",)))
