"""The serial protocol, the Zenoh contract and the city map, each defined once (protocol/README.md)."""

from udssc.accel import activate

activate(__name__, __path__)  # the mypyc-compiled modules, if built from these very sources (udssc/accel.py)
