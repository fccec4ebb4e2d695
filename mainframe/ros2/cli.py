"""``udssc ros2 bridge``: argument parsing only (the bridge is :class:`mainframe.ros2.bridge.Ros2Bridge`)::

    udssc ros2 bridge [--connect EP] [--map NAME] [--pki DIR [--cert-name operator]] [--clock auto|sim|wall]
                      [--cars-hz HZ] [--duration S] [--ros-args ...]
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from mainframe.config import DEV_ENDPOINT

RVIZ_CONFIG = Path(__file__).parent / "udssc.rviz"


def bridge_run(connect: Sequence[str] = (DEV_ENDPOINT,), *, city_name: str = "merge", pki: str | Path | None = None,
               cert_name: str = "operator", clock: str = "auto", cars_hz: float = 10.0,
               duration_s: float | None = None, stop: threading.Event | None = None,
               ros_args: Sequence[str] = (), connect_timeout_s: float = 3.0) -> int:
    """Run the bridge until ``stop`` is set, ``duration_s`` passes or SIGINT/SIGTERM; with ``pki``
    the session is mTLS with the certificate ``cert_name`` of that ``udssc pki`` directory."""
    from mainframe.cli import install_stop_handlers
    from mainframe.ros2.bridge import Ros2Bridge
    from mainframe.router import open_client
    from protocol.citymap import load_map

    city = load_map(city_name)
    tls = None
    if pki is not None:
        from mainframe.pki import files_for

        tls = files_for(pki, cert_name)
    stop = stop or threading.Event()
    install_stop_handlers(stop)
    with open_client(list(connect), connect_timeout_ms=int(connect_timeout_s * 1000), tls=tls) as session, \
            Ros2Bridge(session, city, clock=clock, cars_hz=cars_hz, ros_args=ros_args) as bridge:
        print(f"ROS 2 bridge on {', '.join(connect)} (map {city_name}; rviz2 -d {RVIZ_CONFIG})", flush=True)
        stop.wait(duration_s)
        stats = dict(bridge.stats)
    print("bridge: " + ", ".join(f"{k} {v}" for k, v in sorted(stats.items())), flush=True)
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="udssc ros2 bridge", description="The Zenoh contract as ROS 2 topics; fleet "
                                "commands as ROS 2 services (docs/ros2.md).")
    p.add_argument("--connect", action="append", help=f"router endpoint (default {DEV_ENDPOINT}, repeatable)")
    p.add_argument("--connect-timeout", type=float, default=3.0, help="seconds to reach the router")
    p.add_argument("--map", default="merge", help="bundled map name or .json file (the mainframe's map)")
    p.add_argument("--pki", help="`udssc pki` directory: connect over mTLS with an operator certificate")
    p.add_argument("--cert-name", default="operator", help="the certificate's name in --pki (default operator)")
    p.add_argument("--clock", choices=("auto", "sim", "wall"), default="auto",
                   help="auto: publish /clock and use_sim_time once the simulator's clock is seen (default)")
    p.add_argument("--cars-hz", type=float, default=10.0, help="rate of the car markers (default 10)")
    p.add_argument("--duration", type=float, help="seconds to run (default: until SIGINT/SIGTERM)")
    p.add_argument("--ros-args", nargs=argparse.REMAINDER, default=[], help="passed to rclpy (e.g. -r __ns:=/lab)")
    return p


def main(argv: list[str] | None = None) -> int:
    """``udssc ros2 bridge ...`` (``udssc ros2 rviz-config`` prints the rviz2 file's path)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["rviz-config"]:
        print(RVIZ_CONFIG)
        return 0
    if argv[:1] != ["bridge"]:
        print("usage: udssc ros2 bridge [--connect EP] [--map NAME] [--pki DIR] [--clock auto|sim|wall] ...\n"
              "       udssc ros2 rviz-config     # the path of the rviz2 configuration", file=sys.stderr)
        return 0 if argv[:1] in (["-h"], ["--help"]) else 2
    a = _parser().parse_args(argv[1:])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if a.duration is not None and not a.duration > 0:
        print("udssc ros2 bridge: --duration must be > 0", file=sys.stderr)
        return 2
    try:
        return bridge_run(a.connect or [DEV_ENDPOINT], city_name=a.map, pki=a.pki, cert_name=a.cert_name,
                          clock=a.clock, cars_hz=a.cars_hz, duration_s=a.duration, ros_args=a.ros_args,
                          connect_timeout_s=a.connect_timeout)
    except ImportError as exc:  # RosUnavailable
        print(f"udssc ros2 bridge: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:  # a map, a missing certificate
        print(f"udssc ros2 bridge: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # zenoh.ZError: no router there, or a TLS refusal
        from mainframe.cli import zenoh_error_text

        print(f"udssc ros2 bridge: cannot reach the router {', '.join(a.connect or [DEV_ENDPOINT])}: "
              f"{zenoh_error_text(exc)}", file=sys.stderr)
        return 1
