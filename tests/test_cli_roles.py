"""A command whose role's packages are not installed says which install it needs, in one line."""

from __future__ import annotations

import subprocess
import sys

from udssc.cli import COMMANDS, ROLE_OF


def test_that_every_command_has_a_role() -> None:
    assert set(ROLE_OF) == set(COMMANDS)


def test_that_a_command_missing_its_roles_package_names_the_install() -> None:
    # a Python where matplotlib cannot be imported: what a car's install (udssc[car]) is for `udssc sim`
    code = ("import sys; sys.modules['matplotlib'] = None; from udssc.cli import main; "
            "sys.exit(main(['sim', 'merge', '--help']))")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    assert "needs the Python package 'matplotlib'" in run.stderr and "pip install 'udssc[sim]'" in run.stderr
    assert "Traceback" not in run.stderr
