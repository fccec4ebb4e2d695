"""Zenoh sessions of the mainframe: the router everything connects to, and tool clients.

All configs come from :func:`protocol.zenoh_v1.make_config` (explicit endpoints, multicast
scouting off); this module only adds the lease/keep-alive of the deployment, the router's
mTLS and access control (``[security]``, README "Security") and, for command-line tools, a
bounded connect time so ``udssc estop`` fails loudly instead of waiting forever for a router
that is not there.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mainframe.acl import acl_config, apply_acl
from mainframe.config import DEV_ENDPOINT, ConfigError, RouterConfig, SecurityConfig
from protocol.zenoh_v1 import TlsFiles, make_config


def tls_files(security: SecurityConfig) -> TlsFiles | None:
    """The router's PEM files, or None with security off; a missing file is a ConfigError naming
    its key (zenoh would only say the TLS listener failed)."""
    if not security.enabled:
        return None
    for k in ("ca", "cert", "key"):
        p = Path(getattr(security, k))
        if not p.is_file():
            raise ConfigError(f"security.{k}: {p} does not exist (make it with `udssc pki`)")
    return TlsFiles(ca=security.ca, cert=security.cert, key=security.key)


def security_from_pki(directory: str | Path, *, cars: Sequence[str], name: str = "mainframe",
                      operators: Sequence[str] = ("operator",), simulators: Sequence[str] = (),
                      acl: bool = True) -> SecurityConfig:
    """A ``[security]`` section using the certificates ``udssc pki`` wrote to ``directory``."""
    from mainframe.pki import files_for

    f = files_for(directory, name)
    return SecurityConfig(ca=f.ca, cert=f.cert, key=f.key, acl=acl, cars=tuple(cars), operators=tuple(operators),
                          simulators=tuple(simulators))


def router_config(config: RouterConfig, security: SecurityConfig | None = None, *,
                  cars: Sequence[str] = ()) -> Any:
    """The zenoh.Config of the mainframe's router; with ``security`` enabled it listens on TLS
    only, requires fleet client certificates and, with ``security.acl``, applies the access
    control of :func:`mainframe.acl.acl_config` for ``cars`` (default ``security.cars``)."""
    security = security or SecurityConfig()
    tls = tls_files(security)
    if tls is not None:
        for ep in config.listen:
            if not ep.startswith("tls/"):
                raise ConfigError(f"router.listen: with [security] every endpoint must be 'tls/<host>:<port>', "
                                  f"got {ep!r}")
    conf = make_config("router", listen=list(config.listen), lease_ms=config.lease_ms, keep_alive=config.keep_alive,
                       tls=tls)
    if tls is not None and security.acl:
        car_ids = list(cars or security.cars)
        if not car_ids:
            raise ConfigError("security.cars: access control admits no car: list the car ids")
        apply_acl(conf, acl_config(car_ids, operator_cns=security.operators, sim_cns=security.simulators))
    return conf


def open_router(config: RouterConfig, security: SecurityConfig | None = None, *, cars: Sequence[str] = ()) -> Any:
    """Open the router session. Raises zenoh.ZError at once, naming the endpoint, if one cannot be
    bound or is not one (a port outside 0..65535); it never waits."""
    import zenoh

    try:
        conf = router_config(config, security, cars=cars)
    except ConfigError:
        raise
    except ValueError as exc:  # make_config's endpoint check: what zenoh would refuse, in our words
        raise zenoh.ZError(str(exc)) from None
    return zenoh.open(conf)


def client_config(connect: list[str] | None = None, *, lease_ms: int | None = None, keep_alive: int | None = None,
                  connect_timeout_ms: int | None = 5000, tls: TlsFiles | None = None) -> Any:
    """A client of the mainframe router; ``connect_timeout_ms=None`` retries forever (Pis);
    ``tls`` (e.g. ``mainframe.pki.files_for(dir, "operator")``) for a secured router."""
    conf = make_config("client", connect=list(connect or [DEV_ENDPOINT]), lease_ms=lease_ms, keep_alive=keep_alive,
                       tls=tls)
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
