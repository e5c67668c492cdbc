"""Stopping `sfl train` cleanly: the first SIGTERM or SIGINT is noted and the run stops at its next update
boundary with a checkpoint (docs/runs.md), and the exit code that tells a caller how it ended."""

from __future__ import annotations

import os
import signal
import threading

STOP_SIGNALS = ("SIGTERM", "SIGINT")
# A process id, set by `sfl sweep` for the `sfl train` it starts: once that process is no longer the trainer's
# parent (it ended, however it was stopped or killed), the run stops as for a SIGTERM.
PARENT_ENV = "SFL_STOP_WITH_PARENT"
PARENT_ENDED = "parent ended"


class GracefulStop:
    """While entered (in the main thread; elsewhere it does nothing): the first SIGTERM or SIGINT is only
    noted (`signal`: its name), for the host loop to stop at the next update boundary with a checkpoint;
    it also puts both signals back to the system's default, so a second one ends the process at once (the
    atomic writes leave the last complete checkpoint whole). The previous handlers come back on exit."""

    def __init__(self):
        self.signal: str | None = None
        self._previous: dict = {}
        parent = os.environ.get(PARENT_ENV, "")
        self._parent = int(parent) if parent.isdigit() else None

    def requested(self) -> bool:
        """Whether the run is to stop at this update boundary: a signal came, or the process named by PARENT_ENV
        is no longer this one's parent (`signal` then says PARENT_ENDED)."""
        if self.signal is None and self._parent is not None and os.getppid() != self._parent:
            self.signal = PARENT_ENDED
        return self.signal is not None

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for name in STOP_SIGNALS:
                number = getattr(signal, name)
                self._previous[number] = signal.signal(number, self._note)
        return self

    def _note(self, number, frame):
        self.signal = signal.Signals(number).name
        for other in self._previous:
            signal.signal(other, signal.SIG_DFL)

    def __exit__(self, *exc):
        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous = {}
        return False


def exit_code(status: dict) -> int:
    """The exit code of `sfl train` for its final status: 0 when finished or stopped by a budget, 128 + the
    signal's number when interrupted (the shell's convention: 143 for SIGTERM, 130 for SIGINT; 143 when its
    parent sweep ended)."""
    if status.get("state") != "interrupted":
        return 0
    return 128 + getattr(signal, status.get("signal") or "SIGTERM", signal.SIGTERM).value
