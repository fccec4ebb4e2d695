"""``udssc pki revoke`` and ``list``, and what the router does with ``revoked.json``, with real
sessions and certificates under mTLS.

A revoked name is in no access-control subject, so its session has no rights at all: it does
not even learn what others subscribe to, and a Zenoh client puts only to subscribers it knows
of. "Its put reaches nobody" is shown without timing: the same router's permitted car s1 learns
the subscriber (its publisher matches) and its own put, made after m1's, arrives; m1's
publisher never matched, so its put never left its session. A router opened after the
revocation refuses the name from the start; a running one re-opens when its owner handles
``on_revoked`` (``sec_helpers.ReopeningRouter``), which closes the car's link.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import shutil
import stat
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from sec_helpers import Inbox, Links, LogLines, ReopeningRouter, free_port, wait_matching

from mainframe.config import ConfigError, RouterConfig
from mainframe.pki import files_for, load_revoked, revoked_file
from mainframe.router import client_config, open_router, router_config, security_from_pki
from protocol import zenoh_v1 as z
from udssc.cli import main as udssc

CARS = ("m1", "s1")


@pytest.fixture
def fleet(pki: Path, tmp_path: Path) -> Path:
    """A copy of the module's fleet PKI that this test may revoke names in."""
    d = tmp_path / "pki"
    shutil.copytree(pki, d)
    os.chmod(d, 0o700)
    return d


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = udssc(["pki", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def endpoint(port: int) -> list[str]:
    return [f"tls/localhost:{port}"]


def pi_session(d: Path, name: str, port: int) -> Any:
    """A client as a Pi opens it: retrying forever, so it reconnects after the router re-opens."""
    return zenoh.open(client_config(endpoint(port), connect_timeout_ms=None, tls=files_for(d, name)))


def refused_put_reaches_nobody(router_session: Any, m1: Any, s1: Any) -> None:
    """m1's InfoSet reaches no subscriber of the router while s1's, put after it, does."""
    inbox = Inbox()
    sub = router_session.declare_subscriber(z.KEY_ALL_INFO, z.ordered(inbox))
    try:
        fence = s1.declare_publisher(z.key_info("s1"))
        forger = m1.declare_publisher(z.key_info("m1"))
        assert wait_matching(fence), "s1 never learned of the router's subscriber: the test would prove nothing"
        forger.put(b"{}")
        fence.put(b"{}")
        assert inbox.wait_for_key(z.key_info("s1"))
        assert z.key_info("m1") not in inbox.keys
        assert not forger.matching_status.matching  # m1 learns no subscriber: its put never leaves its session
    finally:
        sub.undeclare()


# ---------------------------------------------------------------------------- the command


def test_that_revoke_records_the_name_and_list_shows_it(fleet: Path, capsys: pytest.CaptureFixture[str]) -> None:
    serial = f"{x509.load_pem_x509_certificate(Path(files_for(fleet, 'm1').cert).read_bytes()).serial_number:x}"
    code, out, err = run(capsys, "revoke", "m1", "--dir", str(fleet), "--reason", "Pi stolen from the lab")
    assert (code, err) == (0, ""), err
    assert "m1: revoked" in out and "next start" in out
    path = revoked_file(fleet)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    doc = json.loads(path.read_text())
    assert doc["format"] == "udssc-pki-revoked" and doc["version"] == 1
    assert [(r["name"], r["reason"], r["serial"]) for r in doc["revoked"]] == [("m1", "Pi stolen from the lab",
                                                                                serial)]
    assert set(load_revoked(fleet)) == {"m1"}
    assert not [p.name for p in fleet.iterdir() if p.name.endswith(".tmp")]  # written through a temporary file
    code, out, err = run(capsys, "list", "--dir", str(fleet))
    assert (code, err) == (0, ""), err
    lines = {line.split()[0]: line for line in out.splitlines()[2:-1]}
    assert set(lines) == {"mainframe", "operator", "sim", *CARS}
    assert "revoked" in lines["m1"] and "Pi stolen from the lab" in lines["m1"]
    assert lines["s1"].split()[-1] == "valid" and lines["mainframe"].split()[1] == "mainframe"
    assert out.splitlines()[-1] == "4 not revoked, 1 revoked"


def test_that_a_revoked_name_is_not_issued_or_signed_again(fleet: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(capsys, "revoke", "m1", "--dir", str(fleet))[0] == 0
    code, _, err = run(capsys, "issue", "--dir", str(fleet), "--force", "m1")
    assert code == 1 and "m1 was revoked" in err and "new name" in err


def test_that_init_force_drops_the_old_cas_revocations(fleet: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(capsys, "revoke", "m1", "--dir", str(fleet))[0] == 0
    code, _, err = run(capsys, "init", "--dir", str(fleet), "--force")
    assert code == 0 and "removed" in err
    assert not revoked_file(fleet).exists()


FOREIGN_LISTS = {
    "not JSON": b"m1\ns1\n",
    "another format": json.dumps({"revoked": ["m1"]}).encode(),
    "a list": b'["m1"]',
    "a newer version": json.dumps({"format": "udssc-pki-revoked", "version": 2, "ca": "", "revoked": []}).encode(),
    "a bad entry": None,  # filled in with this CA's fingerprint below
}


@pytest.mark.parametrize("kind", list(FOREIGN_LISTS))
def test_that_a_revocation_list_that_is_not_ours_is_refused_and_kept(
        fleet: Path, capsys: pytest.CaptureFixture[str], kind: str) -> None:
    data = FOREIGN_LISTS[kind]
    if data is None:
        ca = x509.load_pem_x509_certificate(Path(files_for(fleet, "ca").ca).read_bytes())
        data = json.dumps({"format": "udssc-pki-revoked", "version": 1, "ca": ca.fingerprint(hashes.SHA256()).hex(),
                           "revoked": [{"name": "m 1", "revoked_at": "x", "reason": "", "serial": ""}]}).encode()
    revoked_file(fleet).write_bytes(data)
    for argv in (["revoke", "s1"], ["list"], ["issue", "--force", "s1"]):
        code, _, err = run(capsys, *argv, "--dir", str(fleet))
        assert code == 1 and "not a revocation list of `udssc pki`" in err, (argv, err)
        assert "Traceback" not in err and err.count("\n") == 1
    assert revoked_file(fleet).read_bytes() == data  # never replaced
    with pytest.raises(ConfigError, match="not a revocation list"):
        router_config(RouterConfig(listen=("tls/localhost:7447",)), security_from_pki(fleet, cars=CARS))


def test_that_the_revocation_list_of_another_ca_is_refused(fleet: Path, rogue: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    other = tmp_path / "other"
    shutil.copytree(rogue, other)
    assert run(capsys, "revoke", "m1", "--dir", str(other))[0] == 0
    shutil.copy(revoked_file(other), revoked_file(fleet))
    code, _, err = run(capsys, "revoke", "s1", "--dir", str(fleet))
    assert code == 1 and "belongs to another fleet CA" in err and err.count("\n") == 1
    with pytest.raises(ConfigError, match="belongs to another fleet CA"):
        open_router(RouterConfig(listen=(f"tls/localhost:{free_port()}",)), security_from_pki(fleet, cars=CARS))


def test_that_a_symlinked_revocation_list_is_refused(fleet: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "elsewhere.json"
    target.write_text("{}")
    revoked_file(fleet).symlink_to(target)
    code, _, err = run(capsys, "revoke", "m1", "--dir", str(fleet))
    assert code == 1 and "symlink" in err and err.count("\n") == 1
    assert target.read_text() == "{}"


@pytest.mark.parametrize(("argv", "needle"), [
    (["revoke", "car09"], "no certificate of that name was issued"),
    (["revoke", "m 1"], "certificate name 'm 1'"),
    (["revoke", "ca"], "reserved"),
    (["revoke", "mainframe"], "cannot be revoked by name"),
    (["revoke", "m1", "--reason", "two\nlines"], "--reason"),
])
def test_that_a_refused_revocation_is_one_clear_line(fleet: Path, capsys: pytest.CaptureFixture[str],
                                                     argv: list[str], needle: str) -> None:
    code, _, err = run(capsys, *argv, "--dir", str(fleet))
    assert code == 1 and needle in err, err
    assert "Traceback" not in err and err.count("\n") == 1
    assert not revoked_file(fleet).exists()


def test_that_revoking_twice_is_refused_and_the_first_entry_kept(fleet: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert run(capsys, "revoke", "m1", "--dir", str(fleet), "--reason", "stolen")[0] == 0
    first = revoked_file(fleet).read_bytes()
    code, _, err = run(capsys, "revoke", "m1", "--dir", str(fleet), "--reason", "again")
    assert code == 1 and "m1 was already revoked on" in err and "(stolen)" in err and err.count("\n") == 1
    assert revoked_file(fleet).read_bytes() == first


def test_that_revoke_and_list_need_the_fleet_ca(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["revoke", "m1"], ["list"]):
        code, _, err = run(capsys, *argv, "--dir", str(tmp_path))
        assert code == 1 and "no fleet CA" in err and err.count("\n") == 1


# ---------------------------------------------------------------------------- the router's configuration


def test_that_a_revoked_name_is_in_no_access_control_subject(fleet: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for name in ("m1", "operator"):
        assert run(capsys, "revoke", name, "--dir", str(fleet))[0] == 0
    security = security_from_pki(fleet, cars=CARS, simulators=("sim",))
    with LogLines("mainframe.router") as logs:
        conf = router_config(RouterConfig(listen=("tls/localhost:7447",)), security)
    acl = json.loads(conf.get_json("access_control"))
    names = {n for s in acl["subjects"] for n in s["cert_common_names"]}
    assert names == {"s1", "mainframe", "sim"}
    assert logs.matching("m1 is revoked on") and logs.matching("operator is revoked on")
    assert json.loads(conf.get_json("transport/link/tls/close_link_on_expiration")) is True


def test_that_revocations_need_access_control(fleet: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(capsys, "revoke", "m1", "--dir", str(fleet))[0] == 0
    rc = RouterConfig(listen=("tls/localhost:7447",))
    with pytest.raises(ConfigError, match=r"^security\.acl: .*\['m1'\] are revoked"):
        router_config(rc, security_from_pki(fleet, cars=CARS, acl=False))
    with pytest.raises(ConfigError, match=r"^security\.cars: every car listed \(m1\) is revoked"):
        router_config(rc, security_from_pki(fleet, cars=("m1",)))


# ---------------------------------------------------------------------------- real routers


def test_that_a_router_opened_after_the_revocation_gives_the_car_no_rights(
        fleet: Path, sessions: list, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(capsys, "revoke", "m1", "--dir", str(fleet), "--reason", "stolen")[0] == 0
    port = free_port()
    with LogLines("mainframe.router") as logs:
        router = open_router(RouterConfig(listen=(f"tls/localhost:{port}",)), security_from_pki(fleet, cars=CARS))
        sessions.append(router)
        s1 = pi_session(fleet, "s1", port)
        sessions.append(s1)
        # Zenoh 1.10's TLS link has no revocation list: the handshake succeeds, the session has no rights
        m1 = zenoh.open(client_config(endpoint(port), connect_timeout_ms=1000, tls=files_for(fleet, "m1")))
        sessions.append(m1)
        line = logs.wait_for("refused m1")
    assert line is not None and "revoked on" in line and "stolen" in line and "tls/" in line, logs.matching("m1")
    refused_put_reaches_nobody(router, m1, s1)


def test_that_a_running_router_reopened_on_a_revocation_cuts_the_car_off(
        fleet: Path, sessions: list, capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    router = ReopeningRouter(RouterConfig(listen=(f"tls/localhost:{port}",)), security_from_pki(fleet, cars=CARS))
    try:
        m1, s1 = pi_session(fleet, "m1", port), pi_session(fleet, "s1", port)
        sessions.extend([m1, s1])
        car_links = Links(m1)
        inbox = Inbox()
        sub = router.session.declare_subscriber(z.KEY_ALL_INFO, z.ordered(inbox))
        pub = m1.declare_publisher(z.key_info("m1"))
        assert wait_matching(pub)
        pub.put(b"{}")
        assert inbox.wait_for_key(z.key_info("m1")), "m1 was not admitted before the revocation"
        sub.undeclare()
        with LogLines("mainframe.router") as logs:
            assert run(capsys, "revoke", "m1", "--dir", str(fleet), "--reason", "stolen")[0] == 0
            assert router.reopened.wait(10) and router.revoked == ["m1"]
            assert car_links.wait("closed"), "the car's link was not closed"
            assert logs.wait_for("refused m1", "stolen") is not None, logs.matching("m1")
        assert Links(router.session).wait("open", "s1"), "s1 did not reconnect to the re-opened router"
        refused_put_reaches_nobody(router.session, m1, s1)
    finally:
        router.close()


def test_that_a_running_mainframe_reopens_its_router_without_a_revoked_car(
        fleet: Path, sessions: list, capsys: pytest.CaptureFixture[str]) -> None:
    """``udssc mainframe`` itself (mainframe_run): a revocation while it runs re-opens its router
    without the name; the revoked car is cut off, the others come back."""
    import threading

    from mainframe.cli import mainframe_run
    from mainframe.config import MainframeConfig, PosesConfig

    port = free_port()
    cfg = MainframeConfig(router=RouterConfig(listen=(f"tls/localhost:{port}",)), poses=PosesConfig(source="none"),
                          security=security_from_pki(fleet, cars=CARS))
    stop = threading.Event()
    runner = threading.Thread(target=mainframe_run, args=(cfg,), kwargs={"stop": stop}, daemon=True)
    try:
        with LogLines("udssc.mainframe") as reopen_logs:
            runner.start()
            m1, s1 = pi_session(fleet, "m1", port), pi_session(fleet, "s1", port)
            sessions.extend([m1, s1])
            car_links, s1_links = Links(m1), Links(s1)
            assert car_links.wait("open") and s1_links.wait("open")
            with LogLines("mainframe.router") as logs:
                assert run(capsys, "revoke", "m1", "--dir", str(fleet), "--reason", "stolen")[0] == 0
                assert reopen_logs.wait_for("re-opening the router") is not None
                assert car_links.wait("closed"), "the revoked car's link was not closed"
                assert logs.wait_for("refused m1", "stolen") is not None, logs.matching("m1")
        assert s1_links.wait("open", count=2), "s1 did not reconnect to the re-opened router"
    finally:
        stop.set()
        runner.join(30)
    assert not runner.is_alive()


def test_that_a_running_router_without_a_reopen_says_it_must_be_restarted(
        fleet: Path, sessions: list, capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    router = open_router(RouterConfig(listen=(f"tls/localhost:{port}",)), security_from_pki(fleet, cars=CARS))
    sessions.append(router)
    m1 = pi_session(fleet, "m1", port)
    sessions.append(m1)
    assert Links(router).wait("open", "m1")
    with LogLines("mainframe.router") as logs:
        assert run(capsys, "revoke", "m1", "--dir", str(fleet))[0] == 0
        line = logs.wait_for("m1 was revoked on", "restart the mainframe")
    assert line is not None and "connected now from tls/" in line


def test_that_a_list_broken_while_the_router_runs_changes_nothing_it_refuses(
        fleet: Path, sessions: list, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(capsys, "revoke", "m1", "--dir", str(fleet))[0] == 0
    router = open_router(RouterConfig(listen=(f"tls/localhost:{free_port()}",)), security_from_pki(fleet, cars=CARS))
    sessions.append(router)
    with LogLines("mainframe.router") as logs:
        revoked_file(fleet).write_text("garbage")
        line = logs.wait_for("not a revocation list", "still refuses ['m1']")
    assert line is not None


def test_that_the_router_closes_a_link_when_its_certificate_expires(fleet: Path, sessions: list) -> None:
    """A stolen key works at most until its certificate expires, even on a link that is up."""
    port = free_port()
    sessions.append(open_router(RouterConfig(listen=(f"tls/localhost:{port}",)),
                                security_from_pki(fleet, cars=CARS)))
    ca_cert = x509.load_pem_x509_certificate(Path(files_for(fleet, "ca").ca).read_bytes())
    ca_key = serialization.load_pem_private_key(Path(files_for(fleet, "ca").key).read_bytes(), password=None)
    assert isinstance(ca_key, ec.EllipticCurvePrivateKey)
    key = ec.generate_private_key(ec.SECP256R1())
    car = fleet / "short"
    car.mkdir()
    shutil.copy(files_for(fleet, "ca").ca, car)
    (car / "s1.key").write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                   serialization.NoEncryption()))
    now = dt.datetime.now(dt.UTC)  # made just before the connect: it is valid for the handshake, then expires
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "s1")])).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(hours=1)).not_valid_after(now + dt.timedelta(seconds=3))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    (car / "s1.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    s1 = zenoh.open(client_config(endpoint(port), connect_timeout_ms=1000, tls=files_for(car, "s1")))
    sessions.append(s1)
    assert Links(s1).wait("closed", timeout=30), "the link outlived its certificate"
