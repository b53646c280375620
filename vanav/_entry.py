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


def _unraisable(info) -> None:
    """An interrupt raised where Python cannot pass it on -- a weak-reference callback of the
    import machinery, a destructor -- is only printed as "Exception ignored" and the run went on
    (a demo interrupted while it loaded ran to its end): here it ends the run as any interrupt."""
    if isinstance(info.exc_value, KeyboardInterrupt) or info.exc_type is KeyboardInterrupt:
        _interrupted()
    sys.__unraisablehook__(info)


def install() -> None:
    """SIGTERM handled as Ctrl-C, and an interrupt that Python would swallow not swallowed."""
    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.unraisablehook = _unraisable


def entry() -> None:
    """Handle SIGTERM as Ctrl-C, load the command line, run it (:func:`vanav.cli.entry`)."""
    install()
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
