"""Who may use the operator page and the Foxglove live view: the token, the Host and Origin checks,
TLS off loopback, and the token file.

Both servers hold the fleet: the page can stop and start every car, the live view streams every
car's pose. So, whatever the address:

* **a secret token** (at least 16 characters of ``A-Z a-z 0-9 - . _ ~ +``, so it fits a URL
  fragment, a query and a WebSocket subprotocol unescaped), compared in constant time;
* **the Host header** must name an address the server listens on (the bound address; ``localhost``
  for a loopback bind; the certificate's subjectAltNames with TLS) with its port: a DNS-rebinding
  page (``Host: evil.example:PORT``) is refused;
* **the Origin header**, when a browser sends one, must be the server's own ``scheme://host:port``
  (the page), or one of a short allow-list (the live view: the Foxglove web app);
* **off loopback only over TLS**, so the token never crosses the Wi-Fi in clear.

:class:`Gate` applies the checks and counts every refusal by reason (``host``, ``origin``,
``token``, …); the first of each reason, and then every power of ten, is logged, so a page under
attack does not flood the log.
"""

from __future__ import annotations

import collections
import errno
import hmac
import ipaddress
import logging
import os
import secrets
import stat
import string
from collections.abc import Iterable
from pathlib import Path
from urllib.parse import urlsplit

log = logging.getLogger(__name__)

TOKEN_MIN_LEN = 16
TOKEN_CHARS = frozenset(string.ascii_letters + string.digits + "-._~+")
WILDCARD_HOSTS = frozenset({"0.0.0.0", "::", ""})


class AccessError(ValueError):
    """A server cannot be opened safely as asked (a LAN address without TLS, a bad token or token file)."""


def new_token() -> str:
    """A fresh secret of 192 random bits (32 URL-safe characters)."""
    return secrets.token_urlsafe(24)


def check_token_text(token: str) -> str:
    """``token`` if it is usable (length and characters); AccessError naming the rule otherwise."""
    if len(token) < TOKEN_MIN_LEN or not set(token) <= TOKEN_CHARS:
        raise AccessError(f"the operator token must be at least {TOKEN_MIN_LEN} characters of A-Z a-z 0-9 - . _ ~ + "
                          "(it travels in a URL and a WebSocket subprotocol)")
    return token


def is_loopback(host: str) -> bool:
    """Whether ``host`` is reachable only from this machine (127.0.0.0/8, ::1, localhost)."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to the LAN


def _norm_host(host: str) -> str:
    host = host.strip().lower().rstrip(".")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    try:
        return str(ipaddress.ip_address(host))  # one spelling per address (::1, 127.0.0.1)
    except ValueError:
        return host


def split_host_port(value: str, default_port: int) -> tuple[str, int] | None:
    """``host[:port]`` of a Host header (``[::1]:8080`` for IPv6) -> (normalised host, port); None if malformed."""
    value = value.strip()
    if not value or any(c in value for c in "/@?# \t"):
        return None
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None
        host, rest = value[1:end], value[end + 1:]
        if rest and not rest.startswith(":"):
            return None
        port_s = rest[1:]
    elif value.count(":") == 1:
        host, port_s = value.split(":")
    elif ":" in value:
        return None  # an IPv6 address must be bracketed in a Host header
    else:
        host, port_s = value, ""
    if port_s == "":
        return _norm_host(host), default_port
    if not port_s.isdigit() or not 0 < int(port_s) < 65536:
        return None
    return _norm_host(host), int(port_s)


def certificate_hosts(cert_pem: bytes) -> set[str]:
    """The DNS names and IP addresses of a PEM certificate's subjectAltName (normalised)."""
    from cryptography import x509

    cert = x509.load_pem_x509_certificate(cert_pem)
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return set()
    names = {_norm_host(n) for n in san.get_values_for_type(x509.DNSName)}
    names |= {_norm_host(str(a)) for a in san.get_values_for_type(x509.IPAddress)}
    return names


def load_tls(cert: str | Path | None, key: str | Path | None, what: str) -> tuple[bytes, bytes] | None:
    """The PEM bytes of a server certificate and its key (both or neither); AccessError naming the file."""
    if cert is None and key is None:
        return None
    if cert is None or key is None:
        raise AccessError(f"{what}: TLS needs both a certificate and its key")
    out = []
    for p in (Path(cert), Path(key)):
        try:
            out.append(p.read_bytes())
        except OSError as exc:
            raise AccessError(f"{what}: cannot read {p}: {exc.strerror}") from None
    try:
        certificate_hosts(out[0])
    except ValueError as exc:
        raise AccessError(f"{what}: {cert} is not a PEM certificate ({exc})") from None
    return out[0], out[1]


def require_tls_off_loopback(host: str, tls: object, what: str, option: str) -> None:
    """Refuse to serve a non-loopback address over plain HTTP/WebSocket (the token would travel in clear)."""
    if tls is None and not is_loopback(host):
        raise AccessError(
            f"refusing to serve {what} on {host!r} without TLS: the token and the fleet would cross the network in "
            f"clear. Give {option} (the mainframe's certificate: `udssc pki issue --dir DIR mainframe --san "
            f"IP:ADDRESS`; browsers must trust the fleet's ca.pem), or bind 127.0.0.1 and reach it through "
            f"`ssh -L PORT:127.0.0.1:PORT mainframe`")


def allowed_hosts(bound_host: str, tls_cert: bytes | None, extra: Iterable[str] = ()) -> frozenset[str]:
    """The names a client may use in its Host header for a server bound to ``bound_host``."""
    names = {_norm_host(h) for h in extra}
    bound = _norm_host(bound_host)
    if bound not in WILDCARD_HOSTS:
        names.add(bound)
    if is_loopback(bound_host):
        names |= {"localhost", "127.0.0.1"} if ":" not in bound else {"localhost", "::1"}
    if tls_cert is not None:
        names |= certificate_hosts(tls_cert)
    return frozenset(names)


class Gate:
    """The Host, Origin and token checks of one server, with refusals counted by reason."""

    def __init__(self, name: str, *, scheme: str, hosts: frozenset[str], port: int, token: str | None,
                 origins: Iterable[str] = (), allow_own_origin: bool = True) -> None:
        self.name = name
        self.scheme = scheme
        self.hosts = hosts
        self.port = port
        self.token = token
        self.origins = frozenset(o.rstrip("/").lower() for o in origins)
        self.allow_own_origin = allow_own_origin
        self.refusals: collections.Counter[str] = collections.Counter()

    @property
    def default_port(self) -> int:
        return 443 if self.scheme in ("https", "wss") else 80

    def host_error(self, host_header: str | None) -> str | None:
        """Why this Host header is refused, or None."""
        hp = split_host_port(host_header or "", self.default_port)
        if hp is None or hp[0] not in self.hosts or hp[1] != self.port:
            return (f"Host {host_header!r} is not this server (expected one of "
                    f"{', '.join(sorted(self.hosts))} with port {self.port})")
        return None

    def origin_error(self, origin: str | None) -> str | None:
        """Why this Origin header is refused, or None (no Origin: not a browser's cross-site request)."""
        if origin is None:
            return None
        text = origin.strip().rstrip("/").lower()
        if text in self.origins:
            return None
        if self.allow_own_origin:
            parts = urlsplit(text)
            own_scheme = {"ws": "http", "wss": "https"}.get(self.scheme, self.scheme)
            hp = split_host_port(parts.netloc, 443 if parts.scheme == "https" else 80)
            if (parts.scheme == own_scheme and hp is not None and hp[0] in self.hosts and hp[1] == self.port
                    and not parts.path and not parts.query):
                return None
        return f"cross-origin request refused: Origin {origin!r} is not this server's"

    def token_ok(self, given: str | None) -> bool:
        if self.token is None:
            return True
        return given is not None and hmac.compare_digest(given.encode(), self.token.encode())

    def refuse(self, reason: str, detail: str, peer: object = None) -> str:
        """Count a refusal and log it (the first of each reason, then every power of ten); returns ``detail``."""
        self.refusals[reason] += 1
        n = self.refusals[reason]
        if str(n).rstrip("0") == "1":  # 1, 10, 100, ...
            log.warning("%s: refused %s (%s: %d so far): %s", self.name, peer or "a request", reason, n, detail)
        return detail


def bearer(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer TOKEN`` header, or None."""
    if authorization and authorization[:7].lower() == "bearer ":
        return authorization[7:].strip()
    return None


# ---------------------------------------------------------------------------- the token file


def write_token_file(path: str | Path, token: str) -> None:
    """Write a new token file, 0600 from its first byte, never through a symlink, never over a file."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0), 0o600)
    except FileExistsError:
        raise AccessError(f"{p} exists already") from None
    except OSError as exc:
        raise AccessError(f"cannot write the token file {p}: {exc.strerror}") from None
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (token + "\n").encode())
    finally:
        os.close(fd)


def read_token_file(path: str | Path) -> str:
    """The token in ``path``; refused if others may read it, if it is a symlink, or if it is not a token."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise AccessError(f"the token file {p} is a symlink: refusing to follow it") from None
        raise AccessError(f"cannot read the token file {p}: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise AccessError(f"the token file {p} is not a regular file")
        if st.st_mode & 0o077:
            raise AccessError(f"the token file {p} is readable by others (mode {stat.S_IMODE(st.st_mode):04o}): "
                              f"chmod 600 {p}")
        text = os.read(fd, 4096).decode("ascii", "replace").strip()
    finally:
        os.close(fd)
    try:
        return check_token_text(text)
    except AccessError as exc:
        raise AccessError(f"the token file {p}: {exc}") from None


def token_from_file(path: str | Path) -> tuple[str, bool]:
    """(token, created): the token in ``path``, or a new one written there when the file does not exist."""
    p = Path(path)
    if not os.path.lexists(p):
        token = new_token()
        write_token_file(p, token)
        return token, True
    return read_token_file(p), False
