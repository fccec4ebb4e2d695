"""``udssc[car]`` resolves from wheels alone for a 64-bit Raspberry Pi: nothing to compile on a car.

The resolve is pip's own (``pip install --dry-run --only-binary=:all: --platform ...``) against the
registry, for CPython 3.11 on aarch64 with the glibc of Raspberry Pi OS 12 (Debian bookworm, the
release whose Python is 3.11): glibc 2.36, so every manylinux tag from 2_17 to 2_36. manylinux2014
alone is not enough: eclipse-zenoh 1.10 publishes its aarch64 wheel as manylinux_2_28 only.
The project itself is not on the registry, so its base and ``car`` requirements are resolved.
32-bit Pis (armv7l) cannot resolve from wheels alone: pi_runtime/README.md says what Debian supplies.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from packaging.utils import canonicalize_name, parse_wheel_filename
from test_pi_install import names, project_requirements  # (conftest.py puts this folder on sys.path)

GLIBC_MINOR = 36  # Debian 12
AARCH64 = [f"manylinux_2_{m}_aarch64" for m in range(GLIBC_MINOR, 16, -1)] + ["manylinux2014_aarch64",
                                                                                  "linux_aarch64"]


def resolve(reqs: list[str], platforms: list[str], tmp_path: Path) -> tuple[subprocess.CompletedProcess[str],
                                                                              list[dict[str, object]]]:
    """pip's wheel-only resolve of ``reqs`` for cp311 on ``platforms``: (the run, the report's installs)."""
    report = tmp_path / "report.json"
    cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--quiet", "--only-binary=:all:",
           *(f"--platform={p}" for p in platforms), "--python-version=3.11", "--implementation=cp",
           "--abi=cp311", "--abi=abi3", "--abi=none", f"--target={tmp_path / 'target'}", f"--report={report}",
           *reqs]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    installs = json.loads(report.read_text())["install"] if res.returncode == 0 else []
    return res, installs


def test_that_the_car_install_resolves_from_wheels_alone_on_aarch64(tmp_path: Path) -> None:
    reqs = project_requirements(("car",))
    res, installs = resolve([str(r) for r in reqs], AARCH64, tmp_path)
    assert res.returncode == 0, res.stderr
    files = {canonicalize_name(str(i["metadata"]["name"])): str(i["download_info"]["url"]).rsplit("/", 1)[-1]  # type: ignore[index]
             for i in installs}
    print("udssc[car] on cp311 aarch64:", *(f"  {n}: {f}" for n, f in sorted(files.items())), sep="\n")
    assert names(reqs) <= set(files)
    for name, file in files.items():
        assert file.endswith(".whl"), f"{name}: {file} is not a wheel"
        tags = parse_wheel_filename(file)[3]
        assert all(t.platform in AARCH64 or t.platform == "any" for t in tags), f"{name}: {file}"
    # only the car's libraries and theirs (cryptography's cffi and pycparser): no mainframe or simulator library
    assert set(files) <= names(reqs) | {"cffi", "pycparser"}, sorted(set(files) - names(reqs))


def test_that_the_same_resolve_refuses_a_source_only_or_other_platform_library(tmp_path: Path) -> None:
    # the check above could fail: two made-up libraries from a local folder (no registry), one published as a
    # source archive only, one as an x86_64 wheel only, are each refused
    links = tmp_path / "links"
    links.mkdir()
    (links / "srconly-1.0.tar.gz").write_bytes(b"")
    (links / "x86only-1.0-cp311-cp311-manylinux2014_x86_64.whl").write_bytes(b"")
    for name in ("srconly", "x86only"):
        res, _ = resolve(["--no-index", f"--find-links={links}", name], AARCH64, tmp_path)
        assert res.returncode != 0
        assert f"No matching distribution found for {name}" in res.stderr
