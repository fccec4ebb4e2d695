"""The simulator's child processes end with it.

A simulation starts processes (the full engine's cars and mainframe, a sweep's workers); when the
simulator ends, by a signal or a crash, even a SIGKILL, none of them may run on: a car left behind
holds a pseudo-terminal that a later run reuses, a sweep's worker keeps a core busy.
"""

from __future__ import annotations

import ctypes
import signal

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent() -> None:
    """In a child (a ``preexec_fn``, a process pool's ``initializer``): the kernel sends it SIGTERM
    when its parent dies, however it dies (Linux ``PR_SET_PDEATHSIG``)."""
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
