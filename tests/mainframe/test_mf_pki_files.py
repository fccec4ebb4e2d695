"""The fleet PKI's files on a real file system: a symlink planted in the PKI directory never
receives a key, an existing directory others may enter is tightened to 0700, and a validity
longer than the caps (or than the CA) is refused with one line."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest
from cryptography import x509

from mainframe import pki


def _mode(p: Path) -> int:
    return stat.S_IMODE(os.lstat(p).st_mode)


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    code = pki.main(list(argv))
    return code, capsys.readouterr().err


@pytest.mark.parametrize("planted", [".ca.key.tmp", "ca.key"])
def test_that_a_symlink_planted_in_the_directory_never_receives_the_ca_key(tmp_path: Path, planted: str,
                                                                           capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "pki"
    d.mkdir(mode=0o700)
    target = tmp_path / "stolen"
    (d / planted).symlink_to(target)  # dangling: a plain open(O_CREAT) would create the target
    code, err = _run(capsys, "init", "--dir", str(d))
    assert not target.exists(), "the CA key went through the symlink"
    if planted == "ca.key":  # a name in the way is not overwritten without --force
        assert code == 1 and "exists" in err and "Traceback" not in err
    else:
        assert code == 0
        key = d / "ca.key"
        assert key.is_file() and not key.is_symlink() and _mode(key) == 0o600
        assert (d / planted).is_symlink()  # left alone, not written through
    assert not [p for p in d.iterdir() if p.name.endswith(".tmp") and not p.is_symlink()]  # no temporary left


def test_that_a_symlink_at_a_leaf_key_is_replaced_not_followed_with_force(tmp_path: Path) -> None:
    d = tmp_path / "pki"
    pki.init_ca(d)
    target = tmp_path / "stolen"
    target.write_text("")
    (d / "car01.key").symlink_to(target)
    pki.issue(d, ["car01"], force=True)
    assert target.read_text() == "", "the car's key was written through the symlink"
    assert not (d / "car01.key").is_symlink() and _mode(d / "car01.key") == 0o600


def test_that_an_existing_loose_directory_is_tightened_to_0700(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "pki"
    d.mkdir()
    os.chmod(d, 0o777)
    code, err = _run(capsys, "init", "--dir", str(d))
    assert code == 0 and _mode(d) == 0o700
    assert "was mode 0777: tightened to 0700" in err
    os.chmod(d, 0o755)  # loosened again later: issue tightens it too
    code, err = _run(capsys, "issue", "--dir", str(d), "car01")
    assert code == 0 and _mode(d) == 0o700 and "0755" in err


def test_that_a_new_directory_is_0700_whatever_the_umask(tmp_path: Path) -> None:
    old = os.umask(0o000)
    try:
        pki.init_ca(tmp_path / "a" / "pki")
    finally:
        os.umask(old)
    assert _mode(tmp_path / "a" / "pki") == 0o700
    assert _mode(tmp_path / "a" / "pki" / "ca.key") == 0o600


def test_that_a_symlinked_directory_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    real = tmp_path / "real"
    real.mkdir(mode=0o700)
    (tmp_path / "link").symlink_to(real)
    code, err = _run(capsys, "init", "--dir", str(tmp_path / "link"))
    assert code == 1 and "symlink" in err and "Traceback" not in err
    assert not list(real.iterdir())


@pytest.mark.parametrize(("argv", "expected"), [
    (["init", "--days", "100000"], "--days must be 1..3650"),
    (["init", "--days", "3651"], "--days must be 1..3650"),
    (["issue", "car01", "--days", "100000"], "--days must be 1..825"),
    (["issue", "car01", "--days", "826"], "--days must be 1..825"),
])
def test_that_a_validity_beyond_the_cap_is_refused_with_one_line(argv: list[str], expected: str, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "pki"
    if argv[0] == "issue":
        pki.init_ca(d)
    code, err = _run(capsys, argv[0], "--dir", str(d), *argv[1:])
    assert code == 1 and expected in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (d / "car01.pem").exists()


def test_that_the_caps_themselves_are_accepted_and_a_leaf_never_outlives_its_ca(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "pki"
    pki.init_ca(d, days=100)
    code, err = _run(capsys, "issue", "--dir", str(d), "car01", "--days", "825")
    assert code == 1 and "cannot outlive the fleet CA" in err
    pki.issue(d, ["car01"], days=99)
    cert = x509.load_pem_x509_certificate((d / "car01.pem").read_bytes())
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    assert cert.not_valid_after_utc <= ca.not_valid_after_utc
    pki.init_ca(tmp_path / "long", days=pki.MAX_CA_DAYS)
    pki.issue(tmp_path / "long", ["car02"], days=pki.MAX_LEAF_DAYS)
