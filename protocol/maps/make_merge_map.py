"""Write ``merge.json``: the seed's merging experiment (§IV) as two closed loops.

The main road is a stadium loop whose bottom straight carries the merging zone; the
secondary road leaves the main road after the merging zone, loops below it and rejoins
tangentially at the merging-zone entry, so cars can circle the merge as in the seed.
L = 1.0 m and S = 0.4 m are the values of the original UDSSC merging code.

    python -m protocol.maps.make_merge_map
"""

from __future__ import annotations

import json
import math
from pathlib import Path

L_M, S_M = 1.0, 0.4
OUT = Path(__file__).resolve().parent / "merge.json"


def chain(start: tuple[float, float, float], parts: list[tuple]) -> list[dict]:
    """Turn relative parts ("line", length) / ("arc", radius, sweep_deg) into absolute segments."""
    x, y, h = start
    out = []
    for part in parts:
        seg = {"type": part[0], "start": [round(x, 12), round(y, 12)], "heading_deg": round(math.degrees(h), 12)}
        if part[0] == "line":
            seg["length_m"] = part[1]
            x, y = x + part[1] * math.cos(h), y + part[1] * math.sin(h)
        else:
            r, sweep = part[1], math.radians(part[2])
            seg["radius_m"], seg["sweep_deg"] = r, part[2]
            k = math.copysign(1 / r, sweep)
            h1 = h + sweep
            x, y = x + (math.sin(h1) - math.sin(h)) / k, y - (math.cos(h1) - math.cos(h)) / k
            h = h1
        out.append(seg)
    return out


def _separation_distance(r: float, a: float, leg: float, lane_width: float) -> float:
    """Distance before the merging zone at which the secondary road is one lane width from the
    main road's centre line (it joins along an arc of radius r and angle a after a straight leg)."""
    arc = r * a
    if r * (1 - math.cos(a)) >= lane_width:
        return round(r * math.acos(1 - lane_width / r), 4)
    return round(arc + (lane_width - r * (1 - math.cos(a))) / math.sin(a), 4)


def build() -> dict:
    # main: bottom straight from x = -1.5 to 1.0 (merging zone at x in [0, 0.4]), radius 0.6 ends
    main = chain((-1.5, 0.0, 0.0), [("line", 2.5), ("arc", 0.6, 180), ("line", 2.5), ("arc", 0.6, 180)])
    # secondary: starts at the merging-zone entry (0, 0) heading +x, shares the merging zone,
    # turns right (clockwise) away below the main road and comes back, symmetric about x = S/2
    r, alpha, leg = 0.4, 45.0, 0.3
    a = math.radians(alpha)
    # x after [line S, arc -alpha, line leg, arc -(180 - alpha)]: the two arcs' x shifts cancel
    x_after = S_M + leg * math.cos(a)
    bottom = 2 * (x_after - S_M / 2)  # the bottom straight is centred under the merging zone
    secondary = chain(
        (0.0, 0.0, 0.0),
        [
            ("line", S_M),
            ("arc", r, -alpha),
            ("line", leg),
            ("arc", r, -(180 - alpha)),
            ("line", round(bottom, 12)),
            ("arc", r, -(180 - alpha)),
            ("line", leg),
            ("arc", r, -alpha),
        ],
    )
    sec_length = S_M + 2 * r * a + 2 * leg + 2 * r * (math.pi - a) + bottom
    stop_line = _separation_distance(r, a, leg, lane_width=0.1524)
    return {
        "schema": "udssc.map/1",
        "name": "merge",
        "doc": "Seed §IV merging experiment: main road (stadium loop) and secondary road (loop below) "
        "sharing one merging zone of length S = 0.4 m; control zones of length L = 1.0 m on both roads.",
        "lane_width_m": 0.1524,
        "roads": [
            {"id": "main", "closed": True, "lane_offsets_m": [0.0], "segments": main},
            {"id": "secondary", "closed": True, "lane_offsets_m": [0.0], "segments": secondary},
        ],
        "merging_zones": [
            {
                "id": "merge1",
                "length_m": S_M,
                "control_length_m": L_M,
                "entries": [
                    {"road": "main", "merge_start_m": 1.5, "stop_line_m": stop_line},
                    # the secondary road starts at the merging zone: its entry is station 0 (= length)
                    {"road": "secondary", "merge_start_m": round(sec_length, 12), "stop_line_m": stop_line},
                ],
            }
        ],
    }


def main() -> None:
    OUT.write_text(json.dumps(build(), indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
