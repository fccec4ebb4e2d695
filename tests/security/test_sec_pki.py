"""``udssc pki``: the fleet CA and its leaf certificates, made with ``cryptography``; keys 0600;
refusals are one line on stderr and a non-zero exit, never a traceback."""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from mainframe.pki import files_for, role_of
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
