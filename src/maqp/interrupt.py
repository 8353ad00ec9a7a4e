"""Clean Ctrl-C for long loops: :class:`GracefulInterrupt` (issue 19).

The first SIGINT only sets :attr:`GracefulInterrupt.requested` and says so on stderr; the loop finishes the step it
is in, writes its checkpoint (atomically) and returns, printing what it saved and the command that resumes. A second
SIGINT exits at once with status 130 under the ``maqp`` command line (nothing is half-written: every checkpoint file
goes through a temporary file and a rename); called from Python (a script, a notebook: Python's own SIGINT handler
was in place) it raises :class:`KeyboardInterrupt` instead, so the kernel survives. Outside the main thread (where Python cannot install signal handlers), or when disabled, it does
nothing and ``requested`` stays False.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Any

__all__ = ["GracefulInterrupt", "EXIT_INTERRUPTED"]

#: the exit status of a command stopped by Ctrl-C (128 + SIGINT), after it saved its state
EXIT_INTERRUPTED = 130


class GracefulInterrupt:
    """Context manager turning the first SIGINT into a request (:attr:`requested`) and the second into an exit.

    Args:
        what: the words of the note printed at the first SIGINT: ``"interrupt: finishing WHAT, then saving ..."``.
        enabled: False → a no-op (``requested`` stays False).
    """

    def __init__(self, what: str = "the current step", enabled: bool = True) -> None:
        self.what = what
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.requested = False
        self._previous: Any = None

    def _handler(self, signum: int, frame: Any) -> None:
        if self.requested:
            if self._previous is signal.default_int_handler:  # Python / a notebook: stop as Ctrl-C always does
                signal.signal(signal.SIGINT, self._previous)
                raise KeyboardInterrupt
            sys.stderr.write("\ninterrupt: second Ctrl-C, exiting now (the last saved checkpoint is kept)\n")
            sys.stderr.flush()
            os._exit(EXIT_INTERRUPTED)
        self.requested = True
        sys.stderr.write(f"\ninterrupt: finishing {self.what}, then saving a checkpoint "
                         "(press Ctrl-C again to exit at once)\n")
        sys.stderr.flush()

    def __enter__(self) -> "GracefulInterrupt":
        if self.enabled:
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.enabled and self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
