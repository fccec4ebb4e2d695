"""``udssc sim merge ...``: the simulation commands."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from sim_harness.engines import ENGINES
from sim_harness.report import WALL_CLOCK_FIELDS

if TYPE_CHECKING:
    from protocol.citymap import CityMap


def _merge_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="udssc sim merge",
                                description="The seed's ten-car merging experiment, end to end, with no cars.")
    p.add_argument("--scenario", default="merge", help="scenario name or TOML path (default: merge)")
    p.add_argument("--controller", metavar="NAME",
                   help="an installed controller (`udssc controllers`: optimal, time_optimal, baseline, ...; "
                        "default: the scenario's, else optimal)")
    p.add_argument("--compare", action="store_true",
                   help="run baseline and the controller (default optimal) with the same seed")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--firmware", choices=("emulator", "simavr"), default="emulator")
    p.add_argument("--engine", choices=ENGINES, default="full",
                   help="full: car and mainframe processes over Zenoh and ptys (the reference, default); "
                        "fast: the same controllers, mainframe core and firmware core in this process")
    p.add_argument("--zenoh-listen", metavar="ENDPOINT", help="router endpoint (default: a free loopback port)")
    p.add_argument("--realtime", action="store_true", help="run at wall-clock speed (default: as fast as possible)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="keep the cars looping for S simulated seconds (default: until all have merged)")
    p.add_argument("--max-duration", type=float, metavar="S",
                   help="give up (and report) after S simulated seconds (default: scenario's max_duration_s)")
    p.add_argument("--cars-main", type=int, help="cars on the main road (default: scenario)")
    p.add_argument("--cars-secondary", type=int, help="cars on the secondary road (default: scenario)")
    p.add_argument("--spacing", type=float, metavar="M",
                   help="distance between consecutive cars on each road (default: scenario; scaling runs)")
    p.add_argument("--lead-stations", type=float, nargs=2, metavar=("MAIN", "SECONDARY"),
                   help="station of the lead car on each road (default: scenario)")
    p.add_argument("--human-driven", metavar="IDS",
                   help="comma-separated cars driven by a model of a person: they share nothing and ignore the "
                        "zone protocol (default: the scenario's human_driven)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault (repeatable, full engine): serial-errors,car=ID,rate=R | "
                        "mocap-loss,car=ID,at=T,for=D | kill-car,car=ID,at=T[,down=D] | kill-mainframe,at=T | "
                        "zenoh-stall,car=ID,at=T,for=D | zenoh-cut,car=ID,at=T,for=D | freeze-car,car=ID,at=T "
                        "(times in simulated seconds; see sim_harness/faults.py)")
    p.add_argument("--participant-timeout", type=float, default=20.0, metavar="S",
                   help="end the run (and report who) when a car or the mainframe does not answer a step "
                        "for S wall seconds (default 20)")
    p.add_argument("--secure", action="store_true",
                   help="full engine: every Zenoh session over mTLS, with the router's access control "
                        "(a fresh fleet PKI in the output folder)")
    p.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", metavar="[HOST:]PORT",
                   help="full engine: serve the Foxglove live view while it runs (default 127.0.0.1:8765)")
    p.add_argument("--web", nargs="?", const="127.0.0.1:8080", metavar="[HOST:]PORT",
                   help="full engine: serve the operator web page while it runs (default 127.0.0.1:8080)")
    p.add_argument("--out", type=Path, default=Path("out/merge"), help="output folder (default: out/merge)")
    p.add_argument("--no-progress", action="store_true")
    return p


def merge_main(argv: list[str]) -> int:
    from pi_runtime.controllers import check_name
    from sim_harness import figures
    from sim_harness.engines import run_scenario
    from sim_harness.faults import FaultError, check_faults, parse_fault
    from sim_harness.merge import SimError, summary_table
    from sim_harness.scenario import ScenarioError, load_scenario

    args = _merge_parser().parse_args(argv)
    try:
        sc = load_scenario(args.scenario)
        if args.seed is not None:
            sc = dataclasses.replace(sc, seed=args.seed)
        sc = sc.with_cars(args.cars_main, args.cars_secondary)
        if args.spacing is not None:
            sc = sc.with_spacing(args.spacing)
        if args.max_duration is not None:
            sc = dataclasses.replace(sc, max_duration_s=args.max_duration)
        if args.human_driven is not None:
            sc = dataclasses.replace(sc, human_driven=tuple(c for c in args.human_driven.split(",") if c))
        if args.lead_stations is not None:
            sc = dataclasses.replace(
                sc, main=dataclasses.replace(sc.main, lead_station_m=args.lead_stations[0], stations_m=None),
                secondary=dataclasses.replace(sc.secondary, lead_station_m=args.lead_stations[1], stations_m=None))
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ScenarioError(f"--duration must be a number of seconds > 0, got {args.duration}")
        if not (math.isfinite(args.participant_timeout) and args.participant_timeout > 0):
            raise ScenarioError(f"--participant-timeout must be seconds > 0, got {args.participant_timeout}")
        if args.controller is not None:
            check_name(args.controller)
        sc.validate()
        faults = tuple(parse_fault(f) for f in args.fault)
        check_faults(list(faults), {cid for cid, _, _ in sc.placements()})
        if faults and args.engine != "full":
            raise FaultError("--fault runs with --engine full (real processes, links and router)")
        if args.engine != "full" and (args.secure or args.foxglove or args.web):
            raise ScenarioError("--secure, --foxglove and --web run with --engine full (they are about Zenoh)")
        from mainframe.live import parse_host_port

        foxglove = parse_host_port(args.foxglove) if args.foxglove else None
        web = parse_host_port(args.web) if args.web else None
    except (ScenarioError, FaultError, ValueError) as exc:
        print(f"udssc sim merge: {exc}", file=sys.stderr)
        return 2
    chosen = args.controller or sc.controller
    controllers = ["baseline", chosen if chosen != "baseline" else "optimal"] if args.compare else [chosen]
    reports = []
    interrupt = Interrupt().install()
    for controller in controllers:
        try:
            kw: dict = {"stop": interrupt.stop}
            kw |= {} if args.engine == "fast" else {"zenoh_listen": args.zenoh_listen, "realtime": args.realtime,
                                                   "faults": faults,
                                                   "participant_timeout_s": args.participant_timeout,
                                                   "secure": args.secure, "foxglove": foxglove, "web": web}
            args.out.mkdir(parents=True, exist_ok=True)
            print(f"{controller}: scenario {sc.name}, {len(sc.car_placements())} cars, engine {args.engine} "
                  "(Ctrl-C ends it with the report so far)", flush=True)
            rep = run_scenario(sc, controller=controller, engine=args.engine, firmware=args.firmware,
                               out_dir=args.out, duration_s=args.duration, progress=not args.no_progress,
                               record_name=f"run-{controller}.mcap" if args.compare else "run.mcap", **kw)
        except (SimError, ValueError) as exc:
            print(f"udssc sim merge ({controller}): {exc}", file=sys.stderr)
            return 1
        name = f"report-{controller}.json" if args.compare else "report.json"
        (args.out / name).write_text(json.dumps(rep, indent=1) + "\n")
        reports.append(rep)
        for f in rep.get("faults", []):
            print(f"fault {f['spec']}: " + ", ".join(f"{k}={v}" for k, v in f.items() if k != "spec"))
        if interrupt.signum is not None:
            print(f"udssc sim merge ({controller}): {rep.get('aborted') or 'interrupted'} by signal "
                  f"{interrupt.signum}; the report so far in {args.out / name}", file=sys.stderr)
            return 128 + interrupt.signum
        if rep.get("aborted"):
            print(f"udssc sim merge ({controller}): run ended early: {rep['aborted']}; report in {args.out / name}",
                  file=sys.stderr)
            return 1
    figures.plot_trajectories(reports, args.out / "trajectories.png")
    figures.plot_soc(reports, args.out / "soc.png")
    if figures.has_zone_figures(reports):
        figures.plot_zones(reports, args.out / "zones.png")  # one panel per zone of the routes
    print(summary_table(reports))
    print(f"outputs in {args.out}/ (reports, trajectories.png, soc.png, MCAP recordings); "
          f"fields that depend on the wall clock: {', '.join(WALL_CLOCK_FIELDS)}")
    failures = [f"{r['controller']}: {why}" for r in reports for why in run_failures(r, sc.city())]
    for line in failures:
        print(f"udssc sim merge: {line}", file=sys.stderr)
    return 3 if failures else 0


class Interrupt:
    """SIGINT (Ctrl-C) and SIGTERM end a simulation cleanly: the first sets :attr:`stop` (the engine
    ends the run at its next step, writes the report of what ran and closes its recording and its
    processes; the command exits 128 + the signal); a second one interrupts at once."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.signum: int | None = None

    def install(self) -> Interrupt:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handler)
        return self

    def _handler(self, signum: int, _frame: object) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt  # the second: at once
        self.signum = signum
        self.stop.set()


def run_failures(report: dict, city: CityMap) -> list[str]:
    """What a run broke (empty: nothing), by the sweep's rules (:func:`sim_harness.sweep.failure_reasons`):
    collisions, near misses, a delta breach, lateral conflicts, stalls, a car that never got
    through, and bound violations of a controller that promises the bounds (not in a run with
    injected faults)."""
    from sim_harness.sweep import failure_reasons, promises_bounds, report_metrics

    # an injected fault stops cars on purpose (a stale pose, a lost link): the bounds it breaks are
    # the fault's, not the controller's
    row = {**report_metrics(report, city), "controller": report["controller"], "error": "",
           "human_driven": len(report.get("params", {}).get("human_driven", ())),
           "promises_bounds": promises_bounds(report["controller"]) and not report.get("faults")}
    stuck = [v["id"] for v in report["vehicles"] if v["tf"] is None]
    said = {
        "collisions": f"{row['collisions']} collision(s)",
        "near_misses": f"{row['near_misses']} near miss(es)",
        "delta_breach": (f"a car {row['min_lane_gap_m']:.3f} m behind the car ahead in its lane in a zone "
                         f"(delta {row['delta_m']} m)" if row["min_lane_gap_m"] is not None else "delta breach"),
        "lateral_conflicts": f"{row['lateral_conflicts']} lateral conflict(s) in a merging zone",
        "stalls": f"{row['stalls']} stall(s) (a car standing in a control or merging zone)",
        "not all merged": "not every car got through its zones" + (f" ({', '.join(stuck)})" if stuck else ""),
        "bound_violations": f"{row['bound_violations']} bound violation(s) (the controller promises the bounds)",
    }
    return [said[why] for why in failure_reasons(row)]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: udssc sim merge|sweep [options]   (udssc sim merge --help, udssc sim sweep --help)")
        return 0 if argv else 2
    if argv[0] == "merge":
        return merge_main(argv[1:])
    if argv[0] == "sweep":
        from sim_harness.sweep import sweep_main

        return sweep_main(argv[1:])
    print(f"udssc sim: unknown command {argv[0]!r} (known: merge, sweep)", file=sys.stderr)
    return 2
