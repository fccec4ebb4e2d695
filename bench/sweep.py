"""Sweeps: scenario runs per hour of ``udssc sim sweep`` on this machine (fast engine, every core).

A small sweep of the default ranges; the figure is runs (scenario x controller) per wall hour.
Limit 1000 runs in 10 h: the issue's 1000-scenario sweep overnight on a lab PC."""

from __future__ import annotations

import csv
import tempfile
import time
from pathlib import Path

from bench.core import Result, bench

CMD = "python -m bench.run sweep"
RUNS = 4  # scenarios (each with both controllers)


@bench("sweep")
def sweep() -> list[Result]:
    from sim_harness.sweep import sweep_main

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        sweep_main(["--runs", str(RUNS), "--out", tmp, "--no-progress"])
        wall = time.perf_counter() - t0
        rows = list(csv.DictReader((Path(tmp) / "sweep.csv").open()))
    cars = sorted(int(r["cars"]) for r in rows)
    return [Result("sweep.runs_per_hour", round(3600 * len(rows) / wall, 1), "runs/h", 100.0, CMD,
                   f"{len(rows)} runs ({RUNS} scenarios x 2 controllers, {cars[0]}-{cars[-1]} cars) in {wall:.0f} s")]
