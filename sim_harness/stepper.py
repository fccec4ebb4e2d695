"""One simulation step of the physical world for a fleet of emulated firmwares, in one C call.

Stepping each car's emulator, body and battery substep by substep from Python cost ~0.5 of a
core per simulated second at ten cars, and numpy on ten-element arrays still cost more than the
arithmetic: the fleet's firmware, bodies and batteries now run the step's substeps in one C call
(``emu_step_world``, avr/world.c: the world's arithmetic operation for operation, so the same
numbers as the per-substep loop of :mod:`sim_harness.world`, which simavr targets still use).
The motion capture captures from the substeps' poses at its due substeps, and the :class:`Body`
and :class:`Battery` objects are read at the start and written at the end of the step. The
battery model's terminal voltage (charge drawn, sag under the step's current) is what each
firmware's battery ADC reads next: its feed-forward and its LOW_BATTERY flag see the simulated
battery. A body whose heading leaves [-pi, pi] during a step (wrapped with numpy's arctan2,
whose last bit is not libm's) is integrated here with :func:`unicycle_steps` instead.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from sim_harness.firmware import EmulatedFirmware, EmulatedFleet, WorldParams
from sim_harness.world import Battery, Body, VirtualMocap, unicycle_steps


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
        p = self.batteries[0].params
        if any(b.params != p for b in self.batteries):
            raise ValueError("the fleet's batteries share one battery model")
        self._params = WorldParams(track_m, substep_s, p.capacity_mah, p.full_mv, p.empty_mv,
                                   p.electronics_current_a, p.motor_free_current_a, p.motor_stall_current_a,
                                   p.internal_resistance_ohm, p.free_speed_mps)
        n = len(self.bodies)
        self._state = np.zeros((n, 8), np.float64)
        self._wrapped = np.zeros(n, np.uint8)
        self._steppers: dict[int, tuple[np.ndarray, np.ndarray, Callable[[], int]]] = {}  # by substeps

    def step(self, t0_s: float, substeps: int, mocap: VirtualMocap | None = None,
             host_bytes: Sequence[bytes] | None = None) -> list[bytes]:
        """``substeps`` substeps from ``t0_s``; the motion capture captures at its due substeps.
        ``host_bytes``: each firmware's bytes from its host, queued first (no pty: the in-process
        engine). Returns each firmware's output bytes of the step (in firmware order)."""
        self._advance(t0_s, substeps, mocap, host_bytes)
        return self.fleet.take_outputs()

    def step_for_hosts(self, t0_s: float, substeps: int, mocap: VirtualMocap | None, host_bytes: Sequence[bytes],
                       take_ack: Sequence[bool]) -> list[tuple[bytes, list[int] | None, int]]:
        """:meth:`step` for hosts in this process: each firmware's output as
        :meth:`EmulatedFleet.take_for_host` splits it (telemetry, and acks where ``take_ack``, decoded in C)."""
        self._advance(t0_s, substeps, mocap, host_bytes)
        return self.fleet.take_for_host(take_ack)

    def _advance(self, t0_s: float, substeps: int, mocap: VirtualMocap | None,
                 host_bytes: Sequence[bytes] | None) -> None:
        dt = self.substep_s
        if host_bytes is not None:
            self.fleet.feed(list(host_bytes))
        bufs = self._steppers.get(substeps)
        if bufs is None:
            n = len(self.bodies)
            wheels, poses = np.empty((substeps, n, 4)), np.empty((substeps, n, 3))
            bufs = self._steppers[substeps] = (wheels, poses, self.fleet.world_stepper(
                dt, substeps, self._params, self._state, wheels, poses, self._wrapped))
        wheels, poses, step_world = bufs
        state = self._state
        state[:] = [(b.x_m, b.y_m, b.yaw_rad, b.v_mps, b.omega_radps, b.odometer_m, bat.drawn_mah, bat.current_a)
                    for b, bat in zip(self.bodies, self.batteries, strict=True)]
        if step_world():
            self._wrap_bodies(wheels, poses)
        if mocap is not None:
            due_s = mocap.next_capture_s
            for k in range(substeps):
                ts = t0_s + (k + 1) * dt
                if due_s <= ts + 1e-12:  # (mocap.due(ts)) captured from the substeps' poses
                    mocap.capture_array(ts, poses[k])
                    due_s = mocap.next_capture_s
        for b, bat, (x, y, yaw, v, w, o, d, c) in zip(self.bodies, self.batteries, state.tolist(), strict=True):
            b.x_m, b.y_m, b.yaw_rad, b.v_mps, b.omega_radps, b.odometer_m = x, y, yaw, v, w, o
            bat.drawn_mah, bat.current_a = d, c  # the current: the last substep's (the sag)

    def _wrap_bodies(self, wheels: np.ndarray, poses: np.ndarray) -> None:
        """The step of the bodies the C call left (a heading left [-pi, pi]): the world's array
        kinematics from the step's wheel speeds, from their pose at the start (still in ``_state``)."""
        dt = self.substep_s
        idx = np.flatnonzero(self._wrapped)
        st = self._state[idx]
        xs, ys, yaws, vs, ws = unicycle_steps(st[:, 0], st[:, 1], st[:, 2], wheels[:, idx, 0], wheels[:, idx, 1],
                                              self.track_m, dt)
        # in order, as K calls of Body.integrate would add it
        odometer = np.add.accumulate(np.concatenate([st[None, :, 5], np.abs(vs) * dt]), axis=0)[-1]
        poses[:, idx, 0], poses[:, idx, 1], poses[:, idx, 2] = xs, ys, yaws
        self._state[idx, 0:6] = np.stack([xs[-1], ys[-1], yaws[-1], vs[-1], ws[-1], odometer], axis=1)
