"""Simulation harness: the firmware in the loop (simavr running the real .hex, the ctypes emulator
of the firmware core), the Caterina bootloader double, and the vehicle model they share."""

from udssc.accel import activate

activate(__name__, __path__)  # the mypyc-compiled modules, if built from these very sources (udssc/accel.py)
