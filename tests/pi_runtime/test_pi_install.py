"""Installs by role: what ``udssc[car]`` holds, and that the car's commands need nothing else.

A car's Pi installs ``udssc[car]`` (pi_runtime/deploy/install.sh). Its modules must import no
mainframe or simulator dependency: the import test runs the car's commands in a fresh interpreter
where every installed top-level module outside the car's set is blocked, as it is absent on a Pi.
"""

from __future__ import annotations

import importlib.metadata as md
import json
import os
import re
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[2]
PROJECT = "udssc"
PROJECT_PACKAGES = ("pi_runtime", "protocol", "mainframe", "sim_harness", "udssc")

# what the issue found on every car and what only the mainframe, the simulator or the tests need
OFF_CAR = ("motioncapture", "matplotlib", "foxglove-sdk", "starlette", "uvicorn", "websockets", "mcap", "scipy",
           "dask", "distributed", "filterpy", "tqdm", "selenium", "protobuf", "pytest", "hypothesis", "mypy")


def project_requirements(extras: tuple[str, ...] = ()) -> list[Requirement]:
    """The base requirements plus those of ``extras``, self-references (``udssc[car]``) expanded."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    optional: dict[str, list[str]] = meta.get("optional-dependencies", {})
    out = [Requirement(r) for r in meta["dependencies"]]
    todo, seen = list(extras), set()
    while todo:
        extra = todo.pop()
        if extra in seen:
            continue
        seen.add(extra)
        assert extra in optional, f"pyproject.toml has no extra {extra!r} (has {sorted(optional)})"
        for text in optional[extra]:
            req = Requirement(text)
            if canonicalize_name(req.name) == PROJECT:
                todo.extend(req.extras)
            else:
                out.append(req)
    return out


def names(reqs: list[Requirement]) -> set[str]:
    return {canonicalize_name(r.name) for r in reqs}


def installed_closure(reqs: list[Requirement]) -> set[str]:
    """The distributions ``reqs`` pull in, transitively, as installed here (markers evaluated here)."""
    env = default_environment()
    out: set[str] = set()
    todo = [(r, ()) for r in reqs]
    while todo:
        req, extras = todo.pop()
        name = canonicalize_name(req.name)
        if req.marker is not None and not any(req.marker.evaluate({**env, "extra": e}) for e in (extras or ("",))):
            continue
        if name in out:
            continue
        out.add(name)
        dist = md.distribution(name)  # every requirement of the car is installed in the test venv
        todo += [(Requirement(t), tuple(req.extras)) for t in dist.requires or ()]
    return out


def test_that_the_car_extra_is_what_the_car_commands_need_and_nothing_off_car() -> None:
    car = names(project_requirements(("car",)))
    assert {"pyserial", "eclipse-zenoh", "numpy", "orjson", "cobs", "mypy-extensions", "cryptography"} <= car
    assert car.isdisjoint(OFF_CAR), sorted(car & set(OFF_CAR))


def test_that_the_base_install_is_only_what_every_role_imports() -> None:
    base = names(project_requirements())
    assert base == {"numpy", "orjson", "cobs", "mypy-extensions"}


def test_that_each_role_gets_its_own_set_and_dev_gets_every_one_but_ros2() -> None:
    car, mainframe, sim = (names(project_requirements((r,))) for r in ("car", "mainframe", "sim"))
    assert {"motioncapture", "mcap", "foxglove-sdk", "starlette", "uvicorn", "cryptography"} <= mainframe
    assert "pyserial" not in mainframe
    assert car | mainframe | {"matplotlib", "tqdm"} <= sim  # the simulator runs real cars and a real mainframe
    dev = names(project_requirements(("dev",)))
    assert sim | names(project_requirements(("sweep-dask",))) | {"pytest", "filterpy", "scipy", "mypy"} <= dev
    assert not any(n.startswith("ros-") for n in dev)  # ros2 stays its own extra


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# Runs in the fresh interpreter. argv[1]: JSON {"blocked": [...], "config": path, "secure_config": path,
# "endpoint": str}. Prints JSON: the commands' exit codes, the new top-level modules (name: file), the blocked
# import attempts.
CAR_PROBE = r'''
import contextlib, importlib, importlib.abc, io, json, pkgutil, sys
args = json.loads(sys.argv[1])
blocked, attempts = set(args["blocked"]), []
baseline = {n.split(".")[0] for n in sys.modules}

class Absent(importlib.abc.MetaPathFinder):
    """A module not installed on a car: importing it fails, and the attempt is recorded."""
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in blocked:
            attempts.append(name)
            raise ModuleNotFoundError(f"No module named {name!r} (not in udssc[car])", name=name)
        return None

sys.meta_path.insert(0, Absent())
import pi_runtime, protocol
modules = [m.name for p in (pi_runtime, protocol) for m in pkgutil.walk_packages(p.__path__, p.__name__ + ".")]
# udssc fleet check and what it reaches (the router client, --pki, the error text)
modules += ["udssc.cli", "mainframe.fleetcheck", "mainframe.router", "mainframe.acl", "mainframe.pki", "mainframe.cli"]
for m in modules:
    importlib.import_module(m)

from udssc.cli import main
codes = {}
def run(*argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            code = main(list(argv))
        except SystemExit as exc:
            code = exc.code
    codes[" ".join(argv)] = code
for cmd in (["car"], ["flash"], ["calibrate"], ["fleet"], ["fleet", "check"]):
    run(*cmd, "--help")
# fleet check against no router: opens a Zenoh client and reports it unreachable (exit 3)
run("fleet", "check", "--connect", args["endpoint"], "--connect-timeout", "0.5", "--duration", "0.2")

# what `udssc car` does before it opens the link: its config (with [security]: the certificate's name),
# the map, the controller
from pi_runtime.cli import check_startup, make_link
from pi_runtime.config import load_config
from pi_runtime.controllers import load_controller
for path in (args["config"], args["secure_config"]):
    cfg = load_config(path)
    check_startup(cfg)
    make_link(cfg)
for name in ("optimal", "time_optimal", "baseline"):
    load_controller(name)

new = {n: getattr(sys.modules[n], "__file__", None) for n in {n.split(".")[0] for n in sys.modules} - baseline}
print(json.dumps({"codes": codes, "new": new, "attempts": attempts}))
'''


def test_that_the_car_commands_import_nothing_outside_the_car_install(tmp_path: Path) -> None:
    from mainframe.pki import main as pki_main

    car_dists = installed_closure(project_requirements(("car",)))
    # every top-level module installed here that no distribution of the car's set provides
    providers = md.packages_distributions()
    blocked = sorted({mod for mod, dists in providers.items()
                      if not {canonicalize_name(d) for d in dists} & (car_dists | {PROJECT})
                      and mod not in PROJECT_PACKAGES} | {"sim_harness"})
    # the check is only as good as the blocked list: it holds what the mainframe and simulator import (installed
    # here by udssc[dev], as make test does)
    assert {"motioncapture", "matplotlib", "foxglove", "starlette", "uvicorn", "mcap", "scipy", "dask",
            "filterpy", "tqdm", "sim_harness"} <= set(blocked), "run in an environment with udssc[dev] installed"

    pki = tmp_path / "pki"
    assert pki_main(["init", "--dir", str(pki)]) == 0
    assert pki_main(["issue", "--dir", str(pki), "car01"]) == 0
    example = (ROOT / "pi_runtime" / "deploy" / "car.example.toml").read_text()
    config = tmp_path / "car.toml"
    config.write_text(example)
    secure = tmp_path / "secure.toml"
    secure.write_text(re.sub(r'(?m)^connect = .*$', 'connect = ["tls/127.0.0.1:7447"]', example)
                      + f'\n[security]\nca = "{pki}/ca.pem"\ncert = "{pki}/car01.pem"\nkey = "{pki}/car01.key"\n')
    args = {"blocked": blocked, "config": str(config), "secure_config": str(secure),
            "endpoint": f"tcp/127.0.0.1:{_free_port()}"}
    # pure Python, as a Pi runs it when installed (a compiled build's modules are no distribution's files);
    # this tree's sources, not an installed copy
    env = {**os.environ, "UDSSC_PURE_PYTHON": "1", "PYTHONPATH": str(ROOT)}
    res = subprocess.run([sys.executable, "-c", CAR_PROBE, json.dumps(args)], capture_output=True, text=True,
                         env=env, cwd=tmp_path, timeout=120)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])

    assert out["attempts"] == [], f"the car's modules import what udssc[car] does not install: {out['attempts']}"
    assert out["codes"] == {"car --help": 0, "flash --help": 0, "calibrate --help": 0, "fleet --help": 0,
                            "fleet check --help": 0, f"fleet check --connect {args['endpoint']} --connect-timeout "
                            "0.5 --duration 0.2": 3}
    stdlib = set(sys.stdlib_module_names)
    third_party = {m: f for m, f in out["new"].items() if m not in stdlib and m not in PROJECT_PACKAGES}
    # what the probe reached: the car's own libraries, so the check above is not vacuous
    assert {"serial", "zenoh", "numpy", "orjson", "cobs", "cryptography"} <= set(third_party)
    car_files = {str(Path(d.locate_file(f)).resolve()) for d in map(md.distribution, car_dists) for f in d.files or ()}
    # a module is the car's if its file is one of a car distribution's; one without a file was registered by an
    # extension module (cryptography's _openssl) and must not be what another distribution provides
    outside = sorted(m for m, f in third_party.items()
                     if (str(Path(f).resolve()) not in car_files if f is not None else m in providers))
    assert outside == [], f"imported, and not from udssc[car]: {outside}"
    assert "sim_harness" not in out["new"]
