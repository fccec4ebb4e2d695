"""Deployment files: the systemd unit verifies cleanly, the example config is valid."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from pi_runtime.config import load_config

DEPLOY = Path(__file__).resolve().parents[2] / "pi_runtime" / "deploy"


def verify(unit_text: str, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    # ExecStart must name an existing absolute path for verify: point it at this venv's entry point
    exe = Path(sys.executable).parent / "udssc"
    assert exe.exists()
    unit = tmp_path / "udssc-car.service"
    unit.write_text(unit_text.replace("/opt/udssc/venv/bin/udssc", str(exe)))
    tool = shutil.which("systemd-analyze")
    assert tool is not None, "systemd-analyze is required (apt-get install systemd)"
    return subprocess.run([tool, "verify", str(unit)], capture_output=True, text=True, timeout=60)


def test_that_the_unit_file_verifies_without_any_warning(tmp_path: Path) -> None:
    text = (DEPLOY / "udssc-car.service").read_text()
    for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "NoNewPrivileges=yes", "ProtectSystem=strict",
                "DeviceAllow=/dev/ttyACM0", "SupplementaryGroups=dialout"):
        assert key in text
    res = verify(text, tmp_path)
    assert res.returncode == 0
    assert res.stderr == ""


def test_that_verify_would_catch_a_misspelt_key(tmp_path: Path) -> None:
    text = (DEPLOY / "udssc-car.service").read_text().replace("WatchdogSec=", "WatchdogSecs=")
    assert "WatchdogSecs" in verify(text, tmp_path).stderr


def test_that_the_example_config_is_valid() -> None:
    cfg = load_config(DEPLOY / "car.example.toml")
    assert cfg.id == "car01" and cfg.service.clock == "wall" and cfg.serial.port == "/dev/ttyACM0"


def test_that_the_install_script_parses() -> None:
    assert subprocess.run(["bash", "-n", str(DEPLOY / "install.sh")], timeout=30).returncode == 0


def test_that_the_install_script_installs_only_the_cars_set_from_wheels() -> None:
    text = (DEPLOY / "install.sh").read_text()
    pip_installs = [line.strip() for line in text.splitlines() if "/bin/pip\" install" in line]
    # pip itself, then udssc[car] (pyproject.toml), never the whole project
    assert pip_installs == ['"$PREFIX/venv/bin/pip" install -q --upgrade pip',
                            '"$PREFIX/venv/bin/pip" install -q --only-binary=:all: "$SRC[car]"']
    # a 32-bit Pi takes from Debian what has no armv7l wheel (pi_runtime/README.md: Deployment)
    assert "apt-get install -y -q python3-numpy python3-cffi" in text and "--system-site-packages" in text
