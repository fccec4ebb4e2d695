"""The fleet's certificates: ``udssc pki init --dir DIR`` and ``udssc pki issue --dir DIR NAME ...``.

The lab Wi-Fi is shared, so the router accepts only TLS clients holding a certificate signed by
the fleet CA (mTLS), and its access control tells the participants apart by the certificate's
common name (``mainframe/acl.py``). This module makes those certificates with the
``cryptography`` library (no hand-written crypto, no ``openssl`` subprocess):

* ``DIR/ca.pem`` + ``DIR/ca.key`` -- the fleet CA (self-signed, may sign leaves only);
* ``DIR/<name>.pem`` + ``DIR/<name>.key`` -- one leaf per participant, CN = ``<name>``.

The name sets the role: ``mainframe`` (the router: server and client certificate, with
subjectAltName ``DNS:localhost`` and ``IP:127.0.0.1`` plus ``--san``), ``operator`` or
``operator-<who>`` (tools: estop, start/stop, record), ``sim`` (the lockstep world simulator) and
anything else that is a valid car id (``car01``, ``m1``). Keys are ECDSA P-256; only the
mainframe's certificate may act as a server, so a car's stolen key cannot pose as the router.

Files: the directory is the fleet's secret, so it is made 0700, and an existing one that others
may enter is tightened to 0700 (it must belong to the user running this; a symlink is refused).
Every file is written to a new temporary file opened ``O_CREAT | O_EXCL | O_NOFOLLOW`` with its
final mode (0600 for keys) and renamed over the target, so a symlink or file planted at any name
in the directory never receives a key. Validity is capped: a CA at most ``MAX_CA_DAYS`` (10
years), a leaf at most ``MAX_LEAF_DAYS`` (825, the longest the CA/Browser Forum ever allowed) and
never beyond its CA.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import secrets
import stat
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from protocol.zenoh_v1 import CAR_ID_PATTERN, TlsFiles, valid_car_id

Role = Literal["mainframe", "operator", "sim", "car"]

MAINFRAME_CN = "mainframe"
OPERATOR_CN = "operator"
SIM_CN = "sim"
CA_NAME = "ca"
CA_DAYS = 3650
LEAF_DAYS = 825
MAX_CA_DAYS = 3650
MAX_LEAF_DAYS = 825
# a Pi has no real-time clock: until chrony syncs it may run behind, so leaves are valid from a day ago
_BACKDATE = dt.timedelta(days=1)
_ROUTER_SANS = ("DNS:localhost", "IP:127.0.0.1")


class PkiError(Exception):
    """A PKI operation was refused; the message says what to do."""


class CaMissingError(PkiError):
    """The directory holds no fleet CA (run ``udssc pki init`` first)."""


class InvalidNameError(PkiError):
    """A certificate name is neither a role nor a valid car id, or a --san value is malformed."""


class AlreadyExistsError(PkiError):
    """A file would be overwritten and ``--force`` was not given."""


@dataclass(frozen=True)
class Issued:
    """One certificate written by :func:`issue`."""

    name: str
    role: Role
    cert: Path
    key: Path


def role_of(name: str) -> Role:
    """The role a certificate name stands for; raises :class:`InvalidNameError` for anything else."""
    if name == MAINFRAME_CN:
        return "mainframe"
    if name == SIM_CN:
        return "sim"
    if name == OPERATOR_CN or (name.startswith((OPERATOR_CN + "-", OPERATOR_CN + "_")) and valid_car_id(name)):
        return "operator"
    if name == CA_NAME:
        raise InvalidNameError(f"{name!r} is reserved for the CA's own files")
    if not valid_car_id(name):
        raise InvalidNameError(f"certificate name {name!r}: use 'mainframe', 'operator[-who]', 'sim' or a car id "
                               f"({CAR_ID_PATTERN})")
    return "car"


def files_for(directory: str | Path, name: str) -> TlsFiles:
    """The CA certificate and ``name``'s certificate and key in ``directory`` (paths only, not checked)."""
    d = Path(directory)
    return TlsFiles(ca=str(d / f"{CA_NAME}.pem"), cert=str(d / f"{name}.pem"), key=str(d / f"{name}.key"))


def secure_dir(directory: str | Path) -> int | None:
    """Make ``directory`` (0700) or tighten an existing one to 0700; returns the looser mode it had, else None.

    Refused (PkiError): a symlink, something that is not a directory, a directory of another user."""
    d = Path(directory)
    if not os.path.lexists(d):
        d.mkdir(mode=0o700, parents=True)
        os.chmod(d, 0o700)  # mkdir's mode is masked by the umask
        return None
    try:
        fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW)
    except OSError as exc:
        raise PkiError(f"{d}: {exc.strerror} (the PKI directory must be a real directory, not a symlink)") from None
    try:
        st = os.fstat(fd)
        if st.st_uid != os.geteuid():
            raise PkiError(f"{d} belongs to uid {st.st_uid}, not to this user: refusing to keep keys there")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            os.fchmod(fd, 0o700)
            return mode
        return None
    finally:
        os.close(fd)


def _write(path: Path, data: bytes, mode: int, force: bool) -> None:
    """Write ``data`` to a fresh temporary file created with ``mode`` (never through a symlink, never
    into an existing file), then rename it to ``path``: a key is never readable by others, not even briefly."""
    if os.path.lexists(path) and not force:
        raise AlreadyExistsError(f"{path} exists (pass --force to replace it)")
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(8)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, mode)
    try:
        try:
            os.fchmod(fd, mode)  # O_CREAT's mode is masked by the umask; keys must be exactly 0600
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)  # replaces a symlink at path itself, never its target
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _check_days(days: int, limit: int, what: str) -> None:
    if not 1 <= days <= limit:
        raise PkiError(f"--days must be 1..{limit} for {what}, got {days} (a stolen key stays valid that long)")


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "udssc fleet"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _parse_san(value: str) -> x509.GeneralName:
    """``DNS:host``, ``IP:addr`` or a bare address/host name."""
    kind, sep, rest = value.partition(":")
    if sep and kind.upper() in ("DNS", "IP"):
        kind, text = kind.upper(), rest
    else:
        text = value
        try:
            ipaddress.ip_address(text)
            kind = "IP"
        except ValueError:
            kind = "DNS"
    if kind == "IP":
        try:
            return x509.IPAddress(ipaddress.ip_address(text))
        except ValueError:
            raise InvalidNameError(f"--san {value!r}: {text!r} is not an IP address") from None
    labels = text.split(".")
    if not text or not all(lab and len(lab) <= 63 and all(c.isascii() and (c.isalnum() or c == "-") for c in lab)
                           for lab in labels):
        raise InvalidNameError(f"--san {value!r}: {text!r} is not a DNS name (letters, digits, '-', dots)")
    return x509.DNSName(text)


def init_ca(directory: str | Path, *, force: bool = False, days: int = CA_DAYS) -> TlsFiles:
    """Make the fleet CA in ``directory`` (created 0700); ``force`` replaces an existing one, which
    invalidates every certificate it issued."""
    d = Path(directory)
    files = files_for(d, CA_NAME)
    if not force:
        for p in (files.ca, files.key):
            if os.path.lexists(p):
                raise AlreadyExistsError(f"{p} exists: the fleet CA is already made (--force replaces it and "
                                         "invalidates every certificate it issued)")
    _check_days(days, MAX_CA_DAYS, "the fleet CA")
    loosened = secure_dir(d)
    if loosened is not None:
        print(f"udssc pki: {d} was mode {loosened:04o}: tightened to 0700", file=sys.stderr)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    name = _name("udssc fleet CA")
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - _BACKDATE).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(ski, critical=False)
            .sign(key, hashes.SHA256()))
    _write(Path(files.key), _key_pem(key), 0o600, force=True)
    _write(Path(files.ca), cert.public_bytes(serialization.Encoding.PEM), 0o644, force=True)
    return files


def _load_ca(d: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    files = files_for(d, CA_NAME)
    if not (Path(files.ca).is_file() and Path(files.key).is_file()):
        raise CaMissingError(f"no fleet CA in {d} (expected {files.ca} and {files.key}): "
                             f"run `udssc pki init --dir {d}` first")
    try:
        cert = x509.load_pem_x509_certificate(Path(files.ca).read_bytes())
        key = serialization.load_pem_private_key(Path(files.key).read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise PkiError(f"the fleet CA in {d} cannot be read ({exc})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey) or key.public_key() != cert.public_key():
        raise PkiError(f"{files.key} is not the key of {files.ca}")
    return cert, key


def issue(directory: str | Path, names: Iterable[str], *, sans: Sequence[str] = (), force: bool = False,
          days: int = LEAF_DAYS) -> list[Issued]:
    """Issue one leaf certificate per name, signed by the fleet CA in ``directory``.

    Every name and ``--san`` is checked and no file is written unless all of them are acceptable,
    so a typo in the fifth name does not leave four new certificates behind.
    """
    d = Path(directory)
    names = list(names)
    if not names:
        raise InvalidNameError("name at least one certificate to issue")
    if len(set(names)) != len(names):
        raise InvalidNameError(f"a name is given twice: {names}")
    _check_days(days, MAX_LEAF_DAYS, "a certificate")
    roles = {n: role_of(n) for n in names}
    extra = [_parse_san(s) for s in sans]
    ca_cert, ca_key = _load_ca(d)
    if not force:
        for n in names:
            for p in (d / f"{n}.pem", d / f"{n}.key"):
                if os.path.lexists(p):
                    raise AlreadyExistsError(f"{p} exists (pass --force to replace it)")
    now = dt.datetime.now(dt.UTC)
    if now + dt.timedelta(days=days) > ca_cert.not_valid_after_utc:
        raise PkiError(f"--days {days}: a certificate cannot outlive the fleet CA, which expires on "
                       f"{ca_cert.not_valid_after_utc:%Y-%m-%d}")
    loosened = secure_dir(d)
    if loosened is not None:
        print(f"udssc pki: {d} was mode {loosened:04o}: tightened to 0700", file=sys.stderr)
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    out = []
    for n in names:
        role = roles[n]
        key = ec.generate_private_key(ec.SECP256R1())
        alt: list[x509.GeneralName] = [_parse_san(s) for s in _ROUTER_SANS] if role == "mainframe" else []
        alt += [g for g in extra if g not in alt]
        # only the router's certificate may serve TLS; every participant presents one as a client
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if role == "mainframe" else [])
        b = (x509.CertificateBuilder().subject_name(_name(n)).issuer_name(ca_cert.subject)
             .public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - _BACKDATE).not_valid_after(now + dt.timedelta(days=days))
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                          data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                          crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
             .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
             .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
             .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False))
        if alt:
            b = b.add_extension(x509.SubjectAlternativeName(alt), critical=False)
        cert = b.sign(ca_key, hashes.SHA256())
        files = files_for(d, n)
        _write(Path(files.key), _key_pem(key), 0o600, force=True)
        _write(Path(files.cert), cert.public_bytes(serialization.Encoding.PEM), 0o644, force=True)
        out.append(Issued(n, role, Path(files.cert), Path(files.key)))
    return out


def main(argv: list[str] | None = None) -> int:
    """``udssc pki init|issue``: exit 0 on success, 1 on a refused operation, 2 on bad usage."""
    ap = argparse.ArgumentParser(prog="udssc pki", description="the fleet CA and the certificates of the "
                                 "mainframe, operators, the simulator and the cars (mTLS + access control)")
    sub = ap.add_subparsers(dest="action", required=True)
    p_init = sub.add_parser("init", help="make the fleet CA (ca.pem, ca.key) in --dir")
    p_init.add_argument("--dir", required=True, help="the fleet's PKI directory (created 0700)")
    p_init.add_argument("--days", type=int, default=CA_DAYS,
                        help=f"validity in days (default {CA_DAYS}, at most {MAX_CA_DAYS})")
    p_init.add_argument("--force", action="store_true", help="replace an existing CA (invalidates its certificates)")
    p_issue = sub.add_parser("issue", help="issue NAME.pem + NAME.key signed by the fleet CA")
    p_issue.add_argument("--dir", required=True, help="the fleet's PKI directory (holds ca.pem, ca.key)")
    p_issue.add_argument("names", nargs="+", metavar="NAME",
                         help="mainframe | operator[-who] | sim | a car id (car01, m1); the certificate's CN")
    p_issue.add_argument("--san", action="append", default=[], metavar="DNS:host|IP:addr",
                         help="extra subjectAltName, e.g. the router's LAN address IP:192.168.1.10 (repeatable)")
    p_issue.add_argument("--days", type=int, default=LEAF_DAYS,
                         help=f"validity in days (default {LEAF_DAYS}, at most {MAX_LEAF_DAYS})")
    p_issue.add_argument("--force", action="store_true", help="replace existing certificates of these names")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        if args.action == "init":
            files = init_ca(args.dir, force=args.force, days=args.days)
            print(f"fleet CA: {files.ca} (key {files.key}, 0600); next: udssc pki issue --dir {args.dir} "
                  "mainframe operator car01 ...")
        else:
            for it in issue(args.dir, args.names, sans=args.san, force=args.force, days=args.days):
                print(f"{it.name}: {it.role} certificate {it.cert}, key {it.key} (0600)")
    except PkiError as exc:
        print(f"udssc pki: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"udssc pki: {exc.filename or args.dir}: {exc.strerror}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
