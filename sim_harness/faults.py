"""Faults injected into a full-stack run (``udssc sim merge --fault SPEC``), and what they did.

A spec is a kind and ``key=value`` settings, times in simulated seconds::

    serial-errors,car=m1,rate=1e-3          every byte of m1's serial link, both ways, has this
                                            probability of one flipped bit (the whole run)
    mocap-loss,car=m2,at=8,for=0.2          motion capture does not see m2 for 0.2 s from t = 8 s
    kill-car,car=m3,at=8,down=1             SIGKILL m3's process at t = 8 s; restart it 1 s later (as
                                            systemd would); it re-handshakes with its firmware and rejoins
    kill-mainframe,at=10                    SIGKILL the mainframe (it is the router) at t = 10 s and
                                            restart it at once; every session reconnects
    zenoh-stall,car=m1,at=8,for=0.5         m1's Zenoh link (a TCP proxy between it and the router) moves
                                            no byte for 0.5 s, then delivers what waited
    zenoh-cut,car=m1,at=8,for=3             m1's Zenoh link is cut for 3 s (connections closed, new ones
                                            refused); its session reconnects by itself
    freeze-car,car=m1,at=5                  SIGSTOP m1's process (a hung car: alive but silent); the
                                            run must end after --participant-timeout, naming it

While a car is down (or its link stalled or cut) the lockstep steps on without it (its
firmware's watchdog stops its wheels); while the mainframe is down no step can complete, so
simulated time waits for it. Outcomes go into the report's ``faults`` list: when each fault
began and ended and when its car was running again (``recovered_s``).
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import select
import threading
import tty
from dataclasses import dataclass, field

FAULT_KINDS = ("serial-errors", "mocap-loss", "kill-car", "kill-mainframe", "zenoh-stall", "zenoh-cut",
               "freeze-car")
_SETTINGS = {
    "serial-errors": {"car": str, "rate": float},
    "mocap-loss": {"car": str, "at": float, "for": float},
    "kill-car": {"car": str, "at": float, "down": float},
    "kill-mainframe": {"at": float},
    "zenoh-stall": {"car": str, "at": float, "for": float},
    "zenoh-cut": {"car": str, "at": float, "for": float},
    "freeze-car": {"car": str, "at": float},
}
_REQUIRED = {"serial-errors": ("car", "rate"), "mocap-loss": ("car", "at", "for"), "kill-car": ("car", "at"),
             "kill-mainframe": ("at",), "zenoh-stall": ("car", "at", "for"), "zenoh-cut": ("car", "at", "for"),
             "freeze-car": ("car", "at")}


class FaultError(ValueError):
    """A fault spec that cannot be run; the message names the spec and the setting."""


@dataclass(frozen=True)
class Fault:
    kind: str
    car: str = ""
    at_s: float = 0.0
    duration_s: float = 0.0  # mocap-loss, zenoh-stall/cut: for how long; kill-car: down time before the restart
    rate: float = 0.0  # serial-errors: bit flips per byte

    @property
    def spec(self) -> str:
        parts = [self.kind]
        if self.car:
            parts.append(f"car={self.car}")
        if self.kind == "serial-errors":
            parts.append(f"rate={self.rate:g}")
        else:
            parts.append(f"at={self.at_s:g}")
        if self.kind in ("mocap-loss", "zenoh-stall", "zenoh-cut"):
            parts.append(f"for={self.duration_s:g}")
        if self.kind == "kill-car":
            parts.append(f"down={self.duration_s:g}")
        return ",".join(parts)


def parse_fault(text: str) -> Fault:
    """``kind,key=value,...`` -> Fault; raises FaultError naming what is wrong."""
    kind, *items = [p.strip() for p in text.split(",") if p.strip()] or [""]
    if kind not in _SETTINGS:
        raise FaultError(f"fault {text!r}: unknown kind {kind!r} (known: {', '.join(FAULT_KINDS)})")
    allowed = _SETTINGS[kind]
    values: dict[str, object] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or key not in allowed:
            raise FaultError(f"fault {text!r}: {item!r} is not one of {', '.join(f'{k}=' for k in allowed)}")
        if allowed[key] is float:
            try:
                value = float(raw)
            except ValueError:
                raise FaultError(f"fault {text!r}: {key} must be a number, got {raw!r}") from None
            if not math.isfinite(value) or value < 0:
                raise FaultError(f"fault {text!r}: {key} must be a finite number >= 0, got {raw!r}")
            values[key] = value
        else:
            values[key] = raw
    missing = [k for k in _REQUIRED[kind] if k not in values]
    if missing:
        raise FaultError(f"fault {text!r}: missing {', '.join(f'{k}=' for k in missing)}")
    rate = float(values.get("rate", 0.0))  # type: ignore[arg-type]
    if kind == "serial-errors" and not 0 < rate <= 0.1:
        raise FaultError(f"fault {text!r}: rate must be in (0, 0.1] errors per byte, got {rate:g}")
    duration = float(values.get("for", values.get("down", 1.0 if kind == "kill-car" else 0.0)))  # type: ignore[arg-type]
    return Fault(kind, str(values.get("car", "")), float(values.get("at", 0.0)), duration, rate)  # type: ignore[arg-type]


def check_faults(faults: list[Fault], car_ids: set[str]) -> None:
    """Every fault names a car of the scenario (FaultError otherwise)."""
    for f in faults:
        if f.kind != "kill-mainframe" and f.car not in car_ids:
            known = ", ".join(sorted(car_ids))
            raise FaultError(f"fault {f.spec!r}: the scenario has no car {f.car!r} (cars: {known})")


@dataclass
class FaultOutcome:
    """What one fault did in a run (the report's ``faults`` entries)."""

    spec: str
    began_s: float | None = None
    ended_s: float | None = None
    recovered_s: float | None = None  # the car (every car, for the mainframe) running again
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        def r(v: float | None) -> float | None:
            return None if v is None else round(v, 3)

        return {"spec": self.spec, "began_s": r(self.began_s), "ended_s": r(self.ended_s),
                "recovered_s": r(self.recovered_s),
                "recovery_time_s": r(None if self.recovered_s is None or self.ended_s is None
                                     else self.recovered_s - self.ended_s),
                "notes": self.notes}


class NoisyLine:
    """A serial line with bit errors between a car and its firmware target: a pseudo-terminal for
    the car on one side, the target's port on the other, each byte flipped in one random bit
    with probability ``rate`` in both directions. It never drops or adds a byte, so the lockstep's
    byte counting still holds."""

    def __init__(self, target_port: str, rate: float, seed: int) -> None:
        self.rate = rate
        self._rng = random.Random(seed)
        self._master, slave = os.openpty()
        tty.setraw(slave)
        self._slave = slave
        self.port = os.ttyname(slave)
        self._target = os.open(target_port, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self._target)
        self._stop = threading.Event()
        self.flipped = 0
        self.bytes = 0
        self._thread = threading.Thread(target=self._run, name="noisy-line", daemon=True)
        self._thread.start()

    def _corrupt(self, data: bytes) -> bytes:
        out = bytearray(data)
        for i in range(len(out)):
            if self._rng.random() < self.rate:
                out[i] ^= 1 << self._rng.randrange(8)
                self.flipped += 1
        self.bytes += len(out)
        return bytes(out)

    def _run(self) -> None:
        ends = {self._master: self._target, self._target: self._master}
        while not self._stop.is_set():
            ready, _, _ = select.select(list(ends), [], [], 0.05)
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue  # the car has not opened its side yet (EIO on a pty master)
                out = self._corrupt(data) if data else b""
                while out:
                    out = out[os.write(ends[fd], out):]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for fd in (self._master, self._slave, self._target):
            with contextlib.suppress(OSError):
                os.close(fd)
