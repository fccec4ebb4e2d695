"""Firmware, measured cycle-accurately in simavr running the real zumo.hex: ISR cycles per
vector, CPU load at 0.7 m/s on both wheels, flash and RAM against budget and app space."""

from __future__ import annotations

import math
import re
import subprocess

from bench.core import Result, bench
from protocol import serial_messages as sm
from sim_harness.target import REPO_ROOT

CMD = "python -m bench.run firmware"
TICK_CYCLES = 8000  # 16 MHz / 2 kHz
VECTORS = {"7": "INT6 (right encoder)", "9": "PCINT0 (left encoder)", "25": "USART1_RX", "26": "USART1_UDRE",
           "32": "TIMER3_COMPA (2 kHz tick)"}
ELF = REPO_ROOT / "firmware_zumo" / "build" / "zumo.elf"
FLASH_BUDGET, RAM_BUDGET, APP_SPACE = 8192, 1024, 28672


def _isr_results() -> list[Result]:
    from sim_harness.link import FrameLink
    from sim_harness.simavr import SimavrTarget

    with SimavrTarget() as target, FrameLink(target) as link:
        for _ in range(10):  # 0.5 s to reach 0.7 m/s
            link.send(sm.SetWheelSpeeds(700, 700))
            link.step(0.05)
        target.isr_reset()
        for _ in range(20):  # 1 s measured, commands at 20 Hz keep the watchdog fed
            link.send(sm.SetWheelSpeeds(700, 700))
            link.step(0.05)
        stats = target.isr_stats()
        speed = target.ground_truth().speed_mps
    ticks = stats["cycles"] / TICK_CYCLES
    out = []
    worst_tick = 0.0
    for vec, s in sorted(stats["vectors"].items(), key=lambda kv: int(kv[0])):
        name = VECTORS.get(vec, f"vector {vec}")
        short = name.split()[0]
        out.append(Result(f"fw.isr.{short}.max_cycles", s["max"], "cycles", TICK_CYCLES, CMD,
                          f"{name}: n={s['n']} min={s['min']} mean={s['mean']}"))
        out.append(Result(f"fw.isr.{short}.mean_cycles", s["mean"], "cycles", TICK_CYCLES, CMD, name))
        worst_tick += s["max"] * math.ceil(s["n"] / ticks)  # the most calls any tick sees, each at its max
    note = f"wheels at {speed[0]:.3f}/{speed[1]:.3f} m/s; limit = one 0.5 ms tick"
    out.append(Result("fw.isr.cycles_per_tick_mean", stats["isr_cycles"] / ticks, "cycles", TICK_CYCLES, CMD, note))
    out.append(Result("fw.isr.cycles_per_tick_worst_bound", worst_tick, "cycles", TICK_CYCLES, CMD,
                      "sum over vectors of max cycles x most calls per tick"))
    out.append(Result("fw.isr.cpu_load", stats["isr_load"], "fraction", 1.0, CMD, note))
    return out


def _size_results() -> list[Result]:
    text = subprocess.run(["avr-size", "-A", str(ELF)], check=True, capture_output=True, text=True).stdout
    sizes = {m.group(1): int(m.group(2)) for m in re.finditer(r"^(\.\w+)\s+(\d+)", text, re.M)}
    flash = sizes.get(".text", 0) + sizes.get(".data", 0)
    ram = sizes.get(".data", 0) + sizes.get(".bss", 0) + sizes.get(".noinit", 0)
    return [
        Result("fw.flash_bytes", flash, "B", FLASH_BUDGET, CMD, "limit = the 8 KiB budget"),
        Result("fw.flash_bytes_vs_app_space", flash, "B", APP_SPACE, CMD, "limit = 32 KiB minus the 4 KiB bootloader"),
        Result("fw.static_ram_bytes", ram, "B", RAM_BUDGET, CMD, "data + bss + noinit; limit = the 1 KiB budget"),
        Result("fw.static_ram_bytes_vs_sram", ram, "B", 2560, CMD, "limit = the 2.5 KiB SRAM"),
    ]


@bench("firmware")
def firmware() -> list[Result]:
    return _size_results() + _isr_results()
