"""``FrameLink``: a host-side protocol client over the target's serial port, synchronised to steps.

It writes frames with pyserial (the same way pi_runtime does), counts the bytes it wrote so a
lockstep target waits for them, and after each step reads exactly the bytes the firmware sent, so
tests see every frame of a step without sleeping. Against a real car (not lockstep) ``step``
waits dt_s of wall time while reading.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, TypeVar

import serial

from protocol import serial as ps
from sim_harness.target import FirmwareTarget, GroundTruth, TargetError

BAUD = 250_000
M = TypeVar("M")


@dataclass(frozen=True)
class Received:
    """A decoded frame and the simulated (or wall) time of the end of the step it arrived in."""

    t_s: float
    msg: Any
    seq: int


class FrameLink:
    """Frames in and out of one target, plus the decoder's error counts for what came back."""

    def __init__(self, target: FirmwareTarget, *, read_timeout_s: float = 5.0) -> None:
        self.target = target
        self.ser = serial.Serial(target.port, BAUD, timeout=0)
        self.written = 0
        self.read_total = 0
        self.decoder = ps.StreamDecoder()
        self.frames: list[Received] = []
        self.read_timeout_s = read_timeout_s
        self.gt: GroundTruth | None = None
        self._seq = 0
        self._t0 = time.monotonic()

    def close(self) -> None:
        self.ser.close()

    def __enter__(self) -> FrameLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFF
        return self._seq

    def send(self, msg: Any, seq: int | None = None, *, check: bool = True) -> int:
        """Encode and write one message; returns the sequence number used."""
        seq = self.next_seq() if seq is None else seq
        self.send_raw(ps.encode_frame(msg, seq, check=check))
        return seq

    def send_raw(self, data: bytes) -> None:
        self.ser.write(data)
        self.ser.flush()
        self.written += len(data)

    def step(self, dt_s: float) -> GroundTruth | None:
        """Advance the target by dt_s and collect every frame it sent meanwhile."""
        if not self.target.lockstep:
            end = time.monotonic() + dt_s
            while (left := end - time.monotonic()) > 0:
                self.ser.timeout = min(left, 0.05)
                self._decode(self.ser.read(4096), time.monotonic() - self._t0)
            return None
        gt = self.target.step(dt_s, host_bytes=self.written)
        deadline = time.monotonic() + self.read_timeout_s
        while self.read_total < gt.tx_bytes:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TargetError(f"read {self.read_total} of the {gt.tx_bytes} bytes the firmware sent")
            self.ser.timeout = left
            self._decode(self.ser.read(gt.tx_bytes - self.read_total), gt.t_s)
        self.gt = gt
        return gt

    def _decode(self, data: bytes, t_s: float) -> None:
        self.read_total += len(data)
        for d in self.decoder.feed(data):
            self.frames.append(Received(t_s, d.msg, d.seq))

    def of_type(self, cls: type[M], since: int = 0) -> list[M]:
        """Messages of one type received since frame index ``since``."""
        return [r.msg for r in self.frames[since:] if isinstance(r.msg, cls)]

    def wait_for(self, cls: type[M], *, step_s: float = 0.002, max_s: float = 1.0, since: int | None = None) -> M:
        """Step until a message of type cls arrives (after frame index ``since``, default: now)."""
        start = len(self.frames) if since is None else since
        waited = 0.0
        while True:
            found = self.of_type(cls, start)
            if found:
                return found[0]
            if waited >= max_s:
                raise TargetError(f"no {cls.__name__} within {max_s} s")
            self.step(step_s)
            waited += step_s
