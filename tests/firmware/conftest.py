"""Fixtures for the firmware host tests: build the core with make, load it with ctypes.

The core (firmware_zumo/core) is built twice by ``make -C firmware_zumo host``: as
``libzumo_core.so`` (no sanitizers, loaded here with ctypes) and into the sanitized C test
runner ``test_core`` (tests/firmware/c), whose tests are collected one by one.
"""

from __future__ import annotations

import ctypes
import functools
import subprocess
from pathlib import Path

import pytest

from protocol import serial

REPO = Path(__file__).resolve().parents[2]
FIRMWARE = REPO / "firmware_zumo"
HOST_BUILD = FIRMWARE / "build" / "host"
TICK_HZ = 2000


@functools.cache
def build_host() -> Path:
    subprocess.run(["make", "-s", "-C", str(FIRMWARE), "host"], check=True)
    return HOST_BUILD


def c_test_names() -> list[str]:
    runner = build_host() / "test_core"
    out = subprocess.run([str(runner), "--list"], check=True, capture_output=True, text=True).stdout
    return out.split()


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "c_test_name" in metafunc.fixturenames:
        metafunc.parametrize("c_test_name", c_test_names())


@functools.cache
def load_lib() -> ctypes.CDLL:
    lib = ctypes.CDLL(str(build_host() / "libzumo_core.so"))
    p = ctypes.c_void_p
    lib.zumo_core_state_size.restype = ctypes.c_uint16
    lib.zumo_core_state_size.argtypes = []
    lib.zumo_core_init.argtypes = [p, ctypes.c_uint8, ctypes.c_uint32]
    lib.zumo_core_init.restype = None
    lib.zumo_core_rx_byte.argtypes = [p, ctypes.c_uint8]
    lib.zumo_core_rx_byte.restype = None
    lib.zumo_core_note_rx_overflow.argtypes = [p]
    lib.zumo_core_note_rx_overflow.restype = None
    lib.zumo_core_tick.argtypes = [p, ctypes.c_int32, ctypes.c_int32, ctypes.c_uint16, ctypes.c_uint16]
    lib.zumo_core_tick.restype = None
    lib.zumo_core_tx_pop.argtypes = [p, ctypes.POINTER(ctypes.c_uint8), ctypes.c_uint16]
    lib.zumo_core_tx_pop.restype = ctypes.c_uint16
    lib.zumo_core_pwm.argtypes = [p, ctypes.POINTER(ctypes.c_int16), ctypes.POINTER(ctypes.c_int16)]
    lib.zumo_core_pwm.restype = None
    lib.zumo_core_bootloader_requested.argtypes = [p]
    lib.zumo_core_bootloader_requested.restype = ctypes.c_uint8
    lib.zumo_core_time_ms.argtypes = [p]
    lib.zumo_core_time_ms.restype = ctypes.c_uint32
    lib.frame_encode.argtypes = [
        ctypes.c_uint8,
        ctypes.c_uint8,
        ctypes.c_char_p,
        ctypes.c_uint8,
        ctypes.POINTER(ctypes.c_uint8),
    ]
    lib.frame_encode.restype = ctypes.c_uint8
    return lib


class Core:
    """One firmware core instance in host memory, driven tick by tick."""

    def __init__(self, reset_cause: int = 0, build_id: int = 0) -> None:
        self.lib = load_lib()
        self._mem = ctypes.create_string_buffer(self.lib.zumo_core_state_size())
        self.z = ctypes.cast(self._mem, ctypes.c_void_p)
        self.lib.zumo_core_init(self.z, reset_cause, build_id)
        self.enc_left = 0
        self.enc_right = 0
        self.battery_mv = 7400
        self.encoder_errors = 0

    def send(self, data: bytes) -> None:
        for b in data:
            self.lib.zumo_core_rx_byte(self.z, b)

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.lib.zumo_core_tick(self.z, self.enc_left, self.enc_right, self.battery_mv, self.encoder_errors)

    def pop(self) -> bytes:
        buf = (ctypes.c_uint8 * 256)()
        out = bytearray()
        while n := self.lib.zumo_core_tx_pop(self.z, buf, 256):
            out += bytes(buf[:n])
        return bytes(out)

    def frames(self) -> list[serial.Decoded]:
        dec = serial.StreamDecoder()
        got = dec.feed(self.pop())
        assert dec.error_total == 0, dec.errors
        return got

    def pwm(self) -> tuple[int, int]:
        left, right = ctypes.c_int16(), ctypes.c_int16()
        self.lib.zumo_core_pwm(self.z, ctypes.byref(left), ctypes.byref(right))
        return left.value, right.value

    def time_ms(self) -> int:
        return self.lib.zumo_core_time_ms(self.z)

    def bootloader_requested(self) -> bool:
        return bool(self.lib.zumo_core_bootloader_requested(self.z))

    def next_telemetry(self, max_ticks: int = 4000):
        """Tick until a telemetry frame comes out; returns its message."""
        for _ in range(max_ticks):
            self.tick()
            for d in self.frames():
                if d.msg.NAME == "telemetry":
                    return d.msg
        raise AssertionError(f"no telemetry within {max_ticks} ticks")


@pytest.fixture(scope="session")
def host_build() -> Path:
    return build_host()


@pytest.fixture(scope="session")
def core_lib() -> ctypes.CDLL:
    """libzumo_core.so with its argument types declared."""
    return load_lib()


@pytest.fixture
def make_core():
    """Factory: ``make_core(reset_cause=..., build_id=...)`` -> a fresh Core (hello still queued)."""
    return Core


@pytest.fixture
def core() -> Core:
    c = Core(reset_cause=1, build_id=0xDEADBEEF)
    c.pop()  # the boot hello
    return c
