"""A clean stop on SIGTERM / SIGINT.

Inside `stop_on_signals()`, the first SIGTERM or SIGINT is recorded. Where the caller has said a
safe point is near (`deferring()`, e.g. the fitting loop, which checks `requested` after every
iteration and then writes a checkpoint), the stop waits for it; anywhere else it raises `StopRequested`
at once (every file the tool writes is written atomically, so stopping anywhere is as safe as a
SIGKILL, and the last checkpoint stays valid). A second signal while a stop is pending raises at once.
Outside the main thread nothing is installed (`requested` stays None).

A handler that raises while C code is calling back into Python (e.g. `os.fspath` running a path's
`__fspath__`) can reach the caller wrapped: CPython then raises `SystemError("... returned a result with
an exception set")` with the `StopRequested` as its cause. `stop_in_chain` finds it in such a chain, so
that callers treat the wrapped stop as the stop it is.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager


class StopRequested(Exception):
    """A stop was asked for by a signal; `signum` is the signal."""

    def __init__(self, signum: int, message: str = "") -> None:
        self.signum = signum
        super().__init__(message or f"stopped by {signal.Signals(signum).name}")

    @property
    def exit_code(self) -> int:
        """The conventional exit status of a process ended by this signal (128 + signal number)."""
        return 128 + int(self.signum)


def stop_in_chain(exc: BaseException | None) -> StopRequested | None:
    """The `StopRequested` that `exc` is or was raised from (its `__cause__` / `__context__` chain), else None."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, StopRequested):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


class Stopper:
    def __init__(self) -> None:
        self.requested: int | None = None
        self._defer = 0

    def _handle(self, signum, _frame) -> None:
        pending = self.requested is not None
        self.requested = signum
        if self._defer == 0 or pending:
            raise StopRequested(signum)

    @contextmanager
    def deferring(self):
        """Within this block a signal only sets `requested`; the block must reach a safe point soon."""
        self._defer += 1
        try:
            yield self
        finally:
            self._defer -= 1
        if self.requested is not None:
            raise StopRequested(self.requested)


@contextmanager
def stop_on_signals(signals=(signal.SIGTERM, signal.SIGINT)):
    stopper = Stopper()
    if threading.current_thread() is not threading.main_thread():
        yield stopper
        return
    previous = {s: signal.signal(s, stopper._handle) for s in signals}
    try:
        yield stopper
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
