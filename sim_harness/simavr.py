"""``SimavrTarget``: the real ``zumo.hex`` running in simavr (sim_harness/avr/build/zumo_sim).

The C program bridges USART1 to a pseudo-terminal and models motors, encoders and battery; this
wrapper starts it, speaks its stdin/stdout side channel and stops it. It builds nothing: run
``make -C sim_harness/avr`` (and ``make -C firmware_zumo``) first.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import threading
from pathlib import Path
from types import TracebackType
from typing import Any

from sim_harness.target import TESTFW_HEX, ZUMO_HEX, ZUMO_SIM, GroundTruth, TargetError
from sim_harness.vehicle_model import VehicleModel, load_vehicle_model

__all__ = ["TESTFW_HEX", "ZUMO_HEX", "IsrStats", "SimavrTarget"]

IsrStats = dict[str, Any]


def _gt(d: dict[str, Any]) -> GroundTruth:
    return GroundTruth(
        t_s=d["cycle"] / 16e6,
        angle_rad=(d["angle_l"], d["angle_r"]),
        speed_mps=(d["speed_l"], d["speed_r"]),
        pwm=(d["pwm_l"], d["pwm_r"]),
        counts=(d["count_l"], d["count_r"]),
        rx_bytes=d["rx_fed"],
        tx_bytes=d["tx_bytes"],
        resets=d["resets"],
        wdt_resets=d["wdt_resets"],
        key_writes=d["key_writes"],
        battery_mv=d["battery_mv"],
    )


class SimavrTarget:
    """One simulated car running a .hex; lockstep (default) or real time."""

    def __init__(
        self,
        hex_path: Path | str = ZUMO_HEX,
        *,
        realtime: bool = False,
        model: VehicleModel | None = None,
        binary: Path | str = ZUMO_SIM,
        link: Path | str | None = None,
    ) -> None:
        self.hex_path = Path(hex_path)
        self.binary = Path(binary)
        self.realtime = realtime
        self.model = model or load_vehicle_model()
        self.link = Path(link) if link else None
        self._proc: subprocess.Popen[str] | None = None
        self._port = ""
        self._lock = threading.Lock()
        self._log = tempfile.NamedTemporaryFile(prefix="zumo_sim-", suffix=".log", delete=False)  # noqa: SIM115
        self.last: dict[str, Any] = {}

    # -------------------------------------------------------------- lifecycle
    def start(self) -> str:
        """Start the simulator; returns the pseudo-terminal path of USART1."""
        for path, hint in ((self.binary, "make -C sim_harness/avr"), (self.hex_path, "make -C firmware_zumo")):
            if not path.exists():
                raise FileNotFoundError(f"{path} does not exist: run `{hint}`")
        cmd = [str(self.binary), "--hex", str(self.hex_path), "--mode", "realtime" if self.realtime else "lockstep"]
        cmd += self.model.sim_args()
        if self.link:
            cmd += ["--link", str(self.link)]
        self._proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True, bufsize=1
        )
        ready = self._read()
        if ready.get("event") != "ready":
            raise TargetError(f"zumo_sim did not start: {ready}")
        self._port = ready["pty"]
        return self._port

    def stop(self) -> None:
        """Ask the simulator to quit; kill it if it does not."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            if proc.poll() is None and proc.stdin:
                proc.stdin.write("quit\n")
                proc.stdin.flush()
            proc.wait(timeout=5)
        except (BrokenPipeError, OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
        for f in (proc.stdin, proc.stdout):
            if f:
                f.close()
        self._log.close()

    def __enter__(self) -> SimavrTarget:
        self.start()
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()

    # -------------------------------------------------------------- target API
    @property
    def port(self) -> str:
        return self._port

    @property
    def lockstep(self) -> bool:
        return not self.realtime

    @property
    def log_path(self) -> str:
        """simavr's and zumo_sim's diagnostics (stderr)."""
        return self._log.name

    def step(self, dt_s: float, *, host_bytes: int | None = None) -> GroundTruth:
        """Run dt_s of simulated time (lockstep only), once host_bytes bytes from the host arrived."""
        us = dt_s * 1e6
        cmd = f"step {us:.3f}" + ("" if host_bytes is None else f" {host_bytes}")
        return _gt(self._call(cmd))

    def ground_truth(self) -> GroundTruth:
        return _gt(self._call("gt"))

    def ground_truth_raw(self) -> dict[str, Any]:
        """Everything zumo_sim reports (also the cycles of the last reset and the key write)."""
        return self._call("gt")

    def isr_stats(self) -> IsrStats:
        """Per-vector ISR cycles (n/min/mean/max) and CPU load since start or isr_reset()."""
        return self._call("isr")

    def isr_reset(self) -> None:
        self._call("isr_reset")

    def set_battery_mv(self, mv: float) -> None:
        self._call(f"battery {mv}")

    # -------------------------------------------------------------- side channel
    def _read(self) -> dict[str, Any]:
        assert self._proc and self._proc.stdout
        line = self._proc.stdout.readline()
        if not line:
            raise TargetError(f"zumo_sim exited ({self._proc.poll()}); log: {self._tail_log()}")
        return json.loads(line)

    def _call(self, cmd: str) -> dict[str, Any]:
        with self._lock:
            if self._proc is None or self._proc.stdin is None:
                raise TargetError("zumo_sim is not running")
            try:
                self._proc.stdin.write(cmd + "\n")
                self._proc.stdin.flush()
            except BrokenPipeError:
                raise TargetError(f"zumo_sim died; log: {self._tail_log()}") from None
            reply = self._read()
        if not reply.get("ok"):
            raise TargetError(f"zumo_sim refused {cmd!r}: {reply.get('error')}")
        self.last = reply
        return reply

    def _tail_log(self) -> str:
        self._log.flush()
        try:
            with open(self._log.name, "rb") as f:
                f.seek(max(0, os.path.getsize(self._log.name) - 2000))
                return f.read().decode(errors="replace")
        except OSError:
            return "(no log)"
