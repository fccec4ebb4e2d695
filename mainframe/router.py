"""Zenoh sessions of the mainframe: the router everything connects to, and tool clients.

All configs come from :func:`protocol.zenoh_v1.make_config` (explicit endpoints, multicast
scouting off); this module only adds the lease/keep-alive of the deployment, the router's
mTLS and access control (``[security]``, README "Security") and, for command-line tools, a
bounded connect time so ``udssc estop`` fails loudly instead of waiting forever for a router
that is not there.

Revocation (``udssc pki revoke``): the router reads ``revoked.json`` next to ``security.ca``
when it opens and leaves every name in it out of the access control, so a revoked certificate
gets a session with no rights (Zenoh 1.10's TLS link has no revocation list: the handshake
itself still succeeds). A link of a revoked name is logged, naming it. Zenoh builds the access
control once per router, so a name revoked while the router runs keeps its rights until the
router is opened again: :class:`RevocationWatch` notices the new name within
``REVOCATION_POLL_S`` and calls the router owner's ``on_revoked`` (by default it logs that the
mainframe must be restarted); closing and re-opening the router drops every link, and the
revoked car's reconnect has no rights. A link whose certificate expires is closed by the router
(``close_link_on_expiration``), so a short ``--days`` bounds how long a stolen key works.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mainframe.acl import acl_config, apply_acl
from mainframe.config import DEV_ENDPOINT, ConfigError, RouterConfig, SecurityConfig
from protocol.zenoh_v1 import TlsFiles, make_config

if TYPE_CHECKING:
    from mainframe.pki import Revocation

log = logging.getLogger(__name__)

MAINFRAME_NAME = "mainframe"  # the router's own certificate name (pki.MAINFRAME_CN, acl_config's mainframe_cn)
REVOCATION_POLL_S = 0.25  # how often a running router looks at revoked.json (a stat; read only when it changed)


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


def revoked_list(security: SecurityConfig) -> Path:
    """The revocation list the router reads: ``revoked.json`` next to ``security.ca``."""
    from mainframe.pki import revoked_file

    return revoked_file(Path(security.ca).parent)


def load_revocations(security: SecurityConfig) -> dict[str, Revocation]:
    """The names revoked in :func:`revoked_list` (none with security off or no list); a list that is
    unreadable, not ours or of another CA is a ConfigError: the router does not start without it."""
    if not security.enabled:
        return {}
    from mainframe.pki import PkiError, load_revoked

    try:
        return load_revoked(Path(security.ca).parent, ca=security.ca)
    except PkiError as exc:
        raise ConfigError(f"security.ca: {exc}") from None


def _refusal(rev: Revocation) -> str:
    return f"revoked on {rev.revoked_at}" + (f": {rev.reason}" if rev.reason else "")


def admitted_names(security: SecurityConfig, *, cars: Sequence[str] = ()) -> frozenset[str] | None:
    """The certificate names the access control gives rights (revoked ones included), or None
    when every certificate of the fleet CA has them (``security.acl = false``)."""
    if not security.acl:
        return None
    return frozenset([*(cars or security.cars), *security.operators, *security.simulators, MAINFRAME_NAME])


def router_config(config: RouterConfig, security: SecurityConfig | None = None, *,
                  cars: Sequence[str] = (), revoked: Mapping[str, Revocation] | None = None) -> Any:
    """The zenoh.Config of the mainframe's router; with ``security`` enabled it listens on TLS
    only, requires fleet client certificates and, with ``security.acl``, applies the access
    control of :func:`mainframe.acl.acl_config` for ``cars`` (default ``security.cars``) without
    the ``revoked`` names (default: read from :func:`revoked_list`)."""
    security = security or SecurityConfig()
    tls = tls_files(security)
    if tls is not None:
        for ep in config.listen:
            if not ep.startswith("tls/"):
                raise ConfigError(f"router.listen: with [security] every endpoint must be 'tls/<host>:<port>', "
                                  f"got {ep!r}")
    conf = make_config("router", listen=list(config.listen), lease_ms=config.lease_ms, keep_alive=config.keep_alive,
                       tls=tls)
    if tls is None:
        return conf
    # the router closes a link when the client's certificate expires (it cannot reconnect with it)
    conf.insert_json5("transport/link/tls/close_link_on_expiration", "true")
    revoked = load_revocations(security) if revoked is None else revoked
    if MAINFRAME_NAME in revoked:
        raise ConfigError(f"security.cert: the name {MAINFRAME_NAME!r} is {_refusal(revoked[MAINFRAME_NAME])} in "
                          f"{revoked_list(security)}: make a new fleet CA and issue every certificate again")
    if not security.acl:
        if revoked:
            raise ConfigError(f"security.acl: false lets every fleet certificate in, but {sorted(revoked)} are "
                              f"revoked ({revoked_list(security)}): only access control can refuse a name; "
                              "set security.acl = true")
        return conf
    car_ids = list(cars or security.cars)
    if not car_ids:
        raise ConfigError("security.cars: access control admits no car: list the car ids")
    for name in sorted(n for n in admitted_names(security, cars=car_ids) or () if n in revoked):
        log.warning("%s is %s (%s): access control gives its certificate no rights", name, _refusal(revoked[name]),
                    revoked_list(security))
    if all(c in revoked for c in car_ids):
        raise ConfigError(f"security.cars: every car listed ({', '.join(car_ids)}) is revoked in "
                          f"{revoked_list(security)}: access control would admit no car")
    try:
        acl = acl_config(car_ids, operator_cns=security.operators, sim_cns=security.simulators, revoked=revoked)
    except ValueError as exc:
        raise ConfigError(f"security: {exc}") from None
    apply_acl(conf, acl)
    return conf


def open_router(config: RouterConfig, security: SecurityConfig | None = None, *, cars: Sequence[str] = (),
                on_revoked: Callable[[list[Revocation]], None] | None = None) -> Any:
    """Open the router session. Raises zenoh.ZError at once, naming the endpoint, if one cannot be
    bound or is not one (a port outside 0..65535); it never waits.

    With security, a :class:`RevocationWatch` runs while the session is open: it logs every link
    of a revoked name and calls ``on_revoked`` with the names revoked after the router opened
    (default: log that the mainframe must be restarted to refuse them)."""
    import zenoh

    security = security or SecurityConfig()
    try:
        tls_files(security)  # a missing certificate is named before the revocation list next to it is read
        revoked = load_revocations(security)
        conf = router_config(config, security, cars=cars, revoked=revoked)
    except ConfigError:
        raise
    except ValueError as exc:  # make_config's endpoint check: what zenoh would refuse, in our words
        raise zenoh.ZError(str(exc)) from None
    session = zenoh.open(conf)
    if security.enabled:
        RevocationWatch(session, security, refused=revoked, admitted=admitted_names(security, cars=cars),
                        on_revoked=on_revoked).start()
    return session


class RevocationWatch:
    """A running router's view of ``revoked.json``: names every revoked certificate that opens a
    link, and hands the names revoked since the router opened to ``on_revoked`` once each.

    ``refused`` are the names the router's access control was built without; ``admitted`` the
    names it gives rights (None: every fleet certificate). The file is polled every ``period_s``
    (a stat; read only when it changed) until the session closes or :meth:`close`. A list that
    becomes unreadable or foreign is logged and ignored: what the router refuses stays refused."""

    def __init__(self, session: Any, security: SecurityConfig, *, refused: Mapping[str, Revocation],
                 admitted: Collection[str] | None, on_revoked: Callable[[list[Revocation]], None] | None = None,
                 period_s: float = REVOCATION_POLL_S) -> None:
        self._session = session
        self._security = security
        self._path = revoked_list(security)
        self._refused = dict(refused)
        self._admitted = None if admitted is None else frozenset(admitted)
        self._on_revoked = on_revoked or self._log_restart_needed
        self._period = period_s
        self._known: dict[str, Revocation] = dict(refused)  # the list as last read
        self._notified: set[str] = set()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener: Any = None

    def start(self) -> RevocationWatch:
        # history: links already open are reported too
        self._listener = self._session.info.declare_link_events_listener(self._on_link, history=True)
        self._thread = threading.Thread(target=self._run, name="revocation-watch", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._listener is not None:
            with contextlib.suppress(Exception):  # the session may be closed already
                self._listener.undeclare()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)

    def _has_rights(self, name: str) -> bool:
        return name not in self._refused and (self._admitted is None or name in self._admitted)

    def _on_link(self, event: Any) -> None:
        import zenoh

        if event.kind != zenoh.SampleKind.PUT:
            return
        name, where = event.link.auth_identifier, event.link.dst
        if not name:
            return
        rev = self._refused.get(name) or self._known.get(name)
        if rev is not None and not self._has_rights(name):
            log.warning("refused %s: its certificate is %s; its link from %s gets no rights", name, _refusal(rev),
                        where)
        elif rev is not None:
            log.error("%s connected from %s: its certificate is %s, but this router opened before and still gives "
                      "it the rights of its role: restart the mainframe", name, where, _refusal(rev))
        elif not self._has_rights(name):
            log.warning("%s connected from %s with a fleet certificate but is not in security.cars, operators or "
                        "simulators: access control gives it no rights", name, where)

    def _run(self) -> None:
        last: tuple[int, int, int] | None = None
        while not self._stop.wait(self._period):
            if self._session.is_closed():
                return
            try:
                st = os.stat(self._path, follow_symlinks=False)
                sig: tuple[int, int, int] | None = (st.st_ino, st.st_mtime_ns, st.st_size)
            except FileNotFoundError:
                sig = None
            except OSError as exc:
                sig = (-1, -1, exc.errno or 0)
            if sig == last:
                continue
            last = sig
            self._check()

    def _check(self) -> None:
        try:
            current = load_revocations(self._security)
        except ConfigError as exc:
            log.error("%s; the router still refuses %s", exc, sorted(self._refused) or "no name")
            return
        self._known = {**self._refused, **current}
        new = [r for n, r in current.items() if self._has_rights(n) and n not in self._notified]
        if not new:
            return
        self._notified.update(r.name for r in new)
        try:
            self._on_revoked(new)
        except Exception:
            log.exception("on_revoked failed for %s", [r.name for r in new])

    def _log_restart_needed(self, revoked: list[Revocation]) -> None:
        links = {link.auth_identifier: link.dst for link in self._session.info.links()}
        for rev in revoked:
            where = f"connected now from {links[rev.name]}" if rev.name in links else "not connected now"
            log.error("%s was %s while this router runs: its access control was built when it opened and still "
                      "gives %s the rights of its role (%s): restart the mainframe to refuse it",
                      rev.name, _refusal(rev), rev.name, where)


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
