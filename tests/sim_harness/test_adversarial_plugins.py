"""Untrusted controller code on the ten-car run, in both engines: a plugin that raises, returns NaN,
announces t_m = 10⁹ s, commands ±50 m/s², takes 50 ms of CPU per call or answers at random. Every
car drives on (the sandbox's fallback, the shield), nobody collides or comes near, the report is
written and counts what each car's plugin did."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

CHAOS = '''
import math
import random
import time

from pi_runtime.controllers.api import Decision, Share
from pi_runtime.controllers.optimal import OptimalController

KINDS = ("raise", "nan", "t_m_1e9", "plus_50", "minus_50", "slow", "random")


class Chaos(OptimalController):
    """Each car misbehaves its own way (by its id), once it is in the control zone."""

    promises_bounds = False  # (it promises nothing)

    def __init__(self, params=None):
        super().__init__(params)
        self.rng = random.Random(7)

    def decide(self, ctx, memo):
        kind = KINDS[sum(map(ord, ctx.car_id)) % len(KINDS)]
        if ctx.pos.p_m < 0.3:
            return super().decide(ctx, memo)
        if kind == "raise":
            raise RuntimeError("chaos: a bug in the plugin")
        if kind == "nan":
            return Decision(math.nan)
        if kind == "t_m_1e9":
            return Decision(0.0, share=Share(1, 1, 1e9))
        if kind == "plus_50":
            return Decision(50.0)
        if kind == "minus_50":
            return Decision(-50.0)
        if kind == "slow":
            t0 = time.thread_time()
            while time.thread_time() - t0 < 0.05:
                pass
            return super().decide(ctx, memo)
        return Decision(self.rng.uniform(-50, 50), share=Share(self.rng.randint(0, 3), self.rng.randint(0, 2),
                                                               self.rng.uniform(-10, 1e6)))
'''


def _install_chaos(root: Path) -> Path:
    """A distribution registering ``chaos`` under udssc.controllers, as pip would leave it."""
    info = root / "chaos_plugin-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: chaos-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[udssc.controllers]\nchaos = chaos_plugin:Chaos\n")
    (root / "chaos_plugin.py").write_text(textwrap.dedent(CHAOS))
    return root


@pytest.mark.parametrize("engine", ["fast", pytest.param("full", marks=pytest.mark.slow)])
def test_that_no_plugin_can_make_its_car_collide_or_crash_the_run(tmp_path: Path, engine: str) -> None:
    root = _install_chaos(tmp_path / "site")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), *(p for p in sys.path if p)])}
    out = tmp_path / engine
    run = subprocess.run([sys.executable, "-m", "udssc.cli", "sim", "merge", "--engine", engine, "--controller",
                          "chaos", "--max-duration", "90", "--out", str(out), "--no-progress"],
                         env=env, capture_output=True, text=True, timeout=280)
    # the cars its faults left standing in the zone (the fallback's stop) are named, and nothing else
    named = [line for line in run.stderr.splitlines() if line.startswith("udssc sim merge: chaos:")]
    assert all("stall" in line for line in named), run.stderr[-2000:]
    assert run.returncode == (3 if named else 0), run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["collisions"] == 0 and report["near_misses"] == 0, report["safety_events"]
    cars = report["vehicles"]
    total = {k: sum(v[k] for v in cars) for k in ("plugin_errors", "plugin_overruns", "fallbacks")}
    assert total["plugin_errors"] >= 5 and total["plugin_overruns"] >= 1 and total["fallbacks"] >= 6, total
    assert report["all_merged"], [(v["id"], v["tf"]) for v in cars]  # the fallback brought every car through

