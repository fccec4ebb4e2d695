"""Conformance of the firmware to serial protocol v1 and to its control requirements.

Every test runs against the emulator, simavr (the real .hex on USART1), simavr-usb (the real USB
image through zumo_sim's USB host) and, with --serial-port, a real car.
Simulated targets are stepped in lockstep, so timings are simulated time and exact.
"""

from __future__ import annotations

import itertools
import json
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

import protocol
from protocol import serial as ps
from protocol import serial_messages as sm
from sim_harness.link import FrameLink
from sim_harness.target import FirmwareTarget

# (the package's directory: a compiled protocol.serial's __file__ is in build/accel)
VECTORS = json.loads((Path(protocol.__file__).parent / "vectors" / "serial_v1.json").read_text())
RESPONSES = (sm.Ack, sm.Nack, sm.Pong, sm.Hello)
WDRF = 0x08
PORF = 0x01


# ------------------------------------------------------------------ helpers
def needs_ground_truth(target: FirmwareTarget) -> None:
    """Tests about the plant's true motion or the reset machinery need a simulated car."""
    if not target.lockstep:
        pytest.skip("needs the simulator's ground truth")


def boot(link: FrameLink) -> sm.Telemetry:
    """Let the firmware come up and return its first telemetry frame."""
    return link.wait_for(sm.Telemetry, since=0, max_s=0.5)


def response_to(link: FrameLink, since: int, max_s: float = 0.1) -> Any:
    """The first reply frame (ack, nack, pong, hello) after frame index since, or None."""
    waited = 0.0
    while True:
        for r in link.frames[since:]:
            if isinstance(r.msg, RESPONSES):
                return r.msg
        if waited >= max_s:
            return None
        link.step(0.002)
        waited += 0.002


def command(link: FrameLink, msg: Any, *, check: bool = True) -> Any:
    since = len(link.frames)
    link.send(msg, check=check)
    return response_to(link, since)


def drain(link: FrameLink, max_s: float = 2.0) -> None:
    """Step until every byte written so far has reached the firmware's UART."""
    if not link.target.lockstep:
        link.step(0.1)
        return
    waited = 0.0
    while link.gt is None or link.gt.rx_bytes < link.written:
        assert waited < max_s, "the firmware stopped reading its UART"
        link.step(0.01)
        waited += 0.01


def next_telemetry(link: FrameLink) -> sm.Telemetry:
    return link.wait_for(sm.Telemetry, max_s=1.5)


@dataclass
class Sample:
    t_s: float
    speed_mps: tuple[float, float]
    pwm: tuple[int, int]


def drive(link: FrameLink, left: int, right: int, duration_s: float, *, dt_s: float = 0.005,
          repeat_s: float = 0.05) -> list[Sample]:
    """Command wheel speeds, repeated every repeat_s (inside the watchdog), and sample the wheels:
    ground truth on a simulator, telemetry on a real car."""
    out: list[Sample] = []
    t = 0.0
    next_cmd = 0.0
    since = len(link.frames)
    while t < duration_s - 1e-9:
        if t >= next_cmd - 1e-9:
            link.send(sm.SetWheelSpeeds(left, right))
            next_cmd += repeat_s
        gt = link.step(dt_s)
        t += dt_s
        if gt is not None:
            out.append(Sample(t, gt.speed_mps, gt.pwm))
    if not link.target.lockstep:
        tel = link.of_type(sm.Telemetry, since)
        t0 = tel[0].fw_time_ms
        out = [Sample((m.fw_time_ms - t0) / 1000, (m.speed_left_mmps / 1000, m.speed_right_mmps / 1000),
                      (m.pwm_left, m.pwm_right)) for m in tel]
    return out


def window(samples: list[Sample], t0: float, t1: float, wheel: int) -> list[float]:
    return [s.speed_mps[wheel] for s in samples if t0 <= s.t_s <= t1]


def counters(t: sm.Telemetry) -> dict[str, int]:
    return {k: getattr(t, k) for k in ("err_crc", "err_framing", "err_length", "err_version", "err_unknown_type",
                                       "err_range", "err_encoder", "watchdog_trips")}


# ------------------------------------------------------------------ handshake and message types
def test_that_firmware_says_hello_at_boot_and_on_request(link: FrameLink) -> None:
    if link.target.lockstep:
        link.step(0.005)
        hello = link.of_type(sm.Hello)
        assert len(hello) == 1, "exactly one hello at boot"
        assert hello[0].reset_cause & PORF, "power-on reset cause"
        assert hello[0].protocol_version == sm.PROTOCOL_VERSION
    since = len(link.frames)
    seq = link.send(sm.RequestHello())
    again = response_to(link, since)
    assert isinstance(again, sm.Hello)
    assert again.protocol_version == sm.PROTOCOL_VERSION
    frame = next(r for r in link.frames[since:] if isinstance(r.msg, sm.Hello))
    assert frame.seq == seq != 0, "the hello that answers request_hello carries the request's seq"


def test_that_every_message_type_round_trips(link: FrameLink) -> None:
    boot(link)
    replies = {
        sm.SetWheelSpeeds(0, 0): sm.Ack,
        sm.Stop(): sm.Ack,
        sm.Configure(600, 200, 50): sm.Ack,
        sm.ConfigureWheels(10000, 10000, 10000, 10000): sm.Ack,
        sm.Ping(0xC0FFEE): sm.Pong,
        sm.RequestHello(): sm.Hello,
        sm.SetWheelSpeeds(801, 0): sm.Nack,  # out of range, sent unchecked
    }
    for msg, want in replies.items():
        since = len(link.frames)
        seq = link.send(msg, check=False)
        got = response_to(link, since)
        assert isinstance(got, want), f"{msg} -> {got}"
        if isinstance(got, sm.Ack):
            assert (got.acked_seq, got.acked_type) == (seq, msg.ID)
        if isinstance(got, sm.Pong):
            assert got.token == 0xC0FFEE
    link.step(0.03)
    seen = {type(r.msg) for r in link.frames}
    fw_types = {m for m in sm.ALL_MESSAGES if m.DIRECTION == "fw_to_host"}
    assert fw_types <= seen, f"never received {fw_types - seen}"
    for r in link.frames:  # what the firmware encodes, the codec re-encodes byte for byte
        assert ps.decode_frame(ps.encode_frame(r.msg, r.seq)).msg == r.msg
    assert link.decoder.error_total == 0, link.decoder.errors


# ------------------------------------------------------------------ conformance vectors
def _expect(resp: Any, want: dict[str, Any] | None) -> None:
    if want is None:
        assert resp is None, f"expected no reply, got {resp}"
        return
    assert resp is not None, f"expected {want}, got nothing"
    got = ps.message_to_dict(resp)
    keys = {"pong": ("type", "token"), "hello": ("type", "protocol_version")}.get(want["type"], tuple(want))
    assert {k: got[k] for k in keys} == {k: want[k] for k in keys}


def test_that_every_valid_vector_gets_its_response(link: FrameLink, target: FirmwareTarget) -> None:
    boot(link)
    for case in VECTORS["valid"]:
        if case["direction"] != "host_to_fw":
            continue
        if case["message"]["type"] == "enter_bootloader" and not target.lockstep:
            continue  # a real car would really leave for the bootloader
        since = len(link.frames)
        link.send_raw(bytes.fromhex(case["bytes"]))
        _expect(response_to(link, since), case["response"])
        if case["message"]["type"] == "enter_bootloader":
            link.wait_for(sm.Hello, max_s=0.5, since=since)  # the watchdog reset, then on with the list


@pytest.mark.parametrize("case", VECTORS["invalid"], ids=[c["name"] for c in VECTORS["invalid"]])
def test_that_every_invalid_vector_is_refused_and_counted(link: FrameLink, case: dict[str, Any]) -> None:
    before = counters(boot(link))
    since = len(link.frames)
    link.send_raw(bytes.fromhex(case["bytes"]))
    _expect(response_to(link, since, max_s=0.02), case["response"])
    after = counters(next_telemetry(link))
    delta = {k: after[k] - before[k] for k in after}
    assert delta == {k: int(k == case["fw_counter"]) for k in delta}
    since = len(link.frames)
    link.send(sm.Ping(1234))  # and the next valid frame is accepted
    pong = response_to(link, since)
    assert isinstance(pong, sm.Pong) and pong.token == 1234


# ------------------------------------------------------------------ timing
@pytest.mark.parametrize("hz", [10, 50, 100])
def test_that_telemetry_arrives_at_the_configured_rate(link: FrameLink, hz: int) -> None:
    boot(link)
    assert isinstance(command(link, sm.Configure(600, 200, hz)), sm.Ack)
    link.step(0.1)
    since = len(link.frames)
    span = 2.0
    for _ in range(int(span / 0.005)):
        link.step(0.005)
    tel = link.of_type(sm.Telemetry, since)
    rate = len(tel) / span
    assert abs(rate - hz) <= 0.05 * hz + 1 / span, f"{rate} Hz"
    seqs = [r.seq for r in link.frames[since:] if isinstance(r.msg, sm.Telemetry)]
    assert all((b - a) & 0xFF == 1 for a, b in itertools.pairwise(seqs)), "a telemetry frame was lost"


def test_that_a_step_to_300_mmps_settles_fast_without_overshoot(link: FrameLink) -> None:
    boot(link)
    s = drive(link, 300, 300, 1.2)
    for wheel in (0, 1):
        after = window(s, 0.3, 1.2, wheel)
        assert all(abs(v - 0.3) <= 0.05 * 0.3 for v in after), f"wheel {wheel}: {min(after)}..{max(after)}"
        assert max(window(s, 0.0, 1.2, wheel)) < 0.3 * 1.15, "overshoot"
        steady = window(s, 0.6, 1.2, wheel)
        assert abs(sum(steady) / len(steady) - 0.3) <= 0.02 * 0.3


def test_that_wheels_reverse_and_follow_different_speeds(link: FrameLink) -> None:
    boot(link)
    drive(link, 300, 300, 0.6)
    rev = drive(link, -300, -300, 0.8)
    for wheel in (0, 1):
        steady = window(rev, 0.5, 0.8, wheel)
        assert abs(sum(steady) / len(steady) + 0.3) <= 0.02 * 0.3
    diff = drive(link, 200, 400, 0.8)
    for wheel, want in ((0, 0.2), (1, 0.4)):
        steady = window(diff, 0.5, 0.8, wheel)
        assert abs(sum(steady) / len(steady) - want) <= 0.02 * want, f"wheel {wheel}"


@pytest.mark.parametrize("timeout_ms", [50, 200])
def test_that_the_command_watchdog_stops_the_motors(link: FrameLink, target: FirmwareTarget, timeout_ms: int) -> None:
    needs_ground_truth(target)
    boot(link)
    assert isinstance(command(link, sm.Configure(600, timeout_ms, 50)), sm.Ack)
    drive(link, 300, 300, 0.3, repeat_s=0.02)
    gt = link.step(0.001)
    assert gt is not None and gt.pwm != (0, 0)
    link.send(sm.SetWheelSpeeds(300, 300))  # the last command
    t_sent = gt.t_s
    while True:
        gt = link.step(0.0005)
        assert gt is not None
        if gt.pwm == (0, 0):
            break
        assert gt.t_s - t_sent <= (timeout_ms + 2) / 1000, "motors still driven after timeout + 2 ms"
    assert gt.t_s - t_sent >= (timeout_ms - 1) / 1000, "stopped before the timeout"
    link.step(0.05)  # the frame in flight at the trip predates it: look at a later one
    tel = link.of_type(sm.Telemetry)[-1]
    assert tel.status_flags & sm.STATUS_WATCHDOG_TRIPPED and tel.watchdog_trips >= 1
    assert (tel.target_left_mmps, tel.target_right_mmps) == (0, 0)


# ------------------------------------------------------------------ robustness
def test_that_garbage_is_dropped_counted_and_survived(link: FrameLink, target: FirmwareTarget) -> None:
    before = counters(boot(link))
    rng = random.Random(4)
    junk = bytearray(rng.randbytes(10_000))
    good = ps.encode_frame(sm.SetWheelSpeeds(100, 100), 7)
    body = bytearray(ps.cobs.decode(good[:-1]))
    for i in range(20):  # bad CRCs, truncations, oversized frames
        bad = bytearray(body)
        bad[-1] ^= 1 + i
        junk += b"\x00" + ps.cobs.encode(bytes(bad)) + b"\x00"
        junk += good[: 3 + i % 6] + b"\x00"
        junk += bytes([0x41] * (60 + i)) + b"\x00"
    expected = ps.StreamDecoder()
    assert expected.feed(bytes(junk)) == [], "the junk must not contain a valid frame (pick another seed)"
    since = len(link.frames)
    for i in range(0, len(junk), 500):  # as fast as the line allows
        link.send_raw(bytes(junk[i:i + 500]))
        link.step(0.02)
    drain(link)
    link.step(0.01)
    assert not [r for r in link.frames[since:] if isinstance(r.msg, RESPONSES)]
    since = len(link.frames)
    link.send(sm.Ping(77))
    pong = response_to(link, since)
    assert isinstance(pong, sm.Pong) and pong.token == 77
    tel = next_telemetry(link)
    after = counters(tel)
    fw_errors = sum(after[k] - before[k] for k in after if k.startswith("err_"))
    assert fw_errors == expected.error_total, (after, dict(expected.errors))
    assert not tel.status_flags & sm.STATUS_RX_OVERFLOW, "the receive ring overflowed at line rate"
    assert not link.of_type(sm.Hello, 1), "the firmware restarted"
    if link.gt is not None:
        assert link.gt.resets == 0


def test_that_an_out_of_range_command_is_nacked_and_changes_nothing(link: FrameLink) -> None:
    boot(link)
    before = drive(link, 200, 200, 0.5)
    since = len(link.frames)
    seq = link.send(sm.SetWheelSpeeds(900, 0), check=False)
    nack = response_to(link, since)
    assert isinstance(nack, sm.Nack)
    assert (nack.nacked_seq, nack.nacked_type, nack.reason, nack.field_index) == (
        seq, sm.SetWheelSpeeds.ID, sm.NACK_OUT_OF_RANGE, 0)
    tel = next_telemetry(link)
    assert (tel.target_left_mmps, tel.target_right_mmps) == (200, 200)
    if link.gt is not None:
        assert abs(link.gt.speed_mps[0] - before[-1].speed_mps[0]) < 0.02
        assert abs(link.gt.speed_mps[1] - before[-1].speed_mps[1]) < 0.02


# ------------------------------------------------------------------ configure_wheels (0x07)
NOMINAL_WHEELS = sm.ConfigureWheels(sm.DEFAULT_WHEEL_SCALE, sm.DEFAULT_WHEEL_SCALE, sm.DEFAULT_CMD_GAIN,
                                    sm.DEFAULT_CMD_GAIN)


@pytest.mark.parametrize(("values", "field"), [
    ((4999, 10000, 10000, 10000), 0), ((10000, 20001, 10000, 10000), 1), ((10000, 10000, 4999, 10000), 2),
    ((10000, 10000, 10000, 65535), 3), ((0, 65535, 0, 65535), 0)])
def test_that_configure_wheels_out_of_range_is_nacked_naming_the_field_and_changes_nothing(
        link: FrameLink, values: tuple[int, int, int, int], field: int) -> None:
    before = counters(boot(link))
    moving = drive(link, 200, 200, 0.5)
    since = len(link.frames)
    seq = link.send(sm.ConfigureWheels(*values), check=False)
    nack = response_to(link, since)
    assert isinstance(nack, sm.Nack)
    assert (nack.nacked_seq, nack.nacked_type, nack.reason, nack.field_index) == (
        seq, sm.ConfigureWheels.ID, sm.NACK_OUT_OF_RANGE, field)
    still = drive(link, 200, 200, 0.3)
    tel = next_telemetry(link)
    assert not tel.status_flags & sm.STATUS_WHEELS_CALIBRATED
    delta = {k: v - before[k] for k, v in counters(tel).items()}
    assert delta == {k: int(k == "err_range") for k in delta}
    for wheel in (0, 1):  # the wheels go on at the same speed
        assert abs(still[-1].speed_mps[wheel] - moving[-1].speed_mps[wheel]) < 0.02


def test_that_configure_wheels_of_the_wrong_length_is_nacked_and_counted(link: FrameLink) -> None:
    before = counters(boot(link))
    for n, seq in ((7, 40), (9, 41)):
        since = len(link.frames)
        link.send_raw(ps.encode_raw(1, sm.ConfigureWheels.ID, seq, bytes([0x10, 0x27] * 5)[:n]))
        nack = response_to(link, since)
        assert isinstance(nack, sm.Nack) and (nack.nacked_seq, nack.reason) == (seq, sm.NACK_BAD_LENGTH)
    tel = next_telemetry(link)
    assert counters(tel)["err_length"] - before["err_length"] == 2
    assert not tel.status_flags & sm.STATUS_WHEELS_CALIBRATED


def test_that_configure_wheels_makes_the_loop_regulate_and_report_ground_speed(
        link: FrameLink, target: FirmwareTarget) -> None:
    """Left wheel: 10 % more ground per count than nominal; right: 10 % less and a command gain of 1.2.
    The simulated wheels turn at the nominal 16 mm, so their surface speed is the ground speed / scale."""
    needs_ground_truth(target)
    boot(link)
    ack = command(link, sm.ConfigureWheels(11000, 9000, 10000, 12000))
    assert isinstance(ack, sm.Ack) and ack.acked_type == sm.ConfigureWheels.ID
    s = drive(link, 200, 200, 1.2)
    tel = next_telemetry(link)
    want_surface = (0.2 / 1.1, 0.2 * 1.2 / 0.9)
    for wheel in (0, 1):
        steady = window(s, 0.6, 1.2, wheel)
        mean = sum(steady) / len(steady)
        assert abs(mean - want_surface[wheel]) <= 0.02 * want_surface[wheel], f"wheel {wheel}: {mean}"
    assert tel.status_flags & sm.STATUS_WHEELS_CALIBRATED
    assert (tel.target_left_mmps, tel.target_right_mmps) == (200, 200)  # the command as sent
    assert abs(tel.speed_left_mmps - 200) <= 12 and abs(tel.speed_right_mmps - 240) <= 12  # ground mm/s
    assert isinstance(command(link, NOMINAL_WHEELS), sm.Ack)  # and back to the firmware's own units
    s = drive(link, 200, 200, 1.0)
    for wheel in (0, 1):
        steady = window(s, 0.5, 1.0, wheel)
        assert abs(sum(steady) / len(steady) - 0.2) <= 0.02 * 0.2
    assert not next_telemetry(link).status_flags & sm.STATUS_WHEELS_CALIBRATED


# ------------------------------------------------------------------ bootloader
def test_that_enter_bootloader_writes_the_key_and_resets(link: FrameLink, target: FirmwareTarget) -> None:
    needs_ground_truth(target)
    boot(link)
    drive(link, 200, 200, 0.1)
    refused = command(link, sm.EnterBootloader(0xB007))
    assert isinstance(refused, sm.Nack) and refused.reason == sm.NACK_INVALID_STATE, "refused while moving"
    assert isinstance(command(link, sm.Stop()), sm.Ack)
    since = len(link.frames)
    ack = command(link, sm.EnterBootloader(0xB007))
    assert isinstance(ack, sm.Ack) and ack.acked_type == sm.EnterBootloader.ID
    hello = link.wait_for(sm.Hello, max_s=0.5, since=since)
    gt = link.gt
    assert gt is not None
    assert gt.key_writes >= 1, "the Caterina key was not written"
    assert gt.wdt_resets == 1 and gt.resets == 1
    assert hello.reset_cause & WDRF
