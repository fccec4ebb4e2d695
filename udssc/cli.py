"""``udssc <command> ...``: one console script, each command owned by its component package.

The table maps a command to ``module:function``; the function takes the remaining argv and
returns an exit code. Modules are imported lazily so ``udssc flash`` on a Pi does not import
the simulator.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "car": ("pi_runtime.cli:main", "run the on-board program of one car"),
    "flash": ("pi_runtime.flash:main", "flash a Zumo with avrdude (1200-baud touch, AVR109)"),
    "mainframe": ("mainframe.cli:main", "run the mainframe: Zenoh router, poses, coordinator, fleet"),
    "estop": ("mainframe.cli:estop_main", "emergency-stop every car (or one with --car)"),
    "record": ("mainframe.cli:record_main", "record every udssc/v1/** sample to an MCAP file"),
    "replay": ("mainframe.cli:replay_main", "play the poses of a recording back into a running system"),
    "pki": ("mainframe.pki:main", "the fleet CA and mTLS certificates: init, issue, csr, sign, revoke, list"),
    "fleet": ("mainframe.fleetcheck:main", "`udssc fleet check`: is every car alive, on its firmware, seen and ready"),
    "calibrate": ("pi_runtime.calibrate:main", "drive this car on the mat and measure its wheels, track and marker"),
    "sim": ("sim_harness.cli:main", "simulation: `udssc sim merge` runs the seed's merging experiment"),
    "controllers": ("pi_runtime.controllers.cli:main", "list the installed merging controllers (plugins)"),
    "ros2": ("mainframe.ros2.cli:main", "`udssc ros2 bridge`: the city as ROS 2 topics, fleet commands as services"),
    "map": ("protocol.mapview:main", "`udssc map show NAME --out FILE.png`: draw a map (roads, lanes, zones, routes)"),
}


# the install (pyproject's extras) each command needs beyond the base; a car installs only udssc[car]
ROLE_OF = {"car": "car", "flash": "car", "calibrate": "car", "fleet": "car", "mainframe": "mainframe",
           "estop": "mainframe", "record": "mainframe", "replay": "mainframe", "pki": "mainframe", "sim": "sim",
           "map": "sim", "ros2": "ros2", "controllers": "car"}
OWN_PACKAGES = frozenset({"protocol", "pi_runtime", "mainframe", "sim_harness", "udssc"})


def _usage() -> str:
    lines = ["usage: udssc <command> [options]", "", "commands:"]
    width = max(map(len, COMMANDS))
    lines += [f"  {name:<{width}} {help_text}" for name, (_, help_text) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"udssc: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, func_name = COMMANDS[name][0].split(":")
    try:  # (the commands import what they need lazily: a missing package shows up in the call too)
        return int(getattr(importlib.import_module(module_name), func_name)(rest) or 0)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if not missing or missing in OWN_PACKAGES:
            raise
        role = ROLE_OF.get(name, "dev")
        print(f"udssc {name}: needs the Python package {missing!r}, which this install does not have: "
              f"pip install 'udssc[{role}]' (a car installs udssc[car] only)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
