"""SIGINT and SIGTERM as one exception, deferred while the run directory is being updated.

Schedulers and ``timeout`` stop a job with SIGTERM, a user with Ctrl-C (SIGINT); the training
loop treats both alike: save a checkpoint, print one line, exit with 128 + the signal number
(130, 143). Python runs a signal handler in the main thread between bytecodes, so a signal that
arrives while a compiled XLA call runs takes effect when the call returns; the handler then
raises :class:`Interrupted`, unless the loop is inside :meth:`StopSignals.deferred` (running a
chunk of updates and recording it, writing metrics.csv, saving a checkpoint), where the signal is
remembered and raised when the block ends. So a signal during a chunk keeps that chunk's updates
(they are recorded, then saved as the interrupted run's checkpoint), an interrupt never lands
between a checkpoint's save and the bookkeeping around it (a second save of the same update was
orbax's ``StepAlreadyExistsError``), and a second signal during the final save does not cut it short.
A signal that Python takes where an exception cannot propagate (a garbage-collector callback) is
not lost either: it is raised at the next safe point (:meth:`StopSignals.check`).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """A SIGINT or SIGTERM; ``exit_status`` is the shell's convention, 128 + the signal number."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum
        self.name = signal.Signals(signum).name
        self.exit_status = 128 + signum


class StopSignals:
    """Context manager: while active, SIGINT and SIGTERM raise :class:`Interrupted`.

    Outside the main thread (where Python cannot install handlers) it does nothing.
    """

    def __init__(self):
        self._old = {}
        self._depth = 0
        self.pending: int | None = None

    def _handler(self, signum, frame):
        if self._depth:
            if self.pending is None:
                self.pending = signum
            return
        raise Interrupted(signum)

    def _unraisable(self, info):
        # Python runs a signal handler wherever the main thread is, also inside a garbage-collector
        # callback (jax registers one) or a __del__, where an exception cannot propagate: Python
        # prints it and carries on, and the signal would be lost (a training seed kept running
        # after a SIGTERM, with a traceback in its log). It is remembered instead, silently, and
        # raised at the next safe point (check, or the end of a deferred block).
        if isinstance(info.exc_value, Interrupted):
            if self.pending is None:
                self.pending = info.exc_value.signum
            return
        self._old_unraisable(info)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in SIGNALS:
                self._old[s] = signal.signal(s, self._handler)
            self._old_unraisable, sys.unraisablehook = sys.unraisablehook, self._unraisable
        return self

    def __exit__(self, *exc):
        for s, old in self._old.items():
            signal.signal(s, old)
        if self._old:
            sys.unraisablehook = self._old_unraisable
        self._old = {}
        return False

    def check(self) -> None:
        """A safe point: raise :class:`Interrupted` for a signal that came while it could not be
        raised (one taken inside a garbage-collector callback)."""
        if self.pending is not None and not self._depth:
            signum, self.pending = self.pending, None
            raise Interrupted(signum)

    @contextlib.contextmanager
    def deferred(self, raise_pending: bool = True):
        """A block that a signal does not interrupt; a signal during it is raised at its end
        (or, with ``raise_pending=False``, for the final save of an interrupted run, dropped)."""
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
            if not raise_pending and not self._depth:
                self.pending = None
        if raise_pending:
            self.check()
