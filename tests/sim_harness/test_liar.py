"""A car that lies in its own information set, every field inside the contract's ranges, with its own
valid certificate: it stops in the merging zone but says it keeps driving, or that it has left. The
mainframe's supervisor names it from motion capture within a second, and the other cars' shields
keep everyone apart: no collision, no near miss (before the supervisor and the shields: 4 and 2
collisions in this run)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
NAMED_WITHIN_S = 1.0  # the supervisor's 0.5 s of disagreement, plus what a claim's tolerance takes


def _run(tmp_path: Path, engine: str, liar: str, how: str, secure: bool, *, shield: bool = True,
         ) -> tuple[dict, float, str]:
    site = tmp_path / "site"
    site.mkdir()
    # every Python process of the run imports this; only the liar's car process installs the lie
    (site / "sitecustomize.py").write_text(f"import sys\nsys.path.insert(0, {str(HERE)!r})\n"
                                           "import liar_patch\nliar_patch.install_from_environment()\n")
    began = tmp_path / "lie.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), *(p for p in sys.path if p)]),
           "UDSSC_TEST_LIAR": liar, "UDSSC_TEST_LIE": how, "UDSSC_TEST_LIAR_LOG": str(began)}
    out = tmp_path / "out"
    argv = ["sim", "merge", "--engine", engine, "--max-duration", "40", "--out", str(out), "--no-progress"]
    if not shield:
        scenario = tmp_path / "merge.toml"
        scenario.write_text((HERE.parents[1] / "sim_harness" / "scenarios" / "merge.toml").read_text()
                            + "\n[car.shield]\nenabled = false\n")
        argv += ["--scenario", str(scenario)]
    run = subprocess.run([sys.executable, "-m", "udssc.cli", *argv, *(["--secure"] if secure else [])],
                         env=env, capture_output=True, text=True, timeout=280)
    report = json.loads((out / "report.json").read_text())
    # the liar stands in the zone for good: the cars behind it cannot get through, and the exit says so
    assert run.returncode == 3 and "not every car got through its zones" in run.stderr, run.stderr[-2000:]
    return report, json.loads(began.read_text())["t_s"], run.stderr


@pytest.mark.parametrize(("engine", "liar", "how", "secure"), [
    ("fast", "s2", "driving", False),
    ("fast", "m2", "left", False),
    pytest.param("full", "s2", "driving", True, marks=pytest.mark.slow),  # (the other lie: fast only)
])
def test_that_a_lying_car_is_named_and_nobody_collides(tmp_path: Path, engine: str, liar: str, how: str,
                                                       secure: bool) -> None:
    report, lie_began_s, stderr = _run(tmp_path, engine, liar, how, secure)
    assert "collision" not in stderr and "near miss" not in stderr
    assert report["collisions"] == 0 and report["near_misses"] == 0, report["safety_events"]
    named = [e for e in report["supervisor_events"] if e["kind"] == "untrusted"]
    assert [e["car"] for e in named] == [liar], report["supervisor_events"]
    assert 0.0 < named[0]["t_s"] - lie_began_s <= NAMED_WITHIN_S
    assert sum(v["shield_interventions"] for v in report["vehicles"]) >= 1  # the shields stopped the others


def test_that_without_the_shields_the_lie_collides_and_the_mainframe_stops_the_cars_it_concerns(
        tmp_path: Path) -> None:
    # what the shields hold back happens when they are off; the mainframe's safety monitor then stops
    # both cars of each collision and near miss (a stop command to each, naming the other)
    report, _, stderr = _run(tmp_path, "fast", "s2", "driving", False, shield=False)
    assert report["collisions"] >= 1 and "collision" in stderr, report["safety_events"]
    reasons = {v["id"]: v["stop_reason"] for v in report["vehicles"]}
    partners: dict[str, set[str]] = {}
    for e in report["safety_events"]:
        partners.setdefault(e["a"], set()).add(e["b"])
        partners.setdefault(e["b"], set()).add(e["a"])
    for car, others in partners.items():  # each stopped, naming a car it touched or nearly did
        assert reasons[car].endswith("(mainframe safety stop)"), (car, reasons)
        assert reasons[car].split(" with ")[1].split(" ")[0] in others, (car, reasons[car], others)
    assert not any(r.endswith("(mainframe safety stop)") for c, r in reasons.items() if c not in partners)
