"""A minimal firmware double on a pseudo-terminal for link tests (answers hello/configure/commands/ping)."""

from __future__ import annotations

import contextlib
import os
import select
import threading
import tty
from dataclasses import dataclass, field

from protocol.serial import StreamDecoder, encode_frame
from protocol.serial_messages import (
    NACK_OUT_OF_RANGE,
    Ack,
    Configure,
    Hello,
    Nack,
    Ping,
    Pong,
    RequestHello,
    SetWheelSpeeds,
    Stop,
    Telemetry,
)


@dataclass
class FakeFirmware:
    protocol_version: int = 1  # what Hello says
    frame_version: int = 1  # what every frame header says
    nack_wheels: bool = False
    silent: bool = False  # receive but never answer commands
    received: list = field(default_factory=list)
    fw_time_ms: int = 0

    def start(self) -> str:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self._stop = threading.Event()
        self._got = threading.Condition()
        self._tseq = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self.port

    def unplug(self) -> None:
        self._stop.set()
        self._thread.join()
        os.close(self.master)
        os.close(self.slave)

    def _send(self, msg: object, seq: int = 0) -> None:
        with contextlib.suppress(OSError):
            os.write(self.master, encode_frame(msg, seq, version=self.frame_version))

    def send_telemetry(self, fw_time_ms: int, left_mmps: int = 0, right_mmps: int = 0) -> None:
        self.fw_time_ms = fw_time_ms
        self._tseq = (self._tseq + 1) & 0xFF
        self._send(Telemetry(fw_time_ms=fw_time_ms, speed_left_mmps=left_mmps, speed_right_mmps=right_mmps,
                             battery_mv=7400), self._tseq)

    def wait_received(self, cls: type, timeout_s: float = 2.0) -> object:
        with self._got:
            ok = self._got.wait_for(lambda: any(isinstance(m, cls) for m in self.received), timeout_s)
        assert ok, f"the firmware never received a {cls.__name__}"
        return next(m for m in self.received if isinstance(m, cls))

    def _run(self) -> None:
        dec = StreamDecoder()
        while not self._stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.02)
            if not r:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                continue
            for d in dec.feed(data):
                with self._got:
                    self.received.append(d.msg)
                    self._got.notify_all()
                if self.silent:
                    continue
                m = d.msg
                if isinstance(m, RequestHello):
                    self._send(Hello(self.protocol_version, 1, 2, 3, 0xABCD, 1))
                elif isinstance(m, Ping):
                    self._send(Pong(m.token, self.fw_time_ms))
                elif isinstance(m, SetWheelSpeeds) and self.nack_wheels:
                    self._send(Nack(d.seq, m.ID, NACK_OUT_OF_RANGE, 0))
                elif isinstance(m, SetWheelSpeeds | Stop | Configure):
                    self._send(Ack(d.seq, m.ID))
