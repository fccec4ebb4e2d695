"""One simulation step of the physical world for a fleet of emulated firmwares, as arrays.

Stepping each car's emulator, body and battery substep by substep from Python cost ~0.5 of a
core per simulated second at ten cars: the full-stack engine's world process was its slowest
participant. Here the firmware of the whole fleet runs the step's substeps in one C call (it
never reads the world), then the bodies and batteries integrate all substeps as arrays with the
world's own functions (the same arithmetic, so the same numbers as the per-substep loop); the
motion capture captures from those arrays at its due substeps, and the :class:`Body` objects are
written once, at the end of the step. The battery model's terminal voltage (charge drawn, sag
under the step's current) is what each firmware's battery ADC reads next: its feed-forward and
its LOW_BATTERY flag see the simulated battery.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from sim_harness.firmware import EmulatedFirmware, EmulatedFleet
from sim_harness.world import Battery, Body, VirtualMocap, battery_current_a, drawn_from_currents, unicycle_steps


class FleetStepper:
    """Advances ``firmwares`` with their ``bodies`` and ``batteries`` (index-aligned) one step at a time.

    The Body and Battery objects stay the state of record: each step starts from them, so
    whoever else reads or moves them (traces, faults, reports) sees one consistent world."""

    def __init__(self, firmwares: Sequence[EmulatedFirmware], bodies: Sequence[Body], batteries: Sequence[Battery],
                 track_m: float, substep_s: float) -> None:
        if not (len(firmwares) == len(bodies) == len(batteries)):
            raise ValueError("one body and one battery per firmware")
        self.fleet = EmulatedFleet(list(firmwares))
        self.firmwares = list(firmwares)
        self.bodies = list(bodies)
        self.batteries = list(batteries)
        self.track_m = track_m
        self.substep_s = substep_s
        # the battery voltage into each core straight through ctypes (EmulatedFirmware.set_battery_mv
        # takes its lock and checks the core per call: a fifth of the step's Python time at ten cars)
        self._set_battery = self.fleet.set_battery_fn()
        self._emus = [f._emu for f in self.firmwares]

    def step(self, t0_s: float, substeps: int, mocap: VirtualMocap | None = None) -> list[bytes]:
        """``substeps`` substeps from ``t0_s``; the motion capture captures at its due substeps.
        Returns each firmware's output bytes of the step (in firmware order)."""
        dt = self.substep_s
        wheels = self.fleet.step_substeps(dt, substeps)  # (K, n, [vL, vR, pwmL, pwmR])
        bodies = self.bodies
        x = np.array([b.x_m for b in bodies])
        y = np.array([b.y_m for b in bodies])
        yaw = np.array([b.yaw_rad for b in bodies])
        xs, ys, yaws, vs, ws = unicycle_steps(x, y, yaw, wheels[:, :, 0], wheels[:, :, 1], self.track_m, dt)
        params = self.batteries[0].params
        currents = battery_current_a(params, wheels[:, :, 2:4], wheels[:, :, 0:2])  # (K, n)
        drawn = drawn_from_currents(np.array([b.drawn_mah for b in self.batteries]), currents, dt)
        # in order, as K calls of Body.integrate would add it
        odometer0 = np.array([b.odometer_m for b in bodies])
        odometer = np.add.accumulate(np.concatenate([odometer0[None], np.abs(vs) * dt]), axis=0)[-1]
        if mocap is not None:
            for k in range(substeps):
                ts = t0_s + (k + 1) * dt
                if mocap.next_capture_s <= ts + 1e-12:  # (mocap.due(ts)) captured from the arrays: the
                    mocap.capture_poses(ts, xs[k].tolist(), ys[k].tolist(), yaws[k].tolist())  # bodies: below
        set_battery = self._set_battery
        for b, bat, emu, xi, yi, yawi, vi, wi, o, d, c in zip(
                bodies, self.batteries, self._emus, xs[-1].tolist(), ys[-1].tolist(), yaws[-1].tolist(),
                vs[-1].tolist(), ws[-1].tolist(), odometer.tolist(), drawn.tolist(), currents[-1].tolist(),
                strict=True):
            b.x_m, b.y_m, b.yaw_rad, b.v_mps, b.omega_radps, b.odometer_m = xi, yi, yawi, vi, wi, o
            bat.drawn_mah, bat.current_a = d, c  # the current: the last substep's (the sag)
            set_battery(emu, bat.voltage_mv)  # the firmware's ADC reads the battery the world drained
        return self.fleet.take_outputs()
