"""``udssc sim merge``: the seed's merging experiment (§IV) end to end, with no cars.

Every car is a real ``udssc car`` process (pi_runtime) talking pyserial over a pseudo-terminal
to its firmware target (the emulator, or the real .hex in simavr) and Zenoh to a real
``udssc mainframe`` process, which is the router. This process is the world: it moves the
bodies from the firmware's wheel speeds, plays the motion capture, and keeps everyone in
lockstep through Zenoh (the ready/trigger pattern of CPM Lab, see protocol/zenoh_v1.py):

    step k:  firmware targets + bodies advance dt (1 kHz substeps)
             -> mocap frames, SimClock to the mainframe   -> SimReady("mainframe", k)
             -> SimClock to the cars                      -> SimReady(car, k, serial bytes written)

A step proceeds only when its inputs have arrived, so a seed fixes the whole run.
"""

from __future__ import annotations

import copy
import json
import math
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol import zenoh_v1 as z
from protocol.citymap import CityMap
from sim_harness.report import CarTrace, build_report
from sim_harness.scenario import Scenario, deep_merge
from sim_harness.vehicle_model import load_vehicle_model
from sim_harness.world import Battery, BatteryParams, Body, MocapParams, VirtualMocap

SEED_OPTIMAL_S, SEED_BASELINE_S = 16.5, 20.3  # the seed's ten real cars (§IV): 18.7 % saving
SUBSTEP_S = 0.001  # body integration at 1 kHz
READY_TIMEOUT_S = 20.0


class SimError(RuntimeError):
    """The simulation could not run (a process died, a participant stopped answering)."""


def _die_with_parent() -> None:
    """preexec_fn: the kernel SIGTERMs the child when this process dies (Linux PR_SET_PDEATHSIG),
    so an interrupted run never leaves cars holding pseudo-terminals that a later run reuses."""
    import ctypes

    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class SimCar:
    car_id: str
    road: str
    start_station_m: float
    body: Body
    battery: Battery
    target: Any
    trace: CarTrace
    process: subprocess.Popen | None = None
    serial_bytes: int = 0
    last_station: float = 0.0


def make_target(kind: str) -> Any:
    if kind == "emulator":
        from sim_harness.firmware import EmulatedFirmware

        return EmulatedFirmware()
    if kind == "simavr":
        from sim_harness.simavr import SimavrTarget

        return SimavrTarget()
    raise SimError(f"unknown firmware target {kind!r} (emulator or simavr)")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def write_toml(path: Path, data: dict) -> None:
    """A small TOML writer for our configs (the stdlib reads TOML but does not write it)."""
    lines: list[str] = []

    def table(prefix: str, d: dict) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if prefix:
            lines.extend(["", f"[{prefix}]"])
        lines.extend(f"{json.dumps(k) if not k.isidentifier() else k} = {_toml_value(v)}" for k, v in scalars.items())
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    path.write_text("\n".join(lines) + "\n")


class Lockstep:
    """Collects SimReady samples; ``wait(step, names)`` returns when all have answered."""

    def __init__(self) -> None:
        self._q: queue.Queue[z.SimReady] = queue.Queue()
        self.stats = z.DecodeStats()
        self.ready: dict[str, z.SimReady] = {}

    def on_sample(self, sample: Any) -> None:
        msg = self.stats.decode(z.SimReady, sample.payload.to_bytes())
        if msg is not None:
            self._q.put(msg)

    def wait(self, step: int, names: set[str], processes: dict[str, subprocess.Popen],
             timeout_s: float = READY_TIMEOUT_S) -> dict[str, z.SimReady]:
        got: dict[str, z.SimReady] = {}
        deadline = time.monotonic() + timeout_s
        while set(got) != names:
            try:
                msg = self._q.get(timeout=0.5)
            except queue.Empty:
                msg = None
                for name, proc in processes.items():
                    if proc.poll() is not None:
                        raise SimError(f"{name} exited with code {proc.returncode} at step {step}") from None
            if msg is not None and msg.step == step and msg.participant in names:
                got[msg.participant] = msg
            elif time.monotonic() > deadline:
                missing = sorted(names - set(got))
                raise SimError(f"no SimReady for step {step} from {missing} within {timeout_s} s")
        self.ready.update(got)
        return got


class InfoLog:
    """The cars' information sets, kept for the report (reference profile, queue index, t_m)."""

    def __init__(self) -> None:
        self.stats = z.DecodeStats()
        self._lock = threading.Lock()
        self.by_car: dict[str, list[z.InfoSet]] = {}

    def on_sample(self, sample: Any) -> None:
        info = self.stats.decode(z.InfoSet, sample.payload.to_bytes())
        if info is not None:
            with self._lock:
                self.by_car.setdefault(info.car_id, []).append(info)

    def take(self, car_id: str) -> list[z.InfoSet]:
        with self._lock:
            return list(self.by_car.get(car_id, []))


def _car_config(sc: Scenario, car: SimCar, controller: str, endpoint: str) -> dict:
    """The car's TOML: the scenario's [car] sections plus what the simulator owns (validated first)."""
    own = {
        "serial": {"port": car.target.port},
        "zenoh": {"connect": [endpoint], "lease_ms": 10_000},
        "map": {"name": sc.map_name, "road": car.road, "lane": 0, "start_station_m": float(car.start_station_m)},
        "service": {"clock": "sim", "controller": controller, "rate_hz": sc.control_hz},
    }
    sc.car_config(car.car_id, **own)  # fail here, with the key, rather than in a car process
    return deep_merge(copy.deepcopy(sc.car), {"id": car.car_id, **own})


def _mainframe_config(sc: Scenario, endpoint: str, car_roads: dict[str, str]) -> dict:
    return {
        "map": sc.map_name,
        "clock": "sim",
        "router": {"listen": [endpoint]},
        "poses": {"source": "sim"},
        "coordinator": {"seed": sc.seed, "roads": dict(car_roads)},
    }


def run_merge(sc: Scenario, *, controller: str, firmware: str = "emulator", out_dir: Path,
              zenoh_listen: str | None = None, realtime: bool = False, duration_s: float | None = None,
              progress: bool = True, record: bool = True, record_name: str | None = None) -> dict:
    """Run one controller on the scenario; returns the report dict (also written by the caller)."""
    import zenoh

    from mainframe.recorder import Recorder

    city: CityMap = sc.city()
    out_dir.mkdir(parents=True, exist_ok=True)
    work = out_dir / f"work-{controller}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    endpoint = zenoh_listen or f"tcp/127.0.0.1:{free_port()}"
    rng = np.random.default_rng(sc.seed)
    battery_params = BatteryParams.load()
    mocap = VirtualMocap(MocapParams(sc.mocap_rate_hz, sc.mocap_noise_pos_m, sc.mocap_noise_yaw_rad,
                                     sc.mocap_latency_s), rng)
    dt = 1.0 / sc.control_hz
    substeps = round(dt / SUBSTEP_S)
    duration = duration_s if duration_s is not None else sc.duration_s

    cars: list[SimCar] = []
    for group, prefix in ((sc.main, "m"), (sc.secondary, "s")):
        road = city.road(group.road)
        for k, station in enumerate(group.stations()):
            s0 = road.normalize(station)
            pt = road.point_at(s0)
            cid = f"{prefix}{k + 1}"
            cars.append(SimCar(cid, group.road, s0, Body(pt.x_m, pt.y_m, pt.heading_rad),
                               Battery(battery_params), make_target(firmware), CarTrace(cid, group.road),
                               last_station=s0))
    processes: dict[str, subprocess.Popen] = {}
    logs: list[Any] = []
    env = dict(os.environ, PYTHONUNBUFFERED="1")

    def spawn(name: str, argv: list[str]) -> subprocess.Popen:
        log = (work / f"{name}.log").open("w")
        logs.append(log)
        proc = subprocess.Popen([sys.executable, "-m", "udssc.cli", *argv], stdout=log, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True, preexec_fn=_die_with_parent)
        processes[name] = proc
        return proc

    recorder = None
    t_wall0 = time.perf_counter()
    try:
        mf_cfg = work / "mainframe.toml"
        write_toml(mf_cfg, _mainframe_config(sc, endpoint, {c.car_id: c.road for c in cars}))
        spawn("mainframe", ["mainframe", "--config", str(mf_cfg)])
        with zenoh.open(z.make_config("client", connect=[endpoint])) as session:
            lockstep = Lockstep()
            infos = InfoLog()
            subs = [session.declare_subscriber(z.KEY_ALL_SIM_READY, lockstep.on_sample),
                    session.declare_subscriber(z.KEY_ALL_INFO, infos.on_sample)]
            if record:
                recorder = Recorder(session, out_dir / (record_name or "run.mcap"))
                recorder.start()
            pubs = {c.car_id: session.declare_publisher(z.key_sim_pose_input(c.car_id)) for c in cars}
            clock_mf = session.declare_publisher(z.KEY_SIM_CLOCK_MAINFRAME)
            clock_cars = session.declare_publisher(z.KEY_SIM_CLOCK_CARS)
            fleet = session.declare_publisher(z.key_fleet_cmd(None))
            for c in cars:
                c.target.start()
                cfg = work / f"{c.car_id}.toml"
                write_toml(cfg, _car_config(sc, c, controller, endpoint))
                spawn(c.car_id, ["car", "--config", str(cfg)])
            names = {c.car_id for c in cars}
            # step 0: every car has joined (session open, subscribers declared) and the router knows
            # the subscribers of our triggers (a sample put before that is silently dropped)
            lockstep.wait(0, names, processes, timeout_s=60.0)
            _wait_matching([clock_mf, clock_cars, fleet, *pubs.values()], processes)
            result = _loop(sc, city, cars, mocap, pubs, clock_mf, clock_cars, fleet, lockstep, processes,
                           dt=dt, substeps=substeps, duration=duration, realtime=realtime, progress=progress)
            if recorder:
                recorder.stop()
            for s in subs:
                s.undeclare()
            clock_cars.put(z.encode(z.SimClock(result["steps"] + 1, result["t_end"], dt, running=False)))
    finally:
        for proc in processes.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in processes.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        for c in cars:
            c.target.stop()
        for log in logs:
            log.close()
    wall = time.perf_counter() - t_wall0
    for c in cars:
        _attach_reference(c, infos.take(c.car_id))
    report = build_report(
        controller=controller, seed=sc.seed, firmware=firmware, params=sc.report_params(),
        traces=[c.trace for c in cars], city=city, realtime_factor=result["t_end"] / max(result["loop_wall_s"], 1e-9),
        wall_s=wall,
        extra={"sim_time_s": round(result["t_end"], 6), "steps": result["steps"],
               "counters": {"info_rejected": infos.stats.rejected_total,
                            "ready_rejected": lockstep.stats.rejected_total},
               "recording": {"samples": recorder.written if recorder else 0}},
    )
    return report


def _wait_matching(publishers: list[Any], processes: dict, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(p.matching_status.matching for p in publishers):
        if time.monotonic() > deadline:
            raise SimError("the mainframe and the cars did not subscribe to the simulator's keys in time")
        for name, proc in processes.items():
            if proc.poll() is not None:
                raise SimError(f"{name} exited with code {proc.returncode} before the start")
        time.sleep(0.02)  # matching status has no blocking wait in zenoh-python 1.10


def _attach_reference(car: SimCar, infos: list[z.InfoSet]) -> None:
    tr = car.trace
    seen: set[float] = set()
    first_pass_done = False
    for info in infos:
        if info.t_s in seen:
            continue
        seen.add(info.t_s)
        if info.region in ("control", "merge") or info.queue_i:
            tr.ref_t.append(info.t_s)
            tr.ref_p.append(info.p_ref_m)
            tr.ref_v.append(info.v_ref_mps)
            tr.ref_u.append(info.u_ref_mps2)
        if info.queue_i and not tr.queue_index:
            tr.queue_index = info.queue_i
        if info.region == "merge":
            first_pass_done = True
        if info.t_m_s and info.region == "control" and not first_pass_done:
            tr.planned_tm = info.t_m_s  # the last plan before the car first enters the merging zone
            tr.feasible = tr.feasible and info.feasible


def _loop(sc: Scenario, city: CityMap, cars: list[SimCar], mocap: VirtualMocap, pubs: dict, clock_mf: Any,
          clock_cars: Any, fleet: Any, lockstep: Lockstep, processes: dict, *, dt: float, substeps: int,
          duration: float, realtime: bool, progress: bool) -> dict:
    names = {c.car_id for c in cars}
    zone = city.merging_zones[0]
    exit_p = zone.control_length_m + zone.length_m
    bodies = [c.body for c in cars]
    track_m = load_vehicle_model().track_m
    start_step = max(1, round(sc.settle_s / dt))
    max_steps = round(sc.max_duration_s / dt)
    all_done_step: int | None = None
    t = 0.0
    step = 0
    wall0 = time.perf_counter()
    bar = _Progress(max_steps if duration <= 0 else round(duration / dt), enabled=progress)
    entry = {c.car_id: None for c in cars}
    while step < max_steps:
        step += 1
        # 1. firmware + bodies, 1 kHz substeps; the first waits for the cars' serial bytes
        for k in range(substeps):
            ts = (step - 1) * dt + (k + 1) * SUBSTEP_S
            for c in cars:
                gt = c.target.step(SUBSTEP_S, host_bytes=c.serial_bytes if k == 0 else None)
                c.body.integrate(gt.speed_mps[0], gt.speed_mps[1], track_m, SUBSTEP_S)
                c.battery.step(gt.pwm, gt.speed_mps, SUBSTEP_S)
            mocap.capture(ts, bodies)
        t = round(step * dt, 9)
        # 2. motion capture -> mainframe, then its trigger
        for frame in mocap.deliver(t):
            c = cars[frame.car_index]
            pubs[c.car_id].put(z.encode(z.Pose(c.car_id, frame.t_capture_s, frame.x_m, frame.y_m, frame.yaw_rad,
                                               t_publish_s=t)))
        if step == start_step:
            fleet.put(z.encode(z.FleetCommand("start", t, "scenario start", sc.name)))
        clock_mf.put(z.encode(z.SimClock(step, t, dt)))
        lockstep.wait(step, {"mainframe"}, processes)
        # 3. the cars' trigger
        clock_cars.put(z.encode(z.SimClock(step, t, dt)))
        ready = lockstep.wait(step, names, processes)
        for c in cars:
            c.serial_bytes = ready[c.car_id].serial_bytes_written
            _record(c, city, t)
            if entry[c.car_id] is None:
                entry[c.car_id] = city.first_entry_station(c.road, c.trace.station[0])
        done = all(c.trace.station[-1] - entry[c.car_id] >= exit_p + 0.05 for c in cars)
        if done and all_done_step is None:
            all_done_step = step
        bar.update(step, t)
        if realtime:
            lag = wall0 + t - time.perf_counter()
            if lag > 0:
                time.sleep(lag)
        if run_over(step, t, dt, duration, all_done_step):
            break
    bar.close()
    return {"t_end": t, "steps": step, "loop_wall_s": time.perf_counter() - wall0}


def run_over(step: int, t: float, dt: float, duration: float, all_done_step: int | None) -> bool:
    """The end of a run (both engines): the requested duration, or 0.5 s after every car merged."""
    if duration > 0:
        return t >= duration - 1e-9
    return all_done_step is not None and step >= all_done_step + round(0.5 / dt)


def _record(c: SimCar, city: CityMap, t: float) -> None:
    road = city.road(c.road)
    tr = c.trace
    # near the last station: the full-road search costs more than the rest of the record
    proj = road.project(c.body.x_m, c.body.y_m, c.body.yaw_rad, near_s=c.last_station if tr.station else None,
                        window_m=0.5 if tr.station else None)
    if tr.station:
        advance = road.advance(c.last_station, proj.station_m)
        if advance > road.length_m / 2:  # a small backwards move across the wrap
            advance -= road.length_m
        s = tr.station[-1] + advance
    else:
        s = c.start_station_m
    c.last_station = proj.station_m
    tr.t.append(t)
    tr.x.append(c.body.x_m)
    tr.y.append(c.body.y_m)
    tr.yaw.append(c.body.yaw_rad)
    tr.v.append(c.body.v_mps)
    tr.station.append(s)
    tr.soc.append(c.battery.soc)
    tr.drawn_mah.append(c.battery.drawn_mah)


class _Progress:
    def __init__(self, total: int, enabled: bool) -> None:
        self.enabled = (enabled and sys.stderr.isatty()) or (enabled and os.environ.get("UDSSC_PROGRESS") == "1")
        self.total = total
        self._bar = None
        if self.enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit="step", desc="sim", leave=False)

    def update(self, step: int, t: float) -> None:
        if self._bar is not None:
            self._bar.n = min(step, self.total)
            self._bar.set_postfix_str(f"t={t:.2f}s", refresh=False)
            self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def summary_table(reports: list[dict]) -> str:
    rows = [("controller", "merge s", "saving", "sum u^2", "mAh", "collisions", "lat.confl", "min gap m",
             "track rms mm", "RTF")]
    base = next((r for r in reports if r["controller"] == "baseline"), None)
    for r in reports:
        saving = ""
        if base and r is not base and r["merge_completion_s"] and base["merge_completion_s"]:
            saving = f"{100 * (1 - r['merge_completion_s'] / base['merge_completion_s']):.1f} %"
        rms = [v["tracking_rms_m"] for v in r["vehicles"] if v["tracking_rms_m"] is not None]
        rows.append((r["controller"], _f(r["merge_completion_s"]), saving, _f(r["energy"]["sum_u2"], 4),
                     _f(r["energy"]["battery_mAh"], 2), str(r["collisions"]), str(r["lateral_conflicts"]),
                     _f(r["min_rear_gap_m"], 3), _f(1000 * max(rms), 2) if rms else "-",
                     _f(r["realtime_factor"], 2)))
    if base is not None and len(reports) > 1:
        # the seed's measurement on real cars (§IV), for comparison: the other columns were not reported
        rows.append(("seed: baseline", _f(SEED_BASELINE_S), "", "-", "-", "-", "-", "-", "-", "-"))
        rows.append(("seed: optimal", _f(SEED_OPTIMAL_S), f"{100 * (1 - SEED_OPTIMAL_S / SEED_BASELINE_S):.1f} %",
                     "-", "-", "-", "-", "-", "-", "-"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)) for row in rows)


def _f(v: float | None, nd: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"
