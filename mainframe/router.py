"""Zenoh sessions of the mainframe: the router everything connects to, and tool clients.

All configs come from :func:`protocol.zenoh_v1.make_config` (explicit endpoints, multicast
scouting off); this module only adds the lease/keep-alive of the deployment and, for
command-line tools, a bounded connect time so ``udssc estop`` fails loudly instead of
waiting forever for a router that is not there.
"""

from __future__ import annotations

from typing import Any

from mainframe.config import DEV_ENDPOINT, RouterConfig
from protocol.zenoh_v1 import make_config


def router_config(config: RouterConfig) -> Any:
    """The zenoh.Config of the mainframe's router."""
    return make_config("router", listen=list(config.listen), lease_ms=config.lease_ms, keep_alive=config.keep_alive)


def open_router(config: RouterConfig) -> Any:
    """Open the router session (raises zenoh.ZError if an endpoint cannot be bound)."""
    import zenoh

    return zenoh.open(router_config(config))


def client_config(connect: list[str] | None = None, *, lease_ms: int | None = None, keep_alive: int | None = None,
                  connect_timeout_ms: int | None = 5000) -> Any:
    """A client of the mainframe router; ``connect_timeout_ms=None`` retries forever (Pis)."""
    conf = make_config("client", connect=list(connect or [DEV_ENDPOINT]), lease_ms=lease_ms, keep_alive=keep_alive)
    if connect_timeout_ms is not None:
        conf.insert_json5("connect/timeout_ms", str(int(connect_timeout_ms)))
        conf.insert_json5("connect/exit_on_failure", "true")
    return conf


def open_client(connect: list[str] | None = None, **kwargs: Any) -> Any:
    """Open a client session to the router (tools: estop, record, replay)."""
    import zenoh

    return zenoh.open(client_config(connect, **kwargs))


def wait_matching(publisher: Any, timeout_s: float) -> bool:
    """Wait until a publisher has a matching subscriber: a client drops what it puts before it
    has learned the router's subscriptions, so tools wait briefly before their first sample."""
    import threading

    ev = threading.Event()
    listener = publisher.declare_matching_listener(lambda status: status.matching and ev.set())
    try:
        return bool(publisher.matching_status.matching) or ev.wait(timeout_s)
    finally:
        listener.undeclare()
