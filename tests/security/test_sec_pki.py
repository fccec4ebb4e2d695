"""``udssc pki``: the fleet CA and its leaf certificates, made with ``cryptography``; keys 0600;
a key made on the car (``csr``) and signed on the CA machine (``sign``); refusals are one line
on stderr and a non-zero exit, never a traceback."""

from __future__ import annotations

import base64
import os
import shutil
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from sec_helpers import Inbox, free_port, wait_matching

from mainframe.config import RouterConfig
from mainframe.pki import files_for, role_of
from mainframe.router import client_config, open_router, security_from_pki
from protocol import zenoh_v1 as z
from udssc.cli import main as udssc


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = udssc(["pki", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def mode(p: Path | str) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def load(p: Path | str) -> x509.Certificate:
    return x509.load_pem_x509_certificate(Path(p).read_bytes())


@pytest.fixture
def open_umask() -> Iterator[None]:
    """A permissive umask, as on a careless shell: keys must still be written 0600."""
    old = os.umask(0)
    yield
    os.umask(old)


def test_that_init_makes_a_ca_with_a_private_key(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                 open_umask: None) -> None:
    d = tmp_path / "pki"
    code, out, err = run(capsys, "init", "--dir", str(d))
    assert (code, err) == (0, "") and "ca.pem" in out
    ca = files_for(d, "ca")
    assert mode(d) == 0o700 and mode(ca.key) == 0o600 and mode(ca.ca) == 0o644
    cert = load(ca.ca)
    assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    cert.verify_directly_issued_by(cert)  # self-signed


def test_that_issue_makes_leaves_signed_by_the_ca_with_their_role(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str],
                                                                  open_umask: None) -> None:
    run(capsys, "init", "--dir", str(tmp_path))
    code, out, err = run(capsys, "issue", "--dir", str(tmp_path), "mainframe", "operator-ana", "car01", "m1",
                         "--san", "IP:192.168.1.10", "--san", "mainframe.lab")
    assert (code, err) == (0, ""), err
    ca = load(files_for(tmp_path, "ca").ca)
    for name in ("mainframe", "operator-ana", "car01", "m1"):
        f = files_for(tmp_path, name)
        assert mode(f.key) == 0o600, name
        cert = load(f.cert)
        cert.verify_directly_issued_by(ca)
        assert [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)] == [name]
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in eku
        assert (ExtendedKeyUsageOID.SERVER_AUTH in eku) == (name == "mainframe"), name  # only the router serves
    san = load(files_for(tmp_path, "mainframe").cert).extensions.get_extension_for_class(x509.SubjectAlternativeName)
    assert set(map(str, san.value.get_values_for_type(x509.DNSName))) == {"localhost", "mainframe.lab"}
    assert set(map(str, san.value.get_values_for_type(x509.IPAddress))) == {"127.0.0.1", "192.168.1.10"}
    assert "mainframe: mainframe certificate" in out and "car01: car certificate" in out


def test_that_roles_follow_the_name() -> None:
    assert [role_of(n) for n in ("mainframe", "operator", "operator-ana", "sim", "car01", "m1")] == [
        "mainframe", "operator", "operator", "sim", "car", "car"]


@pytest.mark.parametrize(("setup", "argv", "needle"), [
    (False, ["issue", "car01"], "no fleet CA"),
    (True, ["issue", "car 01"], "certificate name 'car 01'"),
    (True, ["issue", "ca"], "reserved"),
    (True, ["issue", "x" * 33], "certificate name"),
    (True, ["issue", "mainframe", "--san", "IP:300.1.1.1"], "not an IP address"),
    (True, ["issue", "mainframe", "--san", "DNS:bad_host!"], "not a DNS name"),
    (True, ["issue", "car01", "car01"], "given twice"),
    (True, ["issue", "car01", "--days", "0"], "--days"),
    (True, ["init"], "already made"),
])
def test_that_a_refusal_is_one_clear_line_and_a_non_zero_exit(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                               setup: bool, argv: list[str], needle: str) -> None:
    if setup:
        run(capsys, "init", "--dir", str(tmp_path))
    code, _, err = run(capsys, argv[0], "--dir", str(tmp_path), *argv[1:])
    assert code == 1 and needle in err, err
    assert "Traceback" not in err and err.count("\n") == 1


def test_that_an_existing_certificate_is_kept_without_force_and_replaced_with_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run(capsys, "init", "--dir", str(tmp_path))
    run(capsys, "issue", "--dir", str(tmp_path), "car01")
    first = Path(files_for(tmp_path, "car01").key).read_bytes()
    code, _, err = run(capsys, "issue", "--dir", str(tmp_path), "car02", "car01")
    assert code == 1 and "car01.pem exists" in err and "--force" in err
    assert not Path(files_for(tmp_path, "car02").cert).exists()  # nothing written when one name is refused
    assert run(capsys, "issue", "--dir", str(tmp_path), "--force", "car01")[0] == 0
    assert Path(files_for(tmp_path, "car01").key).read_bytes() != first


def test_that_an_invalid_name_among_valid_ones_writes_nothing(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    run(capsys, "init", "--dir", str(tmp_path))
    assert run(capsys, "issue", "--dir", str(tmp_path), "car01", "bad/name")[0] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ca.key", "ca.pem"]


def test_that_a_ca_key_not_matching_its_certificate_is_refused(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    run(capsys, "init", "--dir", str(tmp_path / "a"))
    run(capsys, "init", "--dir", str(tmp_path / "b"))
    (tmp_path / "a" / "ca.key").write_bytes((tmp_path / "b" / "ca.key").read_bytes())
    code, _, err = run(capsys, "issue", "--dir", str(tmp_path / "a"), "car01")
    assert code == 1 and "is not the key of" in err


def test_that_a_directory_that_cannot_be_made_is_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("")
    code, _, err = run(capsys, "init", "--dir", str(tmp_path / "file" / "pki"))
    assert code == 1 and "Traceback" not in err and err.startswith("udssc pki:")


def test_that_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        udssc(["pki", "issue"])
    assert exc.value.code == 2


# ---------------------------------------------------------------------------- a key made on the Pi: csr, sign


def csr_file(directory: Path, cn: str, key: Any = None, *, file_name: str | None = None) -> Path:
    """A signing request for ``cn`` made with ``cryptography`` (what a hand-made or foreign one looks like)."""
    key = key or ec.generate_private_key(ec.SECP256R1())
    csr = (x509.CertificateSigningRequestBuilder()
           .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])).sign(key, hashes.SHA256()))
    p = directory / (file_name or f"{cn}.csr")
    p.write_bytes(csr.public_bytes(serialization.Encoding.PEM))
    return p


def test_that_csr_makes_the_key_on_the_car_and_sign_issues_what_issue_would(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], open_umask: None) -> None:
    ca_dir, car = tmp_path / "ca", tmp_path / "car"
    run(capsys, "init", "--dir", str(ca_dir))
    code, out, err = run(capsys, "csr", "c7", "--out", str(car))
    assert (code, err) == (0, ""), err
    assert "stays here" in out and "udssc pki sign c7.csr" in out
    assert mode(car) == 0o700 and mode(car / "c7.key") == 0o600
    code, out, err = run(capsys, "sign", str(car / "c7.csr"), "--dir", str(ca_dir), "--days", "30")
    assert (code, err) == (0, ""), err
    assert "c7: car certificate" in out
    assert not (ca_dir / "c7.key").exists()  # the key never left the car
    cert = load(ca_dir / "c7.pem")
    cert.verify_directly_issued_by(load(files_for(ca_dir, "ca").ca))
    car_key = serialization.load_pem_private_key((car / "c7.key").read_bytes(), password=None)
    assert cert.public_key() == car_key.public_key()
    assert [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)] == ["c7"]
    assert (cert.not_valid_after_utc - cert.not_valid_before_utc).days == 31  # --days 30, valid from a day back
    run(capsys, "issue", "--dir", str(ca_dir), "c8")
    issued = load(ca_dir / "c8.pem")

    def extensions(c: x509.Certificate) -> dict:
        return {e.oid: (e.critical, e.value) for e in c.extensions if e.oid != x509.SubjectKeyIdentifier.oid}

    assert extensions(cert) == extensions(issued)


def test_that_a_certificate_from_a_csr_connects_and_passes_the_access_control_as_its_car(
        pki: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], sessions: list) -> None:
    ca_dir, car = tmp_path / "ca", tmp_path / "car"
    shutil.copytree(pki, ca_dir)
    assert run(capsys, "csr", "c7", "--out", str(car))[0] == 0
    assert run(capsys, "sign", str(car / "c7.csr"), "--dir", str(ca_dir))[0] == 0
    shutil.copy(ca_dir / "c7.pem", car)
    shutil.copy(files_for(ca_dir, "ca").ca, car)
    port = free_port()
    router = open_router(RouterConfig(listen=(f"tls/localhost:{port}",)),
                         security_from_pki(ca_dir, cars=("m1", "s1", "c7")))
    sessions.append(router)
    inbox = Inbox()
    sub = router.declare_subscriber(z.KEY_ALL_INFO, z.ordered(inbox))
    c7 = zenoh.open(client_config([f"tls/localhost:{port}"], connect_timeout_ms=1000, tls=files_for(car, "c7")))
    sessions.append(c7)
    pub = c7.declare_publisher(z.key_info("c7"))
    assert wait_matching(pub), "c7 learned no subscriber: the access control did not take it for car c7"
    pub.put(b"{}")
    assert inbox.wait_for_key(z.key_info("c7"))
    sub.undeclare()


def tampered(directory: Path) -> Path:
    """A request for c7 whose name was changed to c8 afterwards (the signature no longer matches)."""
    good = csr_file(directory, "c7")
    der = x509.load_pem_x509_csr(good.read_bytes()).public_bytes(serialization.Encoding.DER)
    cn = b"\x0c\x02c7"  # the common name as encoded: UTF8String, 2 bytes
    assert der.count(cn) == 1
    bad = directory / "c8.csr"
    bad.write_bytes(b"-----BEGIN CERTIFICATE REQUEST-----\n" + base64.encodebytes(der.replace(cn, b"\x0c\x02c8"))
                    + b"-----END CERTIFICATE REQUEST-----\n")
    return bad


@pytest.mark.parametrize(("make", "extra", "needle"), [
    (tampered, [], "signature does not verify"),
    (lambda d: csr_file(d, "bad name"), [], "certificate name 'bad name'"),
    (lambda d: csr_file(d, "ca"), [], "reserved"),
    (lambda d: csr_file(d, "c7", file_name="c9.csr"), [], "asks for the name 'c7'"),
    (lambda d: csr_file(d, "c7", rsa.generate_private_key(public_exponent=65537, key_size=2048)), [], "ECDSA P-256"),
    (lambda d: (d / "c7.csr").write_bytes(b"not a request") and d / "c7.csr", [], "is not a certificate signing"),
    (lambda d: csr_file(d, "c7"), ["--days", "900"], "--days"),
    (lambda d: csr_file(d, "m1"), [], "exists (pass --force"),
    (lambda d: csr_file(d, "s1"), [], "s1 was revoked"),
    (lambda d: d / "missing.csr", [], "missing.csr"),
])
def test_that_a_refused_signing_is_one_clear_line_and_writes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], make: Any, extra: list[str], needle: str) -> None:
    ca_dir, requests = tmp_path / "ca", tmp_path / "requests"
    requests.mkdir()
    run(capsys, "init", "--dir", str(ca_dir))
    run(capsys, "issue", "--dir", str(ca_dir), "m1", "s1")
    run(capsys, "revoke", "s1", "--dir", str(ca_dir))
    before = sorted(p.name for p in ca_dir.iterdir())
    code, _, err = run(capsys, "sign", str(make(requests)), "--dir", str(ca_dir), *extra)
    assert code == 1 and needle in err, err
    assert "Traceback" not in err and err.count("\n") == 1
    assert sorted(p.name for p in ca_dir.iterdir()) == before


def test_that_csr_refuses_a_bad_name_and_an_existing_key(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = run(capsys, "csr", "car 01", "--out", str(tmp_path / "car"))
    assert code == 1 and "certificate name 'car 01'" in err and err.count("\n") == 1
    assert not (tmp_path / "car").exists()
    assert run(capsys, "csr", "c7", "--out", str(tmp_path / "car"))[0] == 0
    key = (tmp_path / "car" / "c7.key").read_bytes()
    code, _, err = run(capsys, "csr", "c7", "--out", str(tmp_path / "car"))
    assert code == 1 and "c7.key exists" in err and err.count("\n") == 1
    assert (tmp_path / "car" / "c7.key").read_bytes() == key


def test_that_signing_over_an_issued_name_removes_its_stale_key(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """``files_for(DIR, name)`` must never pair the new certificate with the key ``issue`` left."""
    ca_dir, car = tmp_path / "ca", tmp_path / "car"
    run(capsys, "init", "--dir", str(ca_dir))
    run(capsys, "issue", "--dir", str(ca_dir), "c7")
    run(capsys, "csr", "c7", "--out", str(car))
    code, _, err = run(capsys, "sign", str(car / "c7.csr"), "--dir", str(ca_dir), "--force")
    assert code == 0 and "removed" in err and "c7.key" in err
    assert not (ca_dir / "c7.key").exists()
