"""Ctrl-C and SIGTERM during a sweep.

XLA does not hand control back to Python in the middle of a compiled chunk, so a signal is only seen
once the chunk in flight has been computed. A sweep therefore treats the first Ctrl-C / SIGTERM as a
request: the chunk in flight is finished and checkpointed, then the sweep stops (exit 130) and a rerun
of the same command resumes from there. A second one stops at once, losing the chunk in flight.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Callable, Iterator


def raise_interrupt(signum, frame):
    """A handler that turns SIGTERM into KeyboardInterrupt at once (the worker parent's loop, which
    is never inside XLA)."""
    raise KeyboardInterrupt(f"signal {signum}")


class StopRequest:
    """Whether a stop was asked for and by which signal; `check()` raises KeyboardInterrupt once one
    was (call it where stopping loses nothing: after a checkpoint, before a piece starts)."""

    def __init__(self, say: Callable[[str], None] = print):
        self.reason: str | None = None
        self._say = say

    def handler(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self.reason is not None:
            raise KeyboardInterrupt(f"{name} again")
        self.reason = name
        self._say(f"{name}: stopping once the chunk in flight is checkpointed ({name} again stops at once "
                  f"and loses it)")

    def check(self) -> None:
        if self.reason is not None:
            raise KeyboardInterrupt(self.reason)


@contextlib.contextmanager
def deferred(request: StopRequest) -> Iterator[StopRequest]:
    """SIGINT and SIGTERM go to `request.handler` inside the block (main thread only: elsewhere
    Python delivers no signals, and the block leaves the handlers alone); the old handlers after. A
    signal this process ignores stays ignored (a shell without job control starts `cmd &` with SIGINT
    ignored, so that a Ctrl-C meant for the foreground does not stop it)."""
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    wanted = [s for s in (signal.SIGINT, signal.SIGTERM) if signal.getsignal(s) is not signal.SIG_IGN]
    old = {s: signal.signal(s, request.handler) for s in wanted}
    try:
        yield request
    finally:
        for s, h in old.items():
            signal.signal(s, h)
