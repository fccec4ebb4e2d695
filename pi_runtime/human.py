"""A model of a person driving a car: the non-communicating car among automated ones.

A human-driven car (``[driver] kind = "human"``) shares nothing and takes no part in the zone
protocol; the automated cars must cope with it from motion capture alone (their shields,
``docs/safety.md``). Its driver

* follows the car it sees ahead on its lane with the Intelligent Driver Model (the ``[idm]``
  parameters, toward the road speed ``v_cruise``), on what it saw ``reaction_s`` ago: its eyes are
  the measured states the mainframe relays (:class:`~protocol.zenoh_v1.Observed`), seen late;
* at a merge, drives on where its approach is the priority one (the zone's first, as the seed's
  main road), and elsewhere gives way: it does not enter while a car it sees on a conflicting
  approach is in the way or arrives before it would have crossed (the shield's rule for cars that
  share nothing, applied to everyone it sees, late), a car standing there too until it has waited
  ``patience_s`` for it (then it takes that car to be letting it go);
* never brakes harder than ``shield.lead_brake_mps2``: what every car assumes of the car ahead.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

from pi_runtime.config import DriverConfig
from pi_runtime.merging import MergeParams, idm_accel
from pi_runtime.shield import Shield
from protocol.citymap import ZonePos
from protocol.zenoh_v1 import ObservedCar

STANDING_MPS = 0.01  # the driver's own speed below which it stands (it knows its speed)


class HumanDriver:
    """One human-driven car's longitudinal decision; :meth:`accel` each tick."""

    def __init__(self, cfg: DriverConfig, params: MergeParams, shield: Shield, max_brake_mps2: float) -> None:
        self.cfg = cfg
        self.params = params
        self.shield = shield
        self.max_brake_mps2 = max_brake_mps2
        self._seen: deque[tuple[float, Sequence[ObservedCar]]] = deque()
        self._standing_since: float | None = None
        self._waited_out: tuple[str, str] | None = None  # the approach where its patience ran out

    def accel(self, now_s: float, d_m: float, v_mps: float, pos: ZonePos | None,
              observed: Sequence[ObservedCar]) -> float:
        """The acceleration the driver asks for at ``now_s`` (route distance ``d_m``, speed ``v_mps``),
        given the newest measurement of the cars around (``observed``)."""
        view_t, view = self._view(now_s, observed)
        prm = self.params
        ahead = self.shield.car_ahead(d_m, view)
        gap, dv = (None, 0.0) if ahead is None else (ahead[1] - prm.car_length_m, v_mps - ahead[2])
        u = idm_accel(v_mps, prm.v_cruise_mps, gap, dv, prm.idm)
        if v_mps > STANDING_MPS:
            self._standing_since = None
        elif self._standing_since is None:
            self._standing_since = now_s
        if pos is None or pos.region not in ("approach", "control"):
            self._waited_out = None
        elif not self._has_priority(pos):
            # judged as things were when it saw them; nobody it sees is coordinated with it. A car
            # standing on the priority road may start at once, until this driver has waited
            # ``patience_s`` for it: then it takes that car to be waiting for it, and goes (for
            # the rest of this approach: starting, it does not stop again for a car that stands)
            here = (pos.zone.id, pos.zone_pass.entry.id)
            if self._standing_since is not None and now_s - self._standing_since >= self.cfg.patience_s:
                self._waited_out = here
            patient = self._waited_out != here
            u = self.shield.limit(view_t, d_m, v_mps, u, pos, view, gives_way=patient).u_mps2
        return min(max(u, -self.max_brake_mps2), prm.idm.a_max_mps2)

    def _view(self, now_s: float, observed: Sequence[ObservedCar]) -> tuple[float, Sequence[ObservedCar]]:
        """What the driver acts on now: when it saw it, and the newest measurement it saw at least
        ``reaction_s`` ago (nothing before then)."""
        seen = self._seen
        if not seen or seen[-1][1] is not observed:
            seen.append((now_s, observed))
        cutoff = now_s - self.cfg.reaction_s
        while len(seen) > 1 and seen[1][0] <= cutoff:
            seen.popleft()
        return (seen[0][0], seen[0][1]) if seen[0][0] <= cutoff else (now_s, ())

    @staticmethod
    def _has_priority(pos: ZonePos) -> bool:
        entries = pos.zone.entries
        return bool(entries) and entries[0].id == pos.zone_pass.entry.id
