"""Ctrl-C for the ``needlefuse`` process: one line ("interrupted") and exit 130, always.

While the command line starts up (importing typer, rich, numpy, ...) there is
nothing to clean up, so SIGINT there writes ``interrupted`` and leaves at once
with exit 130 (no traceback, no death by signal).  Once a command runs,
SIGINT raises :class:`Interrupted`, which unwinds normally (temporary files
are removed, see :func:`needlefuse.data.atomic_output`) and becomes the same
line and exit code.  :class:`Interrupted` is not a ``KeyboardInterrupt``, so
that typer/click cannot turn it into a silent exit.

Only the ``needlefuse`` process installs these handlers (the console script
and ``python -m needlefuse.cli``); importing the library never touches signals.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from types import FrameType

__all__ = ["EXIT_INTERRUPTED", "Interrupted", "install", "running"]

#: Exit code after Ctrl-C (128 + SIGINT), as a shell reports it.
EXIT_INTERRUPTED = 130

_phase = {"running": False}


class Interrupted(BaseException):
    """Raised by the SIGINT handler while a command runs."""


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    if _phase["running"]:
        raise Interrupted()
    try:  # start-up: nothing to clean up
        os.write(2, b"interrupted\n")
    finally:
        os._exit(EXIT_INTERRUPTED)


def _may_install() -> bool:
    if threading.current_thread() is not threading.main_thread():
        return False
    current = signal.getsignal(signal.SIGINT)
    return current is signal.default_int_handler or current is _on_sigint


def install() -> None:
    """Install the start-up SIGINT handler (if SIGINT has Python's default handler)."""
    if _may_install():
        signal.signal(signal.SIGINT, _on_sigint)


def running() -> None:
    """From now on SIGINT raises :class:`Interrupted` (if the handler is needlefuse's or Python's)."""
    if _may_install():
        _phase["running"] = True
        signal.signal(signal.SIGINT, _on_sigint)


def is_console_script() -> bool:
    """Whether this process is the ``needlefuse`` console script."""
    name = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return name in ("needlefuse", "needlefuse.exe", "needlefuse-script.py")
