"""Runs every C unit test of tests/firmware/c in the sanitized runner, one pytest item each."""

import subprocess
from pathlib import Path


def test_c_unit(host_build: Path, c_test_name: str) -> None:
    res = subprocess.run([str(host_build / "test_core"), c_test_name], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"ok   {c_test_name}" in res.stdout
