"""How a run stops: Ctrl-C (SIGINT, exit 130) or SIGTERM (exit 143), at any moment, with one line.

Standard library only: `python -m aope_trainer.train` (train.sh) installs it before the trainer's imports, which
take seconds (torch), so that a Ctrl-C during them is one line too.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator

__all__ = ["StopSignals", "Terminated", "exit_code", "stop_signals"]


class Terminated(KeyboardInterrupt):
    """SIGTERM: stops a run as Ctrl-C does (how a run started in the background, whose SIGINT the shell ignores,
    is stopped cleanly: its worker processes end with it, its checkpoints are written atomically)."""


class StopSignals:
    """Ctrl-C (SIGINT) and SIGTERM stop a run by raising KeyboardInterrupt (Terminated for SIGTERM) once; later
    ones are ignored while it closes. Inside `held()` the stop waits until the block is done: an iteration's log
    row and checkpoints, or a new run's first files, are written whole or not at all."""

    def __init__(self) -> None:
        self._holding = 0
        self._pending: KeyboardInterrupt | None = None

    def install(self) -> None:
        if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:  # `nohup … &`: SIGTERM stops such a run
            signal.signal(signal.SIGINT, self._stop)
        signal.signal(signal.SIGTERM, self._stop)

    def _stop(self, signum: int, frame: object) -> None:
        for kind in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(kind) == self._stop:
                signal.signal(kind, signal.SIG_IGN)
        stop = Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
        if not self._holding:
            raise stop
        self._pending = stop

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        self._holding += 1
        try:
            yield
        finally:
            self._holding -= 1
            if not self._holding and self._pending is not None:
                stop, self._pending = self._pending, None
                raise stop


def exit_code(stop: KeyboardInterrupt) -> int:
    return 143 if isinstance(stop, Terminated) else 130


stop_signals = StopSignals()
