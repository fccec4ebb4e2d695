"""The AVR's hardware watchdog on the real images in simavr: petted only when the 2 kHz tick advanced,
so a firmware whose tick interrupt died resets, while a healthy idle one never does. Simulated time
in lockstep: every figure is exact and repeatable."""

from __future__ import annotations

import pytest

from protocol import serial_messages as sm
from sim_harness.link import FrameLink
from sim_harness.simavr import SimavrTarget

TIMSK3 = 0x71  # data-space address of Timer3's interrupt mask (iom32u4.h); OCIE3A enables the tick
WDRF = 0x08  # MCUSR: the last reset came from the watchdog
WATCHDOG_S = 0.25  # hal_wdt_init: WDTO_250MS (simavr: 32 K cycles of the 128 kHz oscillator, 256 ms)
F_CPU = 16e6


@pytest.mark.simavr
@pytest.mark.parametrize("transport", ["uart", "usb"])
def test_that_the_watchdog_resets_a_firmware_whose_tick_stopped_and_spares_a_healthy_one(transport: str) -> None:
    with SimavrTarget(transport=transport) as car, FrameLink(car) as link:
        boot = link.wait_for(sm.Hello, since=0, max_s=0.05)
        assert not boot.reset_cause & WDRF

        # healthy and idle (no command at all) for longer than the watchdog: no reset
        gt = link.step(2 * WATCHDOG_S)
        assert gt is not None and gt.wdt_resets == 0 and gt.resets == 0
        assert link.of_type(sm.Telemetry), "the tick runs: telemetry flows"

        car.poke(TIMSK3, b"\x00")  # the tick ISR never runs again; Timer3 and the main loop run on
        stopped_s = car.ground_truth().t_s
        since = len(link.frames)
        hello = link.wait_for(sm.Hello, step_s=0.005, max_s=2 * WATCHDOG_S)

        raw = car.ground_truth_raw()
        assert (raw["wdt_resets"], raw["resets"]) == (1, 1)
        reset_after_s = raw["last_reset_cycle"] / F_CPU - stopped_s
        assert WATCHDOG_S <= reset_after_s <= 1.1 * WATCHDOG_S, f"reset {reset_after_s * 1e3:.1f} ms after the stop"
        assert hello.reset_cause & WDRF
        before_reset = [r.msg for r in link.frames[since:]]
        before_reset = before_reset[: before_reset.index(hello)]
        late = [m.fw_time_ms for m in before_reset if isinstance(m, sm.Telemetry) and m.fw_time_ms > stopped_s * 1e3]
        assert not late, f"telemetry of {late} ms without a tick: the fault did not take"

        # the reset re-initialised Timer3: the tick and telemetry are back
        link.wait_for(sm.Telemetry, max_s=0.1)
