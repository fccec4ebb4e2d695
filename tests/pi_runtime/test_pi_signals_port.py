"""A car that lost its port only ever re-opens the same device (real pseudo-terminals), and a halted
link opens nothing and waits for nothing."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from fake_firmware import FakeFirmware

from pi_runtime.link import FirmwareLink, LinkParams, PortOpener, device_identity

PARAMS = LinkParams(kp_milli=700, watchdog_ms=250, telemetry_hz=50, ack_timeout_s=0.5, hello_timeout_s=0.3,
                    reconnect_period_s=0.05)


def _until(pred: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)  # polling the link's counters: they have no notification


def _reuse(port: str, spare: list[FakeFirmware]) -> FakeFirmware:
    """A new pty with the freed number ``port`` (the kernel hands out the lowest free one)."""
    while not spare or spare[-1].port != port:
        assert len(spare) < 64, f"no new pty took {port}"
        spare.append(FakeFirmware())
        spare[-1].start()
    return spare[-1]


def test_that_a_reused_pty_number_is_refused_and_never_written_to() -> None:
    first = FakeFirmware()
    port = first.start()
    spare: list[FakeFirmware] = []
    link = FirmwareLink(PortOpener(port, follow=False), PARAMS)
    link.start()
    try:
        assert link.wait_connected(5.0)
        first.unplug()
        assert link.wait_state("connecting", 5.0)
        other = _reuse(port, spare)
        _until(lambda: link.counters["port_changed"] >= 2, "the reused pty was never refused")
        assert not link.connected
        assert other.received == []  # not one byte reached the other program's pty
    finally:
        link.close()
        for fw in spare:
            fw.unplug()


def test_that_the_same_device_coming_back_is_taken_again_and_a_followed_name_takes_any(tmp_path: Path) -> None:
    fw = FakeFirmware()
    port = fw.start()
    path = tmp_path / "ttyZUMO"
    os.symlink(port, path)
    opener = PortOpener(str(path), follow=False)
    link = FirmwareLink(opener, PARAMS)
    link.start()
    spare: list[FakeFirmware] = []
    try:
        assert link.wait_connected(5.0)
        first_identity = opener.identity
        assert first_identity == device_identity(port)
        # the same node behind the name again (a symlink re-made): the same device, taken again
        link._lost("test: the port hiccups")
        path.unlink()
        os.symlink(port, path)
        assert link.wait_connected(5.0)
        assert link.counters["port_changed"] == 0
        link.close()  # (the port is exclusive)
        # a by-id name follows the device it names, whichever node that is now
        followed = PortOpener(port, follow=True)
        followed().close()
        fw.unplug()
        other = _reuse(port, spare)
        followed().close()
        assert followed.identity == device_identity(other.port) != first_identity
    finally:
        link.close()
        for f in spare:
            f.unplug()


@pytest.mark.parametrize("port", ["/dev/serial/by-id/usb-Pololu_Zumo_32U4-if00", "/dev/ttyACM0"])
def test_that_only_by_id_and_by_path_names_are_followed_by_default(port: str) -> None:
    assert PortOpener(port).follow == port.startswith("/dev/serial/")


def test_that_a_halted_link_opens_no_port_and_ends_its_waits_at_once() -> None:
    fw = FakeFirmware()
    port = fw.start()
    link = FirmwareLink(PortOpener(port), PARAMS)
    link.start()
    try:
        assert link.wait_connected(5.0)
        link.halt()
        t0 = time.monotonic()
        assert link.wait_fw_time(10**9, 30.0) is None  # (the firmware never gets there)
        assert time.monotonic() - t0 < 1.0
        opened = link.counters["opened"]
        link._lost("test: the port goes")
        assert link.wait_state("connecting", 5.0)
        assert not link.wait_connected(30.0)
        assert link.counters["opened"] == opened
    finally:
        link.close()
        fw.unplug()
