"""Simulation: real-time factor (simulated s per wall s) of the 10-car merge in the fast engine, with
the emulator and with simavr, and of 35 cars with the emulator. Limit 1.0 = real time."""

from __future__ import annotations

import tempfile
from pathlib import Path

from bench.core import Result, bench
from bench.runtime import run_sim

CMD = "python -m bench.run simulation"


@bench("simulation")
def simulation() -> list[Result]:
    out = []
    cases = [
        ("sim.rtf_10cars_emulator", ["--controller", "optimal"], "udssc sim merge (until all merged)"),
        ("sim.rtf_10cars_simavr", ["--firmware", "simavr", "--duration", "10"], "the real .hex, 10 simulated s"),
        # (secondary lead at 3.0 m: at 2.84 m the scenario's cars m24 and s8 overlap at the start)
        ("sim.rtf_35cars_emulator", ["--cars-main", "27", "--cars-secondary", "8", "--spacing", "0.3",
                                     "--lead-stations", "0.3", "3.0", "--duration", "10"],
         "27 + 8 cars at 0.3 m, 10 simulated s"),
    ]
    cases.insert(0, ("sim.rtf_10cars_fast_engine", ["--engine", "fast", "--controller", "optimal"],
                     "udssc sim merge --engine fast (in-process, one core); floor 20x (issue 11)"))
    for name, args, note in cases:
        with tempfile.TemporaryDirectory() as tmp:
            rep = run_sim(Path(tmp), *args)
        out.append(Result(name, rep["realtime_factor"], "x real time", 1.0, CMD,
                          f"{note}; wall {rep['wall_s']:.1f} s for {rep['sim_time_s']:.1f} s"))
    return out
