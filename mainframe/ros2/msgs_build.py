"""Build the message packages the registry's ROS 2 wheels lack into this Python environment.

``/tf`` is ``tf2_msgs/TFMessage``, and there is no wheel of tf2_msgs; ``tf2_msgs/`` beside this
file is that package with TFMessage only (the upstream definition, so the type and its hash are
the upstream ones). This runs CMake with the wheels' ament_cmake and rosidl generators (the
``ros2`` extra) and installs into ``sys.prefix``: the library folder the wheels' bootstrap puts on
LD_LIBRARY_PATH and the environment's site-packages. About 10 s; nothing to do when the installed
build is of the current sources. ``make test`` runs it (``python -m mainframe.ros2.msgs_build``).
With a ROS 2 installation sourced, its own tf2_msgs is used and this is not needed.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

PACKAGE_DIR = Path(__file__).parent / "tf2_msgs"


def source_digest() -> str:
    h = hashlib.sha256()
    for p in sorted(PACKAGE_DIR.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(PACKAGE_DIR).as_posix().encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def stamp_path(prefix: Path) -> Path:
    return prefix / "share" / "tf2_msgs" / "udssc-build.sha256"


def is_current(prefix: Path) -> bool:
    st = stamp_path(prefix)
    site = Path(sysconfig.get_paths()["purelib"])
    return st.is_file() and st.read_text().strip() == source_digest() and (site / "tf2_msgs" / "msg").is_dir()


def build(prefix: Path | None = None, work: Path | None = None, *, force: bool = False) -> bool:
    """Build and install tf2_msgs into ``prefix`` (default sys.prefix); False if it was current.
    Raises CalledProcessError (with CMake's output printed) on a failed build."""
    prefix = Path(prefix or sys.prefix)
    if not force and is_current(prefix):
        return False
    cmake = shutil.which("cmake")
    if cmake is None:
        raise FileNotFoundError("cmake is not installed (apt-get install cmake g++)")
    work = Path(work or Path(sys.prefix) / "build-ros2-msgs")
    shutil.rmtree(work, ignore_errors=True)
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["AMENT_PREFIX_PATH"] = os.pathsep.join([str(prefix), *filter(None, [env.get("AMENT_PREFIX_PATH")])])
    env["LD_LIBRARY_PATH"] = os.pathsep.join([str(prefix / "lib"), *filter(None, [env.get("LD_LIBRARY_PATH")])])
    configure = [cmake, "-S", str(PACKAGE_DIR), "-B", str(work), f"-DCMAKE_PREFIX_PATH={prefix}",
                 f"-DCMAKE_INSTALL_PREFIX={prefix}", f"-DPython3_EXECUTABLE={sys.executable}", "-DBUILD_TESTING=OFF"]
    for argv in (configure, [cmake, "--build", str(work), "-j2"], [cmake, "--install", str(work)]):
        proc = subprocess.run(argv, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
            raise subprocess.CalledProcessError(proc.returncode, argv)
    stamp_path(prefix).parent.mkdir(parents=True, exist_ok=True)
    stamp_path(prefix).write_text(source_digest() + "\n")
    shutil.rmtree(work, ignore_errors=True)
    return True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m mainframe.ros2.msgs_build", description=__doc__.splitlines()[0])
    p.add_argument("--prefix", type=Path, help="install prefix (default: this environment, sys.prefix)")
    p.add_argument("--force", action="store_true", help="build even if the installed build is current")
    a = p.parse_args(argv)
    try:
        built = build(a.prefix, force=a.force)
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"mainframe.ros2.msgs_build: {exc}", file=sys.stderr)
        return 1
    print("tf2_msgs built and installed" if built else "tf2_msgs is current")
    return 0


if __name__ == "__main__":
    sys.exit(main())
