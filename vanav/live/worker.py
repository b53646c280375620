"""The one shape of every source, sink and simulated device of :mod:`vanav.live`: a daemon
thread that runs ``_run`` until :meth:`Worker.stop`."""

from __future__ import annotations

import threading

__all__ = ["Worker"]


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
