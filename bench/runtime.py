"""Pi runtime: compute time of one control tick (estimator + merging + tracking), p50/p99 against
the 20 ms tick, as each car of the 10-car lockstep simulation reports it in its telemetry
(``tick_compute_us_p50/p99`` over its last 500 ticks: wall time on this 2-core machine, shared
with 9 other cars, the mainframe and the world)."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from bench.core import Result, bench
from protocol import zenoh_v1 as z

CMD = "python -m bench.run runtime"
TICK_US = 20_000.0


def last_telemetry(mcap_path: Path) -> dict[str, z.CarTelemetry]:
    from mcap.reader import make_reader

    out: dict[str, z.CarTelemetry] = {}
    with mcap_path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith("/telemetry"):
                tel = z.decode(z.CarTelemetry, message.data)
                out[tel.car_id] = tel
    return out


def run_sim(out: Path, *extra: str) -> dict:
    from sim_harness.cli import merge_main

    merge_main(["--out", str(out), "--no-progress", *extra])
    return json.loads((out / "report.json").read_text())


@bench("runtime")
def runtime() -> list[Result]:
    with tempfile.TemporaryDirectory() as tmp:
        run_sim(Path(tmp), "--duration", "20")
        tels = last_telemetry(Path(tmp) / "run.mcap")
    p50 = sorted(t.counters.get("tick_compute_us_p50", 0) for t in tels.values())
    p99 = sorted(t.counters.get("tick_compute_us_p99", 0) for t in tels.values())
    note = f"{len(tels)} cars; median over cars (worst car: p50 {p50[-1]} us, p99 {p99[-1]} us)"
    return [
        Result("runtime.tick_compute_p50", p50[len(p50) // 2], "us", TICK_US, CMD, note),
        Result("runtime.tick_compute_p99", p99[len(p99) // 2], "us", TICK_US, CMD, note),
        Result("runtime.tick_compute_p99_worst_car", p99[-1], "us", TICK_US, CMD, "the slowest car's p99"),
    ]
