"""The simavr target's plumbing, checked with sim_harness/avr/testfw (independent of firmware_zumo)
and, for the load figures and real-time mode, with the real zumo.hex."""

from __future__ import annotations

import math
import struct
from collections.abc import Iterator

import pytest
import serial

from protocol import serial_messages as sm
from sim_harness.link import FrameLink
from sim_harness.simavr import SimavrTarget
from sim_harness.target import TESTFW_HEX, GroundTruth
from sim_harness.vehicle_model import load_vehicle_model


class RawLink:
    """Byte-level lockstep client for testfw's one-letter commands."""

    def __init__(self, target: SimavrTarget) -> None:
        self.t = target
        self.ser = serial.Serial(target.port, 250_000, timeout=5)
        self.written = self.read = 0

    def ask(self, data: bytes, n_reply: int, dt_s: float = 0.002) -> tuple[bytes, GroundTruth]:
        self.ser.write(data)
        self.written += len(data)
        gt = self.t.step(dt_s, host_bytes=self.written)
        reply = self.ser.read(gt.tx_bytes - self.read)
        self.read += len(reply)
        assert len(reply) == n_reply, reply
        return reply, gt


@pytest.fixture
def testfw() -> Iterator[RawLink]:
    with SimavrTarget(TESTFW_HEX) as t:
        link = RawLink(t)
        t.step(0.001)
        yield link
        link.ser.close()


def test_that_uart_bytes_are_bridged_both_ways(testfw: RawLink) -> None:
    data = bytes(range(0x80, 0x100)) * 2  # no testfw command letters
    reply, gt = testfw.ask(data, len(data), dt_s=0.03)
    assert reply == data
    assert gt.rx_bytes == len(data)


def test_that_the_motor_model_follows_vehicle_model_toml(testfw: RawLink) -> None:
    model = load_vehicle_model()
    testfw.ask(b"m" + struct.pack("<hh", 200, -300), 1, dt_s=model.left.time_constant_s)
    gt = testfw.t.ground_truth()
    v_left = 200 / 400 * model.left.free_speed_mps * model.left.gain
    v_right = -300 / 400 * model.right.free_speed_mps * model.right.gain
    assert gt.pwm == (200, -300)
    assert gt.speed_mps[0] == pytest.approx(v_left * (1 - math.exp(-1)), rel=0.03), "63 % after one tau"
    gt = testfw.t.step(0.5)
    assert gt.speed_mps == pytest.approx((v_left, v_right), rel=1e-3)


def test_that_encoder_edges_decode_to_the_true_count(testfw: RawLink) -> None:
    testfw.ask(b"m" + struct.pack("<hh", 380, -250), 1, dt_s=0.6)
    testfw.ask(b"m" + struct.pack("<hh", 0, 0), 1, dt_s=0.4)  # coast to a standstill
    reply, gt = testfw.ask(b"e", 11, dt_s=0.001)
    _, left, right, errors = struct.unpack("<ciiH", reply)
    assert errors == 0
    assert (left, right) == gt.counts
    assert left > 2000 and right < -1300
    per_rev = load_vehicle_model().counts_per_wheel_rev
    assert gt.counts == tuple(math.floor(a / (2 * math.pi) * per_rev) for a in gt.angle_rad)


def test_that_the_battery_reaches_adc6_through_the_divider(testfw: RawLink) -> None:
    reply, _ = testfw.ask(b"a", 3)
    assert struct.unpack("<H", reply[1:])[0] == int(7400 / 2 * 1024 / 5000)
    testfw.t.set_battery_mv(6000)
    reply, _ = testfw.ask(b"a", 3)
    assert struct.unpack("<H", reply[1:])[0] == int(6000 / 2 * 1024 / 5000)


def test_that_the_caterina_key_and_the_watchdog_reset_are_seen(testfw: RawLink) -> None:
    reply, gt = testfw.ask(b"r", 2)
    assert reply == b"r\x01" and gt.resets == 0
    testfw.ask(b"b", 0, dt_s=0.03)  # key, then WDTO_15MS
    raw = testfw.t.ground_truth_raw()
    assert raw["key_writes"] == 1 and raw["key_addr"] == 0x0800
    assert raw["wdt_resets"] == 1 and raw["resets"] == 1
    assert 14e-3 < (raw["last_reset_cycle"] - raw["key_cycle"]) / 16e6 < 20e-3, "reset ~15 ms after the key"
    reply, _ = testfw.ask(b"r", 2)
    assert reply == b"r\x08", "the restarted program sees WDRF"


def test_that_isr_cycles_and_sleep_are_measured(testfw: RawLink) -> None:
    testfw.t.isr_reset()
    testfw.ask(b"m" + struct.pack("<hh", 400, 400), 1, dt_s=0.5)
    st = testfw.t.isr_stats()
    for vec in ("7", "9", "25"):  # INT6, PCINT0, USART1_RX
        v = st["vectors"][vec]
        assert v["n"] > 0 and 0 < v["min"] <= v["mean"] <= v["max"] < 400
    assert st["vectors"]["7"]["n"] == pytest.approx(abs(testfw.t.ground_truth().counts[1]), abs=3)
    assert 0 < st["isr_load"] < st["awake_load"] < 0.5, "testfw sleeps between events"


def test_that_lockstep_runs_are_deterministic() -> None:
    def run() -> tuple[GroundTruth, bytes]:
        with SimavrTarget(TESTFW_HEX) as t:
            link = RawLink(t)
            link.ask(b"m" + struct.pack("<hh", 123, 321), 1, dt_s=0.3)
            reply, gt = link.ask(b"e", 11)
            link.ser.close()
            return gt, reply
    assert run() == run()


def test_that_the_real_firmware_isr_budget_holds_at_full_speed() -> None:
    with SimavrTarget() as t, FrameLink(t) as link:
        link.step(0.01)
        for _ in range(20):  # 0.7 m/s, kept alive inside the watchdog
            link.send(sm.SetWheelSpeeds(700, 700))
            link.step(0.05)
        t.isr_reset()
        for _ in range(20):
            link.send(sm.SetWheelSpeeds(700, 700))
            link.step(0.05)
        st = t.isr_stats()
        gt = link.gt
    assert gt is not None and min(gt.speed_mps) > 0.6
    for v in st["vectors"].values():
        assert v["max"] < 8000, "an ISR longer than one 0.5 ms tick"
    assert st["isr_load"] < 0.25
    print(f"\nzumo.hex at {gt.speed_mps} m/s: ISR load {st['isr_load']:.3%}, awake {st['awake_load']:.1%}, "
          f"vectors {st['vectors']}")
