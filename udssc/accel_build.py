"""``make compile`` = ``python -m udssc.accel_build``: compile :data:`udssc.accel.MODULES` with mypyc into
``build/accel/`` (never next to the sources) and write the manifest :mod:`udssc.accel` checks.

The build happens in a staging directory that replaces the old build only when complete, manifest
last; the sources are hashed before and after (a source edited during the build fails it, so a
manifest never vouches for code it was not built from). ``build/accel/deps.mk`` tells make every
file the build depends on (the compiled sources and the project files they import: mypy reads
their types, and the compiled code relies on them).
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import shutil
import sys
import time
from pathlib import Path

from udssc.accel import (
    GROUP,
    LIB_MODULE,
    MANIFEST,
    MODULES,
    ROOT,
    SCHEMA,
    build_dir,
    module_name,
    packages,
    runtime_tag,
    sha256,
)

PROJECT_PACKAGES = ("protocol", "pi_runtime", "mainframe", "sim_harness", "udssc")
# follow_imports=silent: mypy reads the imported project modules for their types, without reporting
# their own errors (only the compiled modules must type-check)
MYPY_OPTIONS = ("--follow-imports=silent", "--ignore-missing-imports", "--no-warn-no-return")
HOOK = "activate(__name__, __path__)"


def _module_file(name: str) -> Path | None:
    base = ROOT.joinpath(*name.split("."))
    for f in (base / "__init__.py", base.with_suffix(".py")):
        if f.is_file():
            return f
    return None


def _imported(path: Path, name: str) -> set[str]:
    """Every module name an import statement of ``path`` may refer to (anywhere in it: mypy follows
    the imports in functions and under TYPE_CHECKING too)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def dependencies() -> list[str]:
    """The project files the compiled modules import, transitively (with their packages' ``__init__``),
    as paths from the repository root, the compiled sources included."""
    todo = [module_name(m) for m in MODULES]
    seen: dict[str, Path] = {}
    while todo:
        name = todo.pop()
        if name in seen or name.split(".")[0] not in PROJECT_PACKAGES:
            continue
        path = _module_file(name)
        if path is None:
            continue  # a name imported from a module, not a module
        seen[name] = path
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]
        todo += sorted(_imported(path, name))
    return sorted(str(p.relative_to(ROOT)) for p in seen.values())


def _check_sources() -> None:
    """What would make a compiled module differ from its source without a type error: its package not
    activating the build (the module would silently stay pure), or ``__file__`` (a compiled module's is
    in the build directory: files next to the source are not found there; importlib.resources is fine)."""
    for package in packages():
        init = ROOT.joinpath(*package.split("."), "__init__.py")
        if HOOK not in init.read_text():
            sys.exit(f"udssc.accel_build: {init.relative_to(ROOT)} must call udssc.accel.{HOOK} "
                     f"(it holds a compiled module)")
    for rel in MODULES:
        tree = ast.parse((ROOT / rel).read_text(), rel)
        lines = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Name) and n.id == "__file__"]
        if lines:
            sys.exit(f"udssc.accel_build: {rel}:{lines[0]} uses __file__, which compiled is in the build "
                     f"directory: use importlib.resources.files(package) instead")


def _compile(stage: Path, work: Path, jobs: int) -> None:
    """mypyc's C for MODULES (one group: one shared library and a shim per module), built by setuptools."""
    from mypyc.build import mypycify
    from setuptools import Distribution

    os.chdir(ROOT)  # mypy names the modules by their paths from here
    exts = mypycify([*MYPY_OPTIONS, f"--cache-dir={work / 'mypy_cache'}", *MODULES], opt_level="3",
                    group_name=GROUP, target_dir=str(work / "c"), multi_file=True)
    dist = Distribution({"name": "udssc-accel", "ext_modules": exts})
    cmd = dist.get_command_obj("build_ext")
    cmd.build_lib = str(stage)  # type: ignore[attr-defined]
    cmd.build_temp = str(work / "obj")  # type: ignore[attr-defined]
    cmd.parallel = jobs  # type: ignore[attr-defined]
    cmd.force = True  # type: ignore[attr-defined]
    cmd.ensure_finalized()
    cmd.run()


def build(out: Path, jobs: int) -> Path:
    """Compile into ``out`` (replacing what is there once the new build is complete); returns the manifest."""
    _check_sources()
    deps = dependencies()
    before = {rel: sha256(ROOT / rel) for rel in deps}
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.with_name(out.name + ".staging")
    work = out.with_name(out.name + "-work")  # C sources, objects, mypy's cache (kept: faster type checks)
    shutil.rmtree(stage, ignore_errors=True)
    stage.mkdir()
    _compile(stage, work, jobs)
    after = {rel: sha256(ROOT / rel) for rel in deps}
    if after != before:
        changed = sorted(rel for rel in deps if before[rel] != after[rel])
        shutil.rmtree(stage, ignore_errors=True)
        sys.exit(f"udssc.accel_build: {', '.join(changed)} changed during the build; run it again")
    artifacts = sorted(str(p.relative_to(stage)) for p in stage.rglob("*") if p.is_file())
    expected = {f"{LIB_MODULE}{runtime_tag()['ext_suffix']}"} | {
        m.removesuffix(".py") + runtime_tag()["ext_suffix"] for m in MODULES}
    if not expected <= set(artifacts):
        sys.exit(f"udssc.accel_build: mypyc did not build {sorted(expected - set(artifacts))}")
    import mypy.version

    manifest = {
        "schema": SCHEMA,
        "modules": list(MODULES),
        "runtime": runtime_tag(),
        "mypy": mypy.version.__version__,
        "sources": {rel: h for rel, h in after.items() if rel in MODULES},
        "deps": {rel: h for rel, h in after.items() if rel not in MODULES},
        "artifacts": {rel: sha256(stage / rel) for rel in artifacts},
    }
    target = out / MANIFEST
    # make's rule, and an empty one per file (one removed since is then no error)
    rule = f"{os.path.relpath(target, ROOT)}: {' '.join(deps)}\n" + "".join(f"{d}:\n" for d in deps)
    (stage / "deps.mk").write_text(rule)
    (stage / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    old = out.with_name(out.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if out.exists():
        out.rename(old)
    stage.rename(out)
    shutil.rmtree(old, ignore_errors=True)
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=build_dir(), help="build directory (default: %(default)s)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel C compilations")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    target = build(args.out.resolve(), args.jobs)
    print(f"udssc.accel_build: {len(MODULES)} modules compiled with mypyc in {time.perf_counter() - t0:.1f} s "
          f"-> {target.parent}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
