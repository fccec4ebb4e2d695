"""Simulation harness: the firmware in the loop (simavr running the real .hex, the ctypes emulator
of the firmware core), the Caterina bootloader double, and the vehicle model they share."""
