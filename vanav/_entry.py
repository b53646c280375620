"""The ``vanav`` console script, kept free of imports: the signal handlers are in place before
the command line's modules (numpy, GTSAM, numba) load, so that an interrupt during those first
seconds ends in the same one line and exit status as one later."""

from __future__ import annotations

import os
import signal
import sys

EXIT_INTERRUPTED = 130


def _terminate(signum, frame):
    raise KeyboardInterrupt


def _interrupted() -> None:
    print("vanav: interrupted", file=sys.stderr)
    sys.stderr.flush()
    os._exit(EXIT_INTERRUPTED)


def entry() -> None:
    """Handle SIGTERM as Ctrl-C, load the command line, run it (:func:`vanav.cli.entry`)."""
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        from vanav import cli
    except KeyboardInterrupt:
        _interrupted()
    except ImportError as exc:  # an interrupt inside an extension module's import surfaces as one
        if isinstance(exc.__context__, KeyboardInterrupt) or isinstance(exc.__cause__, KeyboardInterrupt):
            _interrupted()
        raise
    try:
        cli.entry()
    except KeyboardInterrupt:  # between the handlers' hand-over and main's own
        _interrupted()
