"""The firmware link against a pseudo-terminal: handshake, version check, ack/nack, reconnection, ping."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from fake_firmware import FakeFirmware

from pi_runtime.link import FirmwareLink, LinkParams, LinkTimeout, PySerialTransport
from protocol.serial_messages import Ack, Configure, Nack, SetWheelSpeeds, Stop

PARAMS = LinkParams(kp_milli=700, watchdog_ms=250, telemetry_hz=50, ack_timeout_s=0.5, hello_timeout_s=0.3,
                    reconnect_period_s=0.05)


@pytest.fixture
def fake() -> Iterator[FakeFirmware]:
    fw = FakeFirmware()
    fw.start()
    yield fw
    fw.unplug()


def open_link(port: str, params: LinkParams = PARAMS) -> FirmwareLink:
    link = FirmwareLink(lambda: PySerialTransport(port), params)
    link.start()
    return link


def test_that_the_handshake_checks_the_version_and_configures_the_firmware(fake: FakeFirmware) -> None:
    with open_link(fake.port) as link:
        assert link.wait_connected(5.0)
        assert link.hello is not None and link.hello.protocol_version == 1
        assert link.fw_version == "1.2.3+0000abcd"
        cfg = fake.wait_received(Configure)
        assert cfg == Configure(700, 250, 50)


@pytest.mark.parametrize("where", ["hello_payload", "frame_header"])
def test_that_an_incompatible_firmware_is_refused_naming_both_versions(where: str) -> None:
    fw = FakeFirmware(protocol_version=2) if where == "hello_payload" else FakeFirmware(frame_version=2)
    fw.start()
    try:
        with open_link(fw.port) as link:
            assert not link.wait_connected(5.0)
            assert link.state == "incompatible"
            assert "v2" in link.incompatible_message and "v1" in link.incompatible_message
            assert not any(isinstance(m, Configure) for m in fw.received)
    finally:
        fw.unplug()


def test_that_commands_are_acked_nacked_or_time_out(fake: FakeFirmware) -> None:
    with open_link(fake.port) as link:
        assert link.wait_connected(5.0)
        reply = link.command(SetWheelSpeeds(100, 120))
        assert isinstance(reply, Ack) and reply.acked_type == SetWheelSpeeds.ID
        fake.nack_wheels = True
        reply = link.command(SetWheelSpeeds(100, 120))
        assert isinstance(reply, Nack) and reply.reason == 1
        assert link.counters["nack_out_of_range"] == 1
        fake.silent = True
        with pytest.raises(LinkTimeout):
            link.command(Stop(), timeout_s=0.1)
        assert link.counters["ack_timeout"] == 1


def test_that_ping_measures_a_round_trip(fake: FakeFirmware) -> None:
    with open_link(fake.port) as link:
        assert link.wait_connected(5.0)
        rtt = link.ping(1.0)
        assert 0 < rtt < 0.5
        assert link.stats()["link_rtt_us"] > 0


def test_that_fw_time_can_be_awaited(fake: FakeFirmware) -> None:
    with open_link(fake.port) as link:
        assert link.wait_connected(5.0)
        fake.send_telemetry(20, 100, 140)
        tel = link.wait_fw_time(20, 2.0)
        assert tel is not None and tel.speed_right_mmps == 140
        assert link.wait_fw_time(40, 0.05) is None


def test_that_the_link_reconnects_when_the_port_vanishes_and_reappears(tmp_path: Path) -> None:
    path = tmp_path / "ttyZUMO"
    first = FakeFirmware()
    os.symlink(first.start(), path)
    link = open_link(str(path))
    second = FakeFirmware()
    try:
        assert link.wait_connected(5.0)
        first.unplug()  # USB unplug: the device disappears
        path.unlink()
        assert link.wait_state(("connecting",), 5.0)
        assert not link.connected
        os.symlink(second.start(), path)  # plugged back in (a new device node)
        assert link.wait_connected(5.0)
        assert isinstance(link.command(SetWheelSpeeds(50, 50)), Ack)
        assert link.counters["disconnects"] == 1
        assert link.counters["handshakes"] == 2
    finally:
        link.close()
        second.unplug()
