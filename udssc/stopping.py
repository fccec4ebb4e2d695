"""SIGTERM and SIGINT end a udssc process promptly, whatever it is doing.

Every long-running command (``udssc car``, ``udssc mainframe``, ``udssc record``, the ROS 2 bridge)
stops the same way: the first signal asks the process to finish cleanly (a car sends Stop and
closes its sessions; the mainframe finishes its recording and closes its router), and a deadline
makes sure it ends even when that clean stop is stuck — in a native call, behind a lock, or on a
thread that never returns. systemd's stop then never waits out ``TimeoutStopSec``, and a car whose
stop is stuck cannot keep its port (or re-open a reused one).
"""

from __future__ import annotations

import contextlib
import faulthandler
import logging
import os
import select
import signal
import sys
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)

# a car's stop: the Stop's ack (0.3 s) and the sessions' close take well under it
CAR_STOP_GRACE_S = 1.5
# the mainframe's stop joins its threads (a few seconds each at most), finishes a recording's summary
# and closes the router's session
MAINFRAME_STOP_GRACE_S = 8.0
# faulthandler's own thread ends the process this much after the grace if even the watcher thread
# cannot run (the GIL held by a call that never returns); it writes every thread's traceback first
STOP_BACKSTOP_S = 1.0


class StopSignals:
    """SIGTERM and SIGINT end the process within ``grace_s``.

    The first signal sets ``stop`` (the command's loop ends and it cleans up) and calls the
    :meth:`on_stop` callbacks, on a watcher thread that hears the signals through the interpreter's
    wakeup descriptor (the Python-level handler does nothing: it runs on the main thread, which
    may be inside ``stop.wait()``, and a handler that sets ``stop`` there deadlocks on the event's
    lock; it would also wait until the main thread is back in Python): if the process has not
    ended ``grace_s`` after the first signal it exits then with
    128 + the signal's number, naming where the main thread was and writing every thread's
    traceback, and at once on a second signal. Behind that, faulthandler's native thread ends it
    ``STOP_BACKSTOP_S`` later, writing every thread's traceback.
    """

    def __init__(self, stop: threading.Event, grace_s: float = CAR_STOP_GRACE_S) -> None:
        self.stop = stop
        self.grace_s = grace_s
        self.signum: int | None = None  # the first signal
        self._callbacks: list[Callable[[], None]] = []
        self._lock = threading.Lock()
        self._rfd = -1

    def on_stop(self, fn: Callable[[], None]) -> StopSignals:
        """Call ``fn`` (once, on the thread that hears the signal) when the first signal comes."""
        self._callbacks.append(fn)
        return self

    def install(self) -> StopSignals:
        """Take SIGTERM and SIGINT (from the main thread: Python's rule for signal handlers)."""
        rfd, wfd = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._rfd = rfd
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._handler)
        signal.set_wakeup_fd(wfd, warn_on_full_buffer=False)
        threading.Thread(target=self._watch, name="stop-signals", daemon=True).start()
        return self

    def _handler(self, signum: int, _frame: object) -> None:
        """Nothing: the watcher thread hears the signal (the wakeup descriptor) and starts the stop.
        A handler runs on the main thread between two bytecodes, which may be inside
        ``stop.wait()`` holding the event's lock: setting the event from here would wait for that
        lock for good."""

    def begin(self, signum: int) -> bool:
        """Start the stop for ``signum``; False if it had started already."""
        with self._lock:
            if self.signum is not None:
                return False
            self.signum = signum
        log.info("signal %d: stopping (the process ends within %.1f s)", signum, self.grace_s)
        faulthandler.dump_traceback_later(self.grace_s + STOP_BACKSTOP_S, exit=True, file=sys.stderr)
        self.stop.set()
        for fn in self._callbacks:
            try:
                fn()
            except Exception as exc:  # a callback must not keep the others (or the stop) from running
                log.warning("stop callback %r failed: %s", fn, exc)
        return True

    def _watch(self) -> None:
        deadline: float | None = None
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                ready = select.select([self._rfd], [], [], left)[0]
                data = os.read(self._rfd, 64) if ready else b""
            except (BlockingIOError, InterruptedError):
                continue
            for signum in data:
                if signum not in (signal.SIGTERM, signal.SIGINT):
                    continue
                if deadline is None:
                    self.begin(signum)
                    deadline = time.monotonic() + self.grace_s
                else:
                    self._exit(signum, f"signal {signum} again while stopping: exiting now")
            if deadline is not None and not data and time.monotonic() >= deadline:
                self._exit(self.signum or signal.SIGTERM,
                           f"still stopping {self.grace_s:.1f} s after signal {self.signum} (the main thread is "
                           f"at {main_thread_at()}): exiting now")

    @staticmethod
    def _exit(signum: int, why: str) -> None:
        log.error("%s", why)
        for h in logging.getLogger().handlers:
            with contextlib.suppress(Exception):
                h.flush()
        with contextlib.suppress(Exception):  # every thread's traceback: where the stop was stuck
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        os._exit(128 + signum)


def main_thread_at(depth: int = 4) -> str:
    """Where the main thread is: its innermost frames (file:line in function), callers after."""
    frame = sys._current_frames().get(threading.main_thread().ident or -1)
    where: list[str] = []
    while frame is not None and len(where) < depth:
        where.append(f"{frame.f_code.co_filename}:{frame.f_lineno} in {frame.f_code.co_name}")
        frame = frame.f_back
    return ", called from ".join(where) or "an unknown place"
