"""Command-line entry points: ``udssc mainframe|estop|record|replay``.

Argument parsing lives here and only here; each command calls a ``*_run(config, …)`` function
that tests call in-process. Fleet commands are subcommands of ``udssc mainframe``::

    udssc mainframe [run] --config mainframe.toml [--listen EP] [--map M] [--pose-source S]
    udssc mainframe start [--scenario NAME] [--car ID] [--connect EP]
    udssc mainframe stop  [--car ID] [--connect EP]
    udssc mainframe status [--connect EP]          # print the next FleetStatus
    udssc estop [--car ID] [--connect EP]          # = udssc mainframe estop
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mainframe.config import DEV_ENDPOINT, ConfigError, MainframeConfig, load_config
from udssc.stopping import MAINFRAME_STOP_GRACE_S, StopSignals

log = logging.getLogger("udssc.mainframe")

FLEET_SUBCOMMANDS = ("start", "stop", "estop", "status")


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT/SIGTERM set ``stop``: the command ends cleanly (recordings are finished, sessions
    closed), and in any case within ``MAINFRAME_STOP_GRACE_S`` (exit 128 + the signal, every thread's
    traceback on stderr: a stuck stop never leaves a router or a recorder behind)."""
    if threading.current_thread() is threading.main_thread():
        StopSignals(stop, MAINFRAME_STOP_GRACE_S).install()


# ---------------------------------------------------------------------------- mainframe


def mainframe_run(config: MainframeConfig, *, stop: threading.Event | None = None,
                  foxglove: tuple[str, int] | None = None, web: tuple[str, int] | None = None,
                  web_token: str | None = None, web_token_file: Path | None = None,
                  web_tls: tuple[Path, Path] | None = None, foxglove_origins: Sequence[str] = ()) -> int:
    """Run the mainframe until ``stop`` is set (or SIGINT/SIGTERM); with ``foxglove`` / ``web``
    (host, port) also the Foxglove live view and the operator page, on the router's session.

    Both views need the operator token (``web_token``; a fresh one for this run when None), and
    TLS (``web_tls``: certificate, key) on any address but loopback. The token is printed in the
    views' addresses unless it came from ``web_token_file`` (then the file is named instead)."""
    import zenoh

    from mainframe.app import Mainframe
    from mainframe.web.access import new_token

    stop = stop or threading.Event()
    token = web_token or new_token()
    cert, key = web_tls if web_tls is not None else (None, None)
    # a name revoked while the router runs: Zenoh 1.10 builds its access control once, so the
    # router (and the views on its session) re-open without the name; every car's link drops and
    # comes back within about a second
    revoked = threading.Event()
    views: list[Any] = []

    def announce(what: str, url: str) -> None:
        where = f"{url.split('?')[0].split('#')[0]} (token in {web_token_file})" if web_token_file else url
        print(f"{what} on {where}", flush=True)

    def open_all(first: bool) -> Any:
        try:
            mf = Mainframe(config, on_revoked=lambda _names: revoked.set()).start()
        except zenoh.ZError as exc:
            raise RouterOpenError(f"cannot open the router on {', '.join(config.router.listen)}: "
                                  f"{zenoh_error_text(exc)}") from exc
        except ConfigError as exc:  # a certificate or revocation list that cannot serve
            raise RouterOpenError(str(exc)) from exc
        try:
            if foxglove is not None:
                from mainframe.live import FOXGLOVE_APP_ORIGINS, LiveView

                views.append(LiveView(mf.session, mf.city, *foxglove, token=token, tls_cert=cert, tls_key=key,
                                      origins=(*FOXGLOVE_APP_ORIGINS, *foxglove_origins)).start())
                if first:
                    announce("Foxglove live view", views[-1].url)
            if web is not None:
                from mainframe.web.server import OperatorPage

                views.append(OperatorPage(mf.session, mf.city, *web, token=token, tls_cert=cert,
                                          tls_key=key).start())
                if first:
                    announce("operator page", views[-1].url)
        except Exception as exc:  # LiveViewError / PageError: a port in use, a LAN address without TLS
            close_all(mf)
            raise RouterOpenError(str(exc)) from exc
        return mf

    def close_all(mf: Any) -> None:
        for view in reversed(views):
            view.stop()
        views.clear()
        mf.stop()

    mf = open_all(first=True)
    try:
        install_stop_handlers(stop)
        print(f"mainframe listening on {', '.join(config.router.listen)} (poses: {config.poses.source}, "
              f"clock: {config.clock})", flush=True)
        while not stop.wait(0.5):
            if mf.wait(0):  # the loop crashed
                print("udssc mainframe: the mainframe loop crashed (see the log above); stopping",
                      file=sys.stderr)
                return 1
            if revoked.is_set():
                revoked.clear()
                log.warning("a certificate was revoked: re-opening the router without it")
                close_all(mf)
                mf = open_all(first=False)
    finally:
        close_all(mf)
    return 0


def fleet_command_run(cmd: str, *, car: str | None = None, scenario: str = "", reason: str = "",
                      connect: Sequence[str] = (DEV_ENDPOINT,), repeat: int = 3,
                      connect_timeout_s: float = 3.0) -> str:
    """Publish start/stop/estop; returns the key it went to (raises zenoh.ZError without a router)."""
    from mainframe.fleet import make_command, send_command
    from mainframe.router import open_client

    with open_client(list(connect), connect_timeout_ms=int(connect_timeout_s * 1000)) as session:
        return send_command(session, make_command(cmd, scenario=scenario, reason=reason), car, repeat=repeat)


def status_run(connect: Sequence[str] = (DEV_ENDPOINT,), timeout_s: float = 3.0,
               connect_timeout_s: float = 3.0) -> Any:
    """The next FleetStatus published by the mainframe, or None."""
    from mainframe.router import open_client
    from protocol.zenoh_v1 import KEY_FLEET_STATUS, DecodeStats, FleetStatus

    stats = DecodeStats()
    got: queue.Queue[Any] = queue.Queue()

    def on_status(sample: Any) -> None:
        st = stats.decode(FleetStatus, sample.payload.to_bytes())
        if st is not None:
            got.put(st)

    with open_client(list(connect), connect_timeout_ms=int(connect_timeout_s * 1000)) as session:
        sub = session.declare_subscriber(KEY_FLEET_STATUS, on_status)
        try:
            return got.get(timeout=timeout_s)
        except queue.Empty:
            return None
        finally:
            sub.undeclare()


def main(argv: list[str]) -> int:
    """``udssc mainframe ...``"""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if argv and argv[0] in FLEET_SUBCOMMANDS:
        return _fleet_main(argv[0], argv[1:])
    if argv and argv[0] == "run":
        argv = argv[1:]
    p = argparse.ArgumentParser(prog="udssc mainframe", description="Zenoh router, poses, coordinator, fleet. "
                                f"Subcommands: run (default), {', '.join(FLEET_SUBCOMMANDS)}.")
    p.add_argument("--config", type=Path, help="mainframe.toml (defaults are the development setup)")
    p.add_argument("--listen", action="append",
                   help="Zenoh endpoint to listen on (repeatable), overrides router.listen")
    p.add_argument("--map", help="bundled map name or .json file, overrides map")
    p.add_argument("--pose-source", choices=("mocap", "sim", "replay", "none"), help="overrides poses.source")
    p.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", metavar="[HOST:]PORT",
                   help="serve the Foxglove live view (default 127.0.0.1:8765; layout: mainframe/foxglove/)")
    p.add_argument("--web", nargs="?", const="127.0.0.1:8080", metavar="[HOST:]PORT",
                   help="serve the operator web page (default 127.0.0.1:8080; another address needs --web-cert)")
    p.add_argument("--web-token-file", type=Path, metavar="FILE",
                   help="the views' operator token: read from FILE (0600), or a new one written there if FILE "
                        "does not exist (default: a fresh token per run, printed in the views' addresses)")
    p.add_argument("--web-cert", type=Path, metavar="FILE",
                   help="TLS certificate (PEM) of the page and the live view, e.g. the PKI's mainframe.pem; "
                        "required off loopback")
    p.add_argument("--web-key", type=Path, metavar="FILE", help="the key of --web-cert")
    p.add_argument("--foxglove-origin", action="append", default=[], metavar="ORIGIN",
                   help="a browser origin allowed to open the live view besides https://app.foxglove.dev "
                        "(repeatable)")
    a = p.parse_args(argv)
    try:
        from mainframe.live import parse_host_port

        config = load_config(a.config) if a.config else MainframeConfig()
        config = config.with_overrides(listen=a.listen, map=a.map, pose_source=a.pose_source)
        check_startup(config)
        foxglove = parse_host_port(a.foxglove) if a.foxglove else None
        web = parse_host_port(a.web) if a.web else None
        token, web_tls = _view_access(a, web is not None or foxglove is not None)
    except (ConfigError, OSError, ValueError) as exc:  # MapError, RecordingError, AccessError are ValueErrors
        print(f"udssc mainframe: {exc}", file=sys.stderr)
        return 2
    try:
        return mainframe_run(config, foxglove=foxglove, web=web, web_token=token,
                             web_token_file=a.web_token_file if token else None, web_tls=web_tls,
                             foxglove_origins=a.foxglove_origin)
    except RouterOpenError as exc:
        print(f"udssc mainframe: {exc}", file=sys.stderr)
        return 1


def _view_access(a: argparse.Namespace, views: bool) -> tuple[str | None, tuple[Path, Path] | None]:
    """(token, (cert, key)) of the views from the options; ValueError (AccessError) naming the problem."""
    from mainframe.web.access import AccessError, token_from_file

    if (a.web_cert is None) != (a.web_key is None):
        raise AccessError("--web-cert and --web-key go together (the certificate and its key)")
    if not views:
        if a.web_token_file or a.web_cert or a.foxglove_origin:
            raise AccessError("--web-token-file, --web-cert and --foxglove-origin need --web or --foxglove")
        return None, None
    token = None
    if a.web_token_file is not None:
        token, created = token_from_file(a.web_token_file)
        if created:
            print(f"operator token written to {a.web_token_file} (0600)", flush=True)
    return token, (a.web_cert, a.web_key) if a.web_cert is not None else None


class RouterOpenError(RuntimeError):
    """The router could not listen where it was told (port in use, invalid endpoint, bad certificate)."""


def check_startup(config: MainframeConfig) -> None:
    """What can be checked before opening anything, with the file or key named: the map loads,
    a replay source is a readable recording (its first record is read)."""
    from protocol.citymap import MapError, load_map

    try:
        load_map(config.map)
    except FileNotFoundError as exc:
        raise MapError(f"map {config.map!r}: no such bundled map or file ({exc.filename})") from exc
    except MapError as exc:
        raise MapError(f"map {config.map!r}: {exc}") from exc
    if config.poses.source == "replay":
        from mainframe.recorder import RecordingError, read_messages

        path = Path(config.poses.replay.path)
        if not path.is_file():
            raise RecordingError(f"poses.replay.path: no such recording {str(path)!r}")
        next(iter(read_messages(path)), None)  # raises RecordingError when it is not an MCAP


def zenoh_error_text(exc: BaseException) -> str:
    """A ZError's message without the Rust source location it carries."""
    text = str(exc)
    return text.split(" at /", 1)[0].strip() if " at /" in text else text


def _fleet_main(cmd: str, argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog=f"udssc mainframe {cmd}")
    p.add_argument("--connect", action="append", help=f"router endpoint (default {DEV_ENDPOINT})")
    p.add_argument("--connect-timeout", type=float, default=3.0, help="seconds to reach the router")
    if cmd != "status":
        p.add_argument("--car", help="one car id (default: every car)")
        p.add_argument("--reason", default="", help="free text carried in the command")
    if cmd == "start":
        p.add_argument("--scenario", default="", help="scenario name the cars should run")
    a = p.parse_args(argv)
    connect = a.connect or [DEV_ENDPOINT]
    try:
        if cmd == "status":
            st = status_run(connect, connect_timeout_s=a.connect_timeout)
            if st is None:
                print("no FleetStatus within 3 s (is the mainframe running?)", file=sys.stderr)
                return 1
            for c in st.cars:
                print(f"{c.car_id:<12} {'alive' if c.alive else 'gone ':<6} {c.state:<9} {c.battery_mv:>6} mV "
                      f"fw {c.fw_version} sw {c.sw_version}")
            return 0
        key = fleet_command_run(cmd, car=a.car, scenario=getattr(a, "scenario", ""), reason=a.reason,
                                connect=connect, connect_timeout_s=a.connect_timeout)
    except Exception as exc:  # zenoh.ZError: no router
        print(f"udssc {cmd}: {exc}", file=sys.stderr)
        return 1
    print(f"{cmd} sent on {key}")
    return 0


def estop_main(argv: list[str]) -> int:
    """``udssc estop [--car ID] [--connect EP]``"""
    return _fleet_main("estop", argv)


# ---------------------------------------------------------------------------- record / replay


def record_run(output: Path, *, connect: Sequence[str] = (DEV_ENDPOINT,), duration_s: float | None = None,
               stop: threading.Event | None = None, progress_s: float = 0.0) -> Any:
    """Record until ``duration_s`` elapses or ``stop`` is set; returns RecorderStats."""
    from mainframe.recorder import Recorder
    from mainframe.router import open_client

    stop = stop or threading.Event()
    with open_client(list(connect)) as session:
        rec = Recorder(session, output).start()
        print(f"recording udssc/v1/** to {output}", flush=True)
        deadline = None if duration_s is None else time.monotonic() + duration_s
        try:
            while not stop.is_set():
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    break
                wait = progress_s if progress_s > 0 else 0.5
                stop.wait(wait if left is None else min(wait, left))
                if progress_s > 0:
                    print(f"progress: received {rec.received}", flush=True)
        finally:
            stats = rec.stop()
    print(f"recorded {stats.written} samples (received {stats.received}) on {stats.channels} channels "
          f"in {stats.duration_s:.1f} s to {stats.path}", flush=True)
    return stats


def record_main(argv: list[str]) -> int:
    """``udssc record -o run.mcap [--connect EP] [--duration S]``; ``udssc record export --ros2 run.mcap``"""
    if argv[:1] == ["export"]:
        from mainframe.ros2.bag import main as export_main

        return export_main(argv[1:])
    p = argparse.ArgumentParser(prog="udssc record", description="record every udssc/v1/** sample to MCAP")
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--connect", action="append")
    p.add_argument("--duration", type=float, help="seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--progress", type=float, default=0.0, help="print the received count every S seconds")
    a = p.parse_args(argv)
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        stats = record_run(a.output, connect=a.connect or [DEV_ENDPOINT], duration_s=a.duration, stop=stop,
                           progress_s=a.progress)
    except Exception as exc:
        print(f"udssc record: {exc}", file=sys.stderr)
        return 1
    return 0 if stats.written == stats.received else 1


def replay_main(argv: list[str]) -> int:
    """``udssc replay run.mcap [--connect EP] [--speed X] [--as-mocap] [--no-restamp]``"""
    from mainframe.recorder import replay
    from mainframe.router import open_client

    p = argparse.ArgumentParser(prog="udssc replay", description="play recorded poses back with their timing")
    p.add_argument("recording", type=Path)
    p.add_argument("--connect", action="append")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--as-mocap", action="store_true",
                   help="publish pose/<id> as sim/mocap/<id> (input of a mainframe with poses.source = sim)")
    p.add_argument("--no-restamp", action="store_true", help="keep the recorded capture times")
    a = p.parse_args(argv)
    if not a.speed > 0:
        print("udssc replay: --speed must be > 0", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        with open_client(a.connect or [DEV_ENDPOINT]) as session:
            st = replay(session, a.recording, speed=a.speed, as_mocap=a.as_mocap, restamp=not a.no_restamp, stop=stop)
    except Exception as exc:
        print(f"udssc replay: {exc}", file=sys.stderr)
        return 1
    print(f"replayed {st.published} samples in {st.duration_s:.1f} s (skipped {st.skipped})")
    return 0
