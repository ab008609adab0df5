"""How a run stops: Ctrl-C (SIGINT, exit 130) or SIGTERM (exit 143), at any moment, with one line.

Light to import: `python -m aope_trainer.train` (train.sh) installs it before the trainer's imports, which take
seconds (torch), so that a Ctrl-C during them is one line too. What must be written whole (an iteration's log row
and checkpoints, a new run's first files) is written under aope_interfaces_py.cli.stop_signals_held.
"""

from __future__ import annotations

import signal

__all__ = ["Terminated", "exit_code", "install_stop_signals"]


class Terminated(KeyboardInterrupt):
    """SIGTERM: stops a run as Ctrl-C does (how a run started in the background, whose SIGINT the shell ignores,
    is stopped cleanly: its worker processes end with it, its checkpoints are written atomically)."""


def _stop(signum: int, frame: object) -> None:
    """The first stop raises; later ones are ignored while the run closes."""
    for kind in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(kind) is _stop:
            signal.signal(kind, signal.SIG_IGN)
    raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt


def install_stop_signals() -> None:
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:  # `nohup … &`: SIGTERM stops such a run
        signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)


def exit_code(stop: KeyboardInterrupt) -> int:
    return 143 if isinstance(stop, Terminated) else 130
