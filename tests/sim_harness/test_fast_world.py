"""The in-process engine's world and serial lines in C: the same numbers and the same frames as
the per-car Python they replace (avr/world.c, avr/host_rx.c, FleetStepper, HostLines)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import serial as ps
from protocol import serial_messages as sm
from sim_harness.firmware import EmulatedFirmware, HostLines
from sim_harness.stepper import FleetStepper
from sim_harness.vehicle_model import load_vehicle_model
from sim_harness.world import Battery, BatteryParams, Body, MocapParams, VirtualMocap


def test_that_the_world_step_in_c_is_the_per_car_loop_bit_for_bit_also_where_headings_cross_pi() -> None:
    """FleetStepper (firmware, bodies, batteries in one C call, the host's bytes fed in one call)
    against each car's emulator, Body.integrate and Battery.step substep by substep; two of the cars
    turn across +-pi (world.py wraps those with numpy's arctan2: the stepper must too)."""
    track_m, substeps, n = load_vehicle_model().track_m, 20, 4
    starts = [(0.0, 0.0, math.pi - 0.02), (0.3, 0.1, -math.pi + 0.02), (-0.2, 0.4, 0.5), (0.1, -0.3, 0.0)]
    wheels = [(150, 260), (260, 150), (200, 200), (-120, 180)]  # left, right in mm/s: turning left, right, ...

    def world() -> tuple[list[EmulatedFirmware], list[Body], list[Battery], VirtualMocap]:
        fws = [EmulatedFirmware(pty=False) for _ in range(n)]
        for fw in fws:
            fw.start()
        return (fws, [Body(*s) for s in starts], [Battery(BatteryParams.load()) for _ in range(n)],
                VirtualMocap(MocapParams(), np.random.default_rng(7)))

    fws_a, bodies_a, bat_a, mocap_a = world()
    fws_b, bodies_b, bat_b, mocap_b = world()
    stepper = FleetStepper(fws_a, bodies_a, bat_a, track_m, 0.001)
    signs = set()
    try:
        for step in range(40):
            host = [(ps.encode_frame(sm.RequestHello(), 1) if step == 0 else b"")
                    + ps.encode_frame(sm.SetWheelSpeeds(*wheels[k]), 2 + step) for k in range(n)]
            outputs = stepper.step(step * 0.02, substeps, mocap_a, host_bytes=host)
            expected = []
            for fw, data in zip(fws_b, host, strict=True):
                fw.feed(data)
            for k in range(substeps):
                for fw, body, bat in zip(fws_b, bodies_b, bat_b, strict=True):
                    gt = fw.step(0.001)
                    body.integrate(gt.speed_mps[0], gt.speed_mps[1], track_m, 0.001)
                    bat.step(gt.pwm, gt.speed_mps, 0.001)
                mocap_b.capture(step * 0.02 + (k + 1) * 0.001, bodies_b)
            for fw, bat in zip(fws_b, bat_b, strict=True):
                fw.set_battery_mv(bat.voltage_mv)
                expected.append(bytes(fw._pending))
                fw._pending.clear()
            assert outputs == expected
            assert bodies_a == bodies_b
            assert [(b.drawn_mah, b.current_a) for b in bat_a] == [(b.drawn_mah, b.current_a) for b in bat_b]
            assert mocap_a.deliver(step * 0.02) == mocap_b.deliver(step * 0.02)
            assert [fw.ground_truth().battery_mv for fw in fws_a] == [fw.ground_truth().battery_mv for fw in fws_b]
            signs.update((k, math.copysign(1.0, b.yaw_rad)) for k, b in enumerate(bodies_a[:2]))
        assert signs == {(0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)}  # both crossed pi
        assert all(abs(b.yaw_rad) <= math.pi for b in bodies_a) and bodies_a[2].odometer_m > 0.05
        assert [fw.rx_total for fw in fws_a] == [fw.rx_total for fw in fws_b] != [0] * n
    finally:
        for fw in fws_a + fws_b:
            fw.stop()


def _telemetry(draw: st.DrawFn) -> sm.Telemetry:
    return sm.Telemetry(*(draw(st.integers(f.min, f.max)) for f in sm.Telemetry.FIELDS))


@st.composite
def _line(draw: st.DrawFn) -> bytes:
    """What a firmware might put on its line: frames of every reply, bad ones, garbage, idle, too long."""
    items = []
    for _ in range(draw(st.integers(0, 12))):
        kind = draw(st.sampled_from(["telemetry", "telemetry", "ack", "hello", "pong", "flip", "range", "garbage",
                                     "idle", "oversize", "version"]))
        seq = draw(st.integers(0, 255))
        if kind == "telemetry":
            items.append(ps.encode_frame(_telemetry(draw), seq))
        elif kind == "ack":
            items.append(ps.encode_frame(sm.Ack(seq, draw(st.integers(0, 255))), seq))
        elif kind == "hello":
            items.append(ps.encode_frame(sm.Hello(1, 0, 3, 1, 0xDEADBEEF, 2), seq))
        elif kind == "pong":
            items.append(ps.encode_frame(sm.Pong(7, 9), seq))
        elif kind == "flip":  # a telemetry with one bit flipped before COBS: the CRC must catch it
            body = bytearray(bytes((1, sm.Telemetry.ID, seq)) + ps.encode_payload(_telemetry(draw)))
            body += struct.pack("<H", ps.crc16_ccitt_false(bytes(body)))
            bit = draw(st.integers(0, 8 * len(body) - 1))
            body[bit // 8] ^= 1 << (bit % 8)
            items.append(ps.cobs.encode(bytes(body)) + b"\x00")
        elif kind == "range":  # a telemetry whose pwm is out of its range, with a good CRC
            t = _telemetry(draw)
            items.append(ps.encode_frame(sm.Telemetry(*[getattr(t, f.name) if f.name != "pwm_left" else 401
                                                        for f in sm.Telemetry.FIELDS]), seq, check=False))
        elif kind == "version":
            items.append(ps.encode_raw(2, sm.Telemetry.ID, seq, ps.encode_payload(_telemetry(draw))))
        elif kind == "garbage":
            items.append(draw(st.binary(max_size=30)))
        elif kind == "idle":
            items.append(b"\x00")
        else:
            items.append(b"\x41" * draw(st.integers(50, 130)))
    return b"".join(items)


@settings(max_examples=300, deadline=None)
@given(_line(), st.lists(st.integers(0, 80), max_size=12), st.lists(st.booleans(), min_size=1, max_size=12))
def test_that_the_host_lines_take_the_frames_the_python_decoder_would_take(line: bytes, cuts: list[int],
                                                                           take_ack: list[bool]) -> None:
    """Chunk by chunk (a step's bytes), HostLines + a StreamDecoder on what it hands on give what a
    StreamDecoder alone gives: the same other messages in order, the same newest telemetry, the same
    error counts, and every frame counted once."""
    chunks, pos = [], 0
    for cut in cuts:
        chunks.append(line[pos:pos + cut])
        pos += cut
    chunks.append(line[pos:])
    alone, after = ps.StreamDecoder(), ps.StreamDecoder()
    lines = HostLines(1, stride=2048)
    newest_alone = newest_after = None
    taken_total = 0
    for k, chunk in enumerate(chunks):
        acks = take_ack[k % len(take_ack)]
        want = [d.msg for d in alone.feed(chunk)]
        ((rest, tel, taken),) = lines.split_bytes([chunk], [acks])
        got = [d.msg for d in after.feed(rest)]
        taken_total += taken
        for m in want:
            if isinstance(m, sm.Telemetry):
                newest_alone = m
        for m in got:
            if isinstance(m, sm.Telemetry):
                newest_after = m
        if tel is not None:
            newest_after = ps.message_from_wire_values(sm.Telemetry, tel)
        assert newest_after == newest_alone
        others = [m for m in want if not isinstance(m, sm.Telemetry) and not (acks and isinstance(m, sm.Ack))]
        assert [m for m in got if not isinstance(m, sm.Telemetry)] == others
        assert not any(isinstance(m, sm.Telemetry) for m in got[1:])  # only a frame begun earlier comes through
        assert after.errors == alone.errors
        assert after.frames_ok + taken_total == alone.frames_ok


def test_that_the_host_lines_hold_a_frame_split_across_steps_and_take_it_whole() -> None:
    tel = sm.Telemetry(*(max(f.min, min(f.max, 1000 + k)) for k, f in enumerate(sm.Telemetry.FIELDS)))
    frame = ps.encode_frame(tel, 9) + ps.encode_frame(sm.Ack(3, 1), 3)
    lines = HostLines(2, stride=128)
    first = lines.split_bytes([frame[:20], frame[:20]], [True, False])
    assert first == [(b"", None, 0), (b"", None, 0)]  # held: nothing for the decoders yet
    second = lines.split_bytes([frame[20:], frame[20:]], [True, False])
    assert second[0] == (b"", list(ps.decode_frame(frame[:frame.index(0) + 1]).msg.__dict__.values()), 2)
    assert second[1][0] == ps.encode_frame(sm.Ack(3, 1), 3) and second[1][2] == 1  # the ack for the decoder
    with pytest.raises(ValueError, match="one chunk"):
        lines.split_bytes([b"\x00" * 129, b""], [True, True])


@settings(max_examples=300)
@given(st.lists(st.one_of(st.binary(max_size=70), st.just(ps.encode_frame(sm.Ping(3), 1)),
                          st.just(b"\x41" * 60)), max_size=8))
def test_that_whole_frames_fed_at_once_decode_as_fed_byte_by_byte(parts: list[bytes]) -> None:
    data = b"\x00".join(parts) + b"\x00"
    whole, bytewise = ps.StreamDecoder(), ps.StreamDecoder()
    got_whole = whole.feed(data)
    got_bytes = [d for k in range(len(data)) for d in bytewise.feed(data[k:k + 1])]
    assert got_whole == got_bytes
    assert whole.errors == bytewise.errors and whole.frames_ok == bytewise.frames_ok
    assert type(whole.last_error) is type(bytewise.last_error)


def test_that_a_message_from_wire_values_is_the_decoded_one_and_checked() -> None:
    tel = sm.Telemetry(*(max(f.min, min(f.max, 7 * k - 20)) for k, f in enumerate(sm.Telemetry.FIELDS)))
    values = list(struct.unpack(sm.Telemetry.STRUCT, ps.encode_payload(tel)))
    assert ps.message_from_wire_values(sm.Telemetry, values) == tel == ps.decode_frame(ps.encode_frame(tel, 1)).msg
    values[8] = 401  # pwm_right
    with pytest.raises(ps.ValueOutOfRange) as err:
        ps.message_from_wire_values(sm.Telemetry, values)
    assert err.value.field == "pwm_right" and err.value.field_index == 8
    with pytest.raises(ps.BadLength):
        ps.message_from_wire_values(sm.Telemetry, values[:-1])


def test_that_the_captures_of_a_step_are_its_frames() -> None:
    a, b = (VirtualMocap(MocapParams(noise_yaw_rad=0.05), np.random.default_rng(4)) for _ in range(2))
    poses = np.array([[0.1, 0.2, math.pi - 0.01], [-0.3, 0.4, -math.pi + 0.01], [1.0, 2.0, 0.5]])
    for k in range(30):
        a.capture_array(k * 0.001, poses + 0.001 * k)
        b.capture_poses(k * 0.001, *(poses + 0.001 * k).T.tolist())
    frames = a.deliver(0.02)
    captures = b.deliver_captures(0.02)
    assert len(captures) == 2 and len(frames) == 6  # 100 Hz, 5 ms latency
    assert frames == [(i, tc, *row) for tc, rows in captures for i, row in enumerate(rows)]
    assert all(abs(f.yaw_rad) <= math.pi for f in frames)
    assert a.deliver(0.02) == [] and b.deliver_captures(0.02) == []
