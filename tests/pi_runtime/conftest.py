"""Shared helpers of the pi_runtime tests (fake_firmware.py, lap_world.py live next to this file)."""

from __future__ import annotations

import sys
from pathlib import Path

HERE = str(Path(__file__).resolve().parent)
if HERE not in sys.path:
    sys.path.insert(0, HERE)
