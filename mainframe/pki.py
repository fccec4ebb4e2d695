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
anything else that is a valid car id (``car01``, ``m1``). Keys are ECDSA P-256, written 0600;
only the mainframe's certificate may act as a server, so a car's stolen key cannot pose as the
router.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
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


def _write(path: Path, data: bytes, mode: int, force: bool) -> None:
    """Write ``data`` with ``mode`` from the first byte (a key is never briefly world-readable)."""
    if path.exists() and not force:
        raise AlreadyExistsError(f"{path} exists (pass --force to replace it)")
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)  # O_CREAT's mode is masked by the umask; keys must be exactly 0600
        os.write(fd, data)
    finally:
        os.close(fd)
    os.replace(tmp, path)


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
            if Path(p).exists():
                raise AlreadyExistsError(f"{p} exists: the fleet CA is already made (--force replaces it and "
                                         "invalidates every certificate it issued)")
    if days < 1:
        raise PkiError(f"--days must be >= 1, got {days}")
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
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
    if days < 1:
        raise PkiError(f"--days must be >= 1, got {days}")
    roles = {n: role_of(n) for n in names}
    extra = [_parse_san(s) for s in sans]
    ca_cert, ca_key = _load_ca(d)
    if not force:
        for n in names:
            for p in (d / f"{n}.pem", d / f"{n}.key"):
                if p.exists():
                    raise AlreadyExistsError(f"{p} exists (pass --force to replace it)")
    now = dt.datetime.now(dt.UTC)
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
    p_init.add_argument("--days", type=int, default=CA_DAYS, help=f"validity in days (default {CA_DAYS})")
    p_init.add_argument("--force", action="store_true", help="replace an existing CA (invalidates its certificates)")
    p_issue = sub.add_parser("issue", help="issue NAME.pem + NAME.key signed by the fleet CA")
    p_issue.add_argument("--dir", required=True, help="the fleet's PKI directory (holds ca.pem, ca.key)")
    p_issue.add_argument("names", nargs="+", metavar="NAME",
                         help="mainframe | operator[-who] | sim | a car id (car01, m1); the certificate's CN")
    p_issue.add_argument("--san", action="append", default=[], metavar="DNS:host|IP:addr",
                         help="extra subjectAltName, e.g. the router's LAN address IP:192.168.1.10 (repeatable)")
    p_issue.add_argument("--days", type=int, default=LEAF_DAYS, help=f"validity in days (default {LEAF_DAYS})")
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
