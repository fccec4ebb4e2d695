"""The simulation engines behind ``udssc sim merge --engine``, one call for both.

* ``full`` (default, the reference): real ``udssc car`` and ``udssc mainframe`` processes, Zenoh,
  pseudo-terminals, lockstep (:mod:`sim_harness.merge`).
* ``fast``: the same car controller, mainframe core and firmware C core in one process, typed
  messages handed over in memory in the lockstep order (:mod:`sim_harness.fast`).

Both return the same report schema (:mod:`sim_harness.report`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sim_harness.scenario import Scenario

ENGINES = ("full", "fast")


def run_scenario(sc: Scenario, *, controller: str, engine: str = "full", out_dir: Path,
                 duration_s: float | None = None, progress: bool = False, record: bool = True,
                 record_name: str | None = None, **kw: Any) -> dict:
    """Run one controller on one scenario; returns the report dict."""
    if engine == "full":
        from sim_harness.merge import run_merge

        return run_merge(sc, controller=controller, out_dir=out_dir, duration_s=duration_s, progress=progress,
                         record=record, record_name=record_name, **kw)
    if engine == "fast":
        from sim_harness.fast import run_fast

        return run_fast(sc, controller=controller, out_dir=out_dir, duration_s=duration_s, progress=progress,
                        record=record, record_name=record_name, **kw)
    raise ValueError(f"unknown engine {engine!r} (known: {', '.join(ENGINES)})")
