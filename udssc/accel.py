"""The hot modules compiled ahead of time with mypyc, used only when built from exactly the current sources.

``make compile`` (:mod:`udssc.accel_build`) compiles :data:`MODULES` into ``build/accel/``, outside
the source tree: a compiled module next to its ``.py`` would shadow every later edit of it. The
build writes ``manifest.json``: the sha256 of every compiled source and of every project file they
import (their types are compiled in too), of every file it built, the mypy version and the
Python it was built for. Each package that holds a compiled module calls :func:`activate` first
thing in its ``__init__``; only if the whole manifest matches is the compiled directory put first
on the package's ``__path__`` (and mypyc's shared library loaded). A stale build falls back to
pure Python with one line on stderr, a missing one silently; ``UDSSC_PURE_PYTHON=1`` forces pure
Python. The first package activated decides for the process (the compiled modules call each other
natively, so they are used all together or not at all); :func:`mode` tells which is active.

Standard library only: ``make`` runs this file with the system Python (``python3 udssc/accel.py
sources``) to learn what the build depends on.

Two rules for the compiled modules' classes, both found by profiling the compiled engine:

- **Dataclasses made each tick** write their own ``__init__`` (``@dataclass(frozen=True,
  init=False)``, one ``object.__setattr__`` per field). mypyc keeps the ``__init__`` that the
  ``dataclasses`` module generates, which is interpreted Python: a frozen four-field instance
  costs ~1 µs to make, against ~0.06 µs with a compiled ``__init__``. A test checks that each such
  ``__init__`` takes exactly the class's fields, with their defaults.
- **No cached_property.** A compiled class has no ``__dict__``, so a ``cached_property`` is
  recomputed at every access (a road rebuilt its segment table at each projection, a map its zone
  index at each ``zone_pos``). Derived constants are ``field(init=False)`` set in ``__post_init__``.
"""

from __future__ import annotations

import copyreg
import hashlib
import importlib
import importlib.machinery
import importlib.util
import json
import os
import sys
from pathlib import Path
from typing import Any

# The modules compiled by mypyc, as paths from the repository root: the one list (the build, the
# Makefile's dependencies and the loader read it). Each package holding one must call activate()
# in its __init__.py (the build checks).
MODULES: tuple[str, ...] = (
    "pi_runtime/estimator.py",
    "pi_runtime/tracking.py",
    "protocol/citymap.py",
    "protocol/serial.py",
    "mainframe/poses.py",
    "mainframe/core.py",
    "mainframe/safety.py",
    "sim_harness/stepper.py",
    "pi_runtime/controller.py",
    "pi_runtime/merging.py",
    "pi_runtime/lane.py",
    "pi_runtime/controllers/optimal.py",
)

ENV_PURE = "UDSSC_PURE_PYTHON"  # set (not "0" or ""): pure Python whatever is built
ENV_DIR = "UDSSC_ACCEL_DIR"  # another build directory (tests; a Pi's own location)
ROOT = Path(__file__).resolve().parent.parent
MANIFEST = "manifest.json"
SCHEMA = "udssc.accel/1"
GROUP = "udssc_accel"  # mypyc's group: its shared library is the top-level module udssc_accel__mypyc
LIB_MODULE = f"{GROUP}__mypyc"


def build_dir() -> Path:
    """Where the compiled modules are: ``$UDSSC_ACCEL_DIR``, else ``build/accel`` in the repository."""
    env = os.environ.get(ENV_DIR)
    return Path(env) if env else ROOT / "build" / "accel"


def module_name(path: str) -> str:
    """``protocol/citymap.py`` -> ``protocol.citymap``."""
    return path.removesuffix(".py").replace("/", ".")


def packages() -> tuple[str, ...]:
    """The packages holding a compiled module (each calls :func:`activate`), in list order."""
    return tuple(dict.fromkeys(module_name(m).rpartition(".")[0] for m in MODULES))


def forced_pure() -> bool:
    return os.environ.get(ENV_PURE, "") not in ("", "0")


def runtime_tag() -> dict[str, str]:
    """What a compiled extension is tied to: this exact interpreter and its extension ABI."""
    return {"python": sys.version, "cache_tag": str(sys.implementation.cache_tag),
            "ext_suffix": importlib.machinery.EXTENSION_SUFFIXES[0]}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def check(directory: Path | None = None) -> tuple[bool, str]:
    """(fresh, why): whether the build in ``directory`` was made from exactly the current sources, the
    current module list, this Python and the installed mypy (if any); ``why`` is empty when there is no
    build."""
    directory = directory or build_dir()
    try:
        manifest = json.loads((directory / MANIFEST).read_text())
    except FileNotFoundError:
        return False, ""
    except (OSError, ValueError) as exc:
        return False, f"unreadable {MANIFEST}: {exc}"
    if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA:
        return False, f"{MANIFEST} is not {SCHEMA}"
    if manifest.get("modules") != list(MODULES):
        return False, "the module list in udssc/accel.py changed"
    if manifest.get("runtime") != runtime_tag():
        return False, f"built for Python {manifest.get('runtime', {}).get('python', '?').split()[0]}"
    mypy = _installed_version("mypy")  # (None where only the runtime is installed: a car's venv)
    if mypy is not None and manifest.get("mypy") != mypy:
        return False, f"built with mypy {manifest.get('mypy')}, installed: {mypy}"
    for rel, digest in {**manifest.get("sources", {}), **manifest.get("deps", {})}.items():
        try:
            if sha256(ROOT / rel) != digest:
                return False, f"{rel} changed since the build"
        except OSError:
            return False, f"{rel} is gone"
    for rel, digest in manifest.get("artifacts", {}).items():
        try:
            if sha256(directory / rel) != digest:
                return False, f"{rel} in the build is not the one built"
        except OSError:
            return False, f"{rel} is missing from the build"
    return True, "fresh"


def _installed_version(dist: str) -> str | None:
    """The version of an installed distribution, from its ``*.dist-info`` directory name (what
    importlib.metadata would read, without its 30 ms import at every start)."""
    prefix = dist.replace("-", "_").lower() + "-"
    for entry in sys.path:
        try:
            with os.scandir(entry or ".") as it:
                for e in it:
                    name = e.name.lower()
                    if name.startswith(prefix) and name.endswith(".dist-info"):
                        return e.name[len(prefix):-len(".dist-info")]
        except OSError:
            continue
    return None


def _compiled_dir(package: str, directory: Path) -> str:
    return str(directory.joinpath(*package.split(".")))


def activate(package: str, path: list[str]) -> None:
    """Put the compiled modules of ``package`` (its ``__name__``, its ``__path__``) first on its
    ``__path__`` if the build is fresh; else leave it pure Python (saying why on stderr if stale)."""
    if package not in packages() or forced_pure():
        return
    directory = build_dir()
    compiled = _compiled_dir(package, directory)
    # a package activated before in this process decided: follow it (all compiled or none)
    for other in packages():
        mod = sys.modules.get(other)
        if other != package and mod is not None and hasattr(mod, "__path__"):
            if list(mod.__path__)[:1] == [_compiled_dir(other, directory)]:
                break
            return
    else:
        fresh, why = check(directory)
        if not fresh:
            if why:
                print(f"udssc: not using the compiled modules in {directory} ({why}): pure Python; "
                      f"`make compile` rebuilds them", file=sys.stderr)
            return
        if not _load_shared_library(directory):
            return
    if compiled not in path:
        path.insert(0, compiled)


def _load_shared_library(directory: Path) -> bool:
    """mypyc's shared library (every compiled module's code), imported by its shims by top-level name:
    loaded from the build directory into ``sys.modules`` (nothing added to sys.path)."""
    if LIB_MODULE in sys.modules:
        return True
    file = directory / f"{LIB_MODULE}{importlib.machinery.EXTENSION_SUFFIXES[0]}"
    spec = importlib.util.spec_from_file_location(LIB_MODULE, file)
    if spec is None or spec.loader is None:
        return False
    try:
        lib = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(lib)
    except ImportError as exc:
        print(f"udssc: cannot load {file} ({exc}): pure Python", file=sys.stderr)
        return False
    sys.modules[LIB_MODULE] = lib
    return True


def pickle_frozen_dataclasses(namespace: dict[str, Any]) -> None:
    """Let pickle restore a compiled module's frozen dataclasses (call with its ``globals()`` at its end):
    mypyc's own ``__setstate__`` sets each attribute through the frozen ``__setattr__``, which refuses
    (a sweep hands scenarios and maps to worker processes). Restored as pickle restores a pure-Python one:
    no ``__init__``, each attribute set with ``object.__setattr__``. Pure Python: nothing is registered."""
    for obj in list(namespace.values()):
        params = getattr(obj, "__dataclass_params__", None)
        if (isinstance(obj, type) and obj.__module__ == namespace.get("__name__")
                and hasattr(obj, "__mypyc_attrs__") and getattr(params, "frozen", False)):
            copyreg.pickle(obj, _reduce_frozen)


_UNSET = object()


def _reduce_frozen(obj: Any) -> tuple[Any, tuple[type, dict[str, Any]]]:
    cls = type(obj)
    state = {name: getattr(obj, name, _UNSET) for name in dict.fromkeys(cls.__mypyc_attrs__) if name != "__dict__"}
    return _restore_frozen, (cls, {k: v for k, v in state.items() if v is not _UNSET})


def _restore_frozen(cls: type, state: dict[str, Any]) -> Any:
    obj = cls.__new__(cls)
    for name, value in state.items():
        object.__setattr__(obj, name, value)
    return obj


def mode() -> str:
    """``"compiled"`` if the compiled modules are in use in this process, else ``"pure"`` (imports the
    packages that hold them, which decides if nothing did yet)."""
    directory = build_dir()
    for package in packages():
        mod = importlib.import_module(package)
        if list(mod.__path__)[:1] != [_compiled_dir(package, directory)]:
            return "pure"
    return "compiled"


def describe() -> str:
    """One line for reports and benchmark notes: the mode, and why when pure."""
    if mode() == "compiled":
        manifest = json.loads((build_dir() / MANIFEST).read_text())
        return f"compiled (mypyc {manifest['mypy']}, {len(MODULES)} modules)"
    if forced_pure():
        return f"pure Python ({ENV_PURE}=1)"
    _, why = check()
    return f"pure Python ({why or 'no build: make compile'})"


def main(argv: list[str] | None = None) -> int:
    """``python3 udssc/accel.py sources|check``: the compiled sources (for make), or the build's state."""
    args = sys.argv[1:] if argv is None else argv
    if args == ["sources"]:
        print(" ".join(MODULES))
        return 0
    if args == ["check"]:
        fresh, why = check()
        print(why or f"no build in {build_dir()}")
        return 0 if fresh else 1
    print(main.__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
