"""SIGINT and SIGTERM stop a run between two control cycles.

An exception raised by a signal handler can land anywhere, e.g. halfway
through sending a block of rows to the log writer, which would leave the
pipe and the log in an undefined state. Instead the handlers only note the
request; the run loops check it once per cycle, write what they have and
raise :class:`RunStopped`, so the log is finished and the report of what
was logged written before the process exits (130 for SIGINT, 143 for
SIGTERM). A second signal stops at once.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

EXIT_STATUS = {"SIGINT": 130, "SIGTERM": 143}


class RunStopped(Exception):
    """A run ended early on request; ``signal_name`` says which signal."""

    def __init__(self, signal_name: str) -> None:
        super().__init__(f"stopped by {signal_name}")
        self.signal_name = signal_name

    @property
    def exit_status(self) -> int:
        return EXIT_STATUS.get(self.signal_name, 1)


class _StopRequest:
    def __init__(self) -> None:
        self.signal_name: str | None = None

    @property
    def requested(self) -> bool:
        return self.signal_name is not None

    def check(self) -> None:
        """Raise RunStopped if a stop was requested."""
        if self.signal_name is not None:
            raise RunStopped(self.signal_name)


STOP = _StopRequest()


def _handler(signum: int, frame: FrameType | None) -> None:
    name = signal.Signals(signum).name
    if STOP.requested:  # the second one: stop now
        signal.signal(signum, signal.SIG_DFL)
        raise KeyboardInterrupt if signum == signal.SIGINT else SystemExit(EXIT_STATUS[name])
    STOP.signal_name = name


@contextmanager
def graceful_stop() -> Iterator[None]:
    """Within this block SIGINT and SIGTERM request a stop (see module doc)."""
    STOP.signal_name = None
    previous = {s: signal.signal(s, _handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        STOP.signal_name = None
