"""``python -m protocol.maps [--check]``: regenerate every generated map, or check none is stale.

The maps are written by scripts (``make_merge_map``, ``make_city_map``) so their geometry is
computed, not typed; this is the one command that rewrites them all, and with ``--check`` (for
``make check-generated``, next to ``python -m protocol.gen --check``) it fails when a map file
differs from what its script builds: someone edited the JSON by hand or changed the script
without rerunning it.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from protocol.maps import make_city_map, make_merge_map

HERE = Path(__file__).resolve().parent
GENERATED: dict[str, Callable[[], dict]] = {"merge.json": make_merge_map.build, "city.json": make_city_map.build}


def stale(directory: Path = HERE) -> list[Path]:
    """The map files whose content (as JSON) differs from what their generator builds."""
    out = []
    for name, build in GENERATED.items():
        path = directory / name
        try:
            current = json.loads(path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            current = None
        if current != json.loads(json.dumps(build())):
            out.append(path)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="regenerate the bundled maps (merge.json, city.json)")
    parser.add_argument("--check", action="store_true", help="exit 1 if a generated map is stale (never writes)")
    args = parser.parse_args(argv)
    if args.check:
        bad = stale()
        for path in bad:
            print(f"stale generated map: {path} (run: python -m protocol.maps)", file=sys.stderr)
        return 1 if bad else 0
    for name, build in GENERATED.items():
        (HERE / name).write_text(json.dumps(build(), indent=1) + "\n")
        print(f"wrote {HERE / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
