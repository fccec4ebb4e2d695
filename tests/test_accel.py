"""The mypyc-compiled modules (udssc/accel.py): the same reports as pure Python, used only when fresh.

The compiled runs need ``make compile`` first (``make test`` does it): a missing or stale build fails
here instead of passing on pure Python twice.
"""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from sim_harness.report import WALL_CLOCK_FIELDS
from udssc import accel, accel_build

ROOT = Path(accel.__file__).resolve().parent.parent
NOT_BUILT = "build/accel is missing or stale: run `make compile` (it says why: python -m udssc.accel check)"

# every controller of the demo (`make demo`: optimal vs baseline) in the fast engine, one process
RUN_DEMO = """
import json, sys, tempfile
from pathlib import Path
from sim_harness.fast import run_fast
from sim_harness.report import WALL_CLOCK_FIELDS
from sim_harness.scenario import load_scenario
from udssc import accel
reports = {}
for controller in ("optimal", "baseline"):
    with tempfile.TemporaryDirectory() as tmp:
        rep = run_fast(load_scenario("merge"), controller=controller, out_dir=Path(tmp))
    reports[controller] = {k: v for k, v in rep.items() if k not in WALL_CLOCK_FIELDS}
json.dump({"mode": accel.mode(), "reports": reports}, sys.stdout)
"""

# what a process sees: the mode, and where its compiled-or-not modules come from
WHICH = """
import ast
import json
import mainframe.core, pi_runtime.estimator, protocol.citymap, sim_harness.stepper
from udssc import accel
print(json.dumps({"mode": accel.mode(), "describe": accel.describe(),
                  "files": [m.__file__ for m in (protocol.citymap, pi_runtime.estimator, mainframe.core)]}))
"""


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in (accel.ENV_PURE, accel.ENV_DIR)}
    env.update(extra)
    return env


def _which(**extra: str) -> tuple[dict, str]:
    proc = subprocess.run([sys.executable, "-c", WHICH], cwd=ROOT, env=_env(**extra), capture_output=True,
                          text=True, timeout=120, check=True)
    return json.loads(proc.stdout), proc.stderr


def test_that_the_compiled_modules_give_the_pure_python_reports_bit_for_bit() -> None:
    """The demo scenario, both controllers, once compiled and once with UDSSC_PURE_PYTHON=1 (the two
    processes side by side): the reports' JSON identical but for the wall-clock fields (float repr and
    int-versus-float included, which == on the dicts would not see)."""
    procs = {mode: subprocess.Popen([sys.executable, "-c", RUN_DEMO], cwd=ROOT, env=_env(**extra),
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for mode, extra in (("compiled", {}), ("pure", {accel.ENV_PURE: "1"}))}
    out = {}
    for mode, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=240)
        assert proc.returncode == 0, stderr
        out[mode] = json.loads(stdout)
    assert out["pure"]["mode"] == "pure"
    assert out["compiled"]["mode"] == "compiled", NOT_BUILT
    for controller in ("optimal", "baseline"):
        compiled, pure = (out[m]["reports"][controller] for m in ("compiled", "pure"))
        assert compiled["all_merged"] and compiled["vehicles"], controller  # a real run, not an empty one
        assert json.dumps(compiled, sort_keys=True) == json.dumps(pure, sort_keys=True), controller
    assert WALL_CLOCK_FIELDS  # (the fields left out exist)


def test_that_a_fresh_build_is_used_and_says_so() -> None:
    seen, stderr = _which()
    assert seen["mode"] == "compiled", NOT_BUILT
    assert seen["describe"].startswith("compiled (mypyc ")
    assert all(Path(f).is_relative_to(accel.build_dir()) and f.endswith(".so") for f in seen["files"]), seen
    assert stderr == ""


def test_that_the_test_process_runs_in_the_mode_it_was_asked_for() -> None:
    """``pytest`` runs the whole suite compiled, ``UDSSC_PURE_PYTHON=1 pytest`` pure."""
    assert accel.mode() == ("pure" if accel.forced_pure() else "compiled"), NOT_BUILT


def test_that_the_pure_python_variable_forces_pure_python_silently() -> None:
    seen, stderr = _which(**{accel.ENV_PURE: "1"})
    assert seen["mode"] == "pure" and seen["describe"] == "pure Python (UDSSC_PURE_PYTHON=1)"
    assert all(f.endswith(".py") and Path(f).is_relative_to(ROOT) for f in seen["files"]), seen
    assert stderr == ""


def test_that_no_build_is_pure_python_silently(tmp_path: Path) -> None:
    seen, stderr = _which(**{accel.ENV_DIR: str(tmp_path / "none")})
    assert seen["mode"] == "pure" and "no build" in seen["describe"]
    assert all(f.endswith(".py") for f in seen["files"])
    assert stderr == ""


def _copy_build(tmp_path: Path) -> Path:
    fresh, why = accel.check()
    assert fresh, f"{NOT_BUILT} ({why})"
    copy = tmp_path / "accel"
    shutil.copytree(accel.build_dir(), copy)
    return copy


def test_that_a_copy_of_the_build_is_used_where_it_is(tmp_path: Path) -> None:
    """(The control of the stale cases below: the copy itself is fresh.)"""
    copy = _copy_build(tmp_path)
    seen, stderr = _which(**{accel.ENV_DIR: str(copy)})
    assert seen["mode"] == "compiled" and all(Path(f).is_relative_to(copy) for f in seen["files"]), seen
    assert stderr == ""


def _hash_of(key: str, rel: str) -> Callable[[dict], None]:
    def edit(m: dict) -> None:
        m[key][rel] = "0" * 64
    return edit


@pytest.mark.parametrize(("edit", "why"), [
    (_hash_of("sources", "protocol/citymap.py"), "protocol/citymap.py changed since the build"),
    (_hash_of("deps", "pi_runtime/config.py"), "pi_runtime/config.py changed since the build"),
    (lambda m: m["modules"].pop(), "the module list in udssc/accel.py changed"),
    (lambda m: m.update(mypy="0.1"), "built with mypy 0.1"),
    (lambda m: m["runtime"].update(python="3.99.0 (elsewhere)"), "built for Python 3.99.0"),
], ids=["source", "imported-file", "module-list", "mypy", "python"])
def test_that_a_stale_manifest_falls_back_to_pure_python_with_one_line_on_stderr(
        tmp_path: Path, edit: Callable[[dict], None], why: str) -> None:
    copy = _copy_build(tmp_path)
    manifest = json.loads((copy / accel.MANIFEST).read_text())
    edit(manifest)
    (copy / accel.MANIFEST).write_text(json.dumps(manifest))
    seen, stderr = _which(**{accel.ENV_DIR: str(copy)})
    assert seen["mode"] == "pure" and why in seen["describe"], seen
    assert all(f.endswith(".py") and Path(f).is_relative_to(ROOT) for f in seen["files"]), seen
    lines = stderr.splitlines()
    assert len(lines) == 1 and why in lines[0] and "pure Python" in lines[0], stderr  # once, for four packages


def test_that_a_changed_compiled_file_in_the_build_is_not_loaded(tmp_path: Path) -> None:
    copy = _copy_build(tmp_path)
    so = next(copy.glob(f"{accel.LIB_MODULE}*"))
    so.write_bytes(so.read_bytes() + b"\0")
    seen, stderr = _which(**{accel.ENV_DIR: str(copy)})
    assert seen["mode"] == "pure" and "is not the one built" in stderr, (seen, stderr)


def test_that_the_build_depends_on_what_the_compiled_modules_import() -> None:
    deps = accel_build.dependencies()
    assert set(accel.MODULES) <= set(deps)
    assert {"pi_runtime/config.py", "protocol/zenoh_v1.py", "pi_runtime/__init__.py", "udssc/accel.py"} <= set(deps)
    assert "sim_harness/fast.py" not in deps  # nothing compiled imports the engine


def test_that_the_build_refuses_a_module_it_would_compile_wrongly(monkeypatch: pytest.MonkeyPatch) -> None:
    """A compiled module's __file__ is in build/accel (a file beside the source is not found there), and
    a package that does not activate the build would keep a listed module pure without a word."""
    monkeypatch.setattr(accel_build, "MODULES", ("sim_harness/world.py",))  # VEHICLE_MODEL from __file__
    with pytest.raises(SystemExit, match=r"sim_harness/world.py:\d+ uses __file__"):
        accel_build._check_sources()
    monkeypatch.setattr(accel_build, "MODULES", ("bench/core.py",))
    monkeypatch.setattr(accel_build, "packages", lambda: ("bench",))
    with pytest.raises(SystemExit, match=r"bench/__init__.py must call udssc.accel.activate"):
        accel_build._check_sources()


def _compiled_classes() -> list[tuple[str, ast.ClassDef]]:
    out = []
    for rel in accel.MODULES:
        tree = ast.parse((ROOT / rel).read_text(), rel)
        out += [(rel, node) for node in ast.walk(tree) if isinstance(node, ast.ClassDef)]
    return out


def _dataclass_call(cls: ast.ClassDef) -> ast.Call | None:
    for d in cls.decorator_list:
        if isinstance(d, ast.Call) and isinstance(d.func, ast.Name) and d.func.id == "dataclass":
            return d
    return None


def _init_fields(cls: ast.ClassDef) -> list[tuple[str, str | None]]:
    """(name, default source) of each field the dataclass's generated __init__ would take."""
    out = []
    for st in cls.body:
        if not (isinstance(st, ast.AnnAssign) and isinstance(st.target, ast.Name)):
            continue
        if "ClassVar" in ast.unparse(st.annotation):
            continue
        value = st.value
        if (isinstance(value, ast.Call) and isinstance(value.func, ast.Name) and value.func.id == "field"
                and any(k.arg == "init" and ast.unparse(k.value) == "False" for k in value.keywords)):
            continue
        out.append((st.target.id, None if value is None else ast.unparse(value)))
    return out


def test_that_each_hand_written_dataclass_init_takes_exactly_the_fields() -> None:
    """The compiled modules' dataclasses made each tick write their own __init__ (udssc/accel.py):
    it must take the fields in order, with their defaults, and set each one, or it drifts from the
    class it stands for."""
    checked = []
    for rel, cls in _compiled_classes():
        call = _dataclass_call(cls)
        if call is None or not any(k.arg == "init" and ast.unparse(k.value) == "False" for k in call.keywords):
            continue
        init = next(st for st in cls.body if isinstance(st, ast.FunctionDef) and st.name == "__init__")
        args = init.args.args[1:]
        defaults = [None] * (len(args) - len(init.args.defaults)) + [ast.unparse(d) for d in init.args.defaults]
        assert [(a.arg, d) for a, d in zip(args, defaults, strict=True)] == _init_fields(cls), f"{rel}: {cls.name}"
        set_names = [ast.literal_eval(c.args[1]) for c in ast.walk(init) if isinstance(c, ast.Call)
                     and ast.unparse(c.func) == "object.__setattr__"]
        assert set_names == [a.arg for a in args], f"{rel}: {cls.name} sets {set_names}"
        checked.append(cls.name)
    assert {"Projection", "ZonePos", "Estimate", "CarOutputs", "Longitudinal"} <= set(checked)


def test_that_no_compiled_class_has_a_cached_property() -> None:
    """A compiled class has no __dict__: a cached_property there is recomputed at every access."""
    found = [f"{rel}: {cls.name}.{st.name}" for rel, cls in _compiled_classes() for st in cls.body
             if isinstance(st, ast.FunctionDef) and any("cached_property" in ast.unparse(d) for d in st.decorator_list)]
    assert found == []
