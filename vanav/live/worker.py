"""The one shape of every source, sink and simulated device of :mod:`vanav.live`: a daemon
thread that runs ``_run`` until :meth:`Worker.stop`."""

from __future__ import annotations

import threading

__all__ = ["Worker", "ignore_stop_signals", "orphaned", "start_shielded"]


def orphaned() -> bool:
    """For a worker process: whether the runtime that started it has died without stopping it (a
    kill, an ``os._exit``); the worker then ends by itself."""
    import multiprocessing as mp

    parent = mp.parent_process()
    return parent is not None and not parent.is_alive()


def start_shielded(proc) -> None:
    """Start a worker process with SIGINT and SIGTERM blocked, a mask it inherits: it is shielded
    from a signal to the whole process group from its first instruction -- before it could ignore
    them itself, while it loads -- and this process receives the signal once unblocked."""
    import signal

    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        proc.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def ignore_stop_signals() -> None:
    """For a worker process: SIGINT and SIGTERM ignored. The runtime stops its workers itself; a
    signal to the whole process group (a terminal's Ctrl-C, systemd's stop, ``timeout``) would
    otherwise kill one while it waits on a shared event, and the runtime's ``set()`` of that event
    would then block for ever. A worker whose runtime died ends by itself (it watches its parent)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


class Worker:
    """Subclasses call ``super().__init__(name)``, loop in ``_run`` while ``self._stop`` is not
    set, and release what they hold in ``_close``."""

    def __init__(self, name: str):
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self):
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._close()

    def _run(self) -> None:  # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def _close(self) -> None:
        pass
