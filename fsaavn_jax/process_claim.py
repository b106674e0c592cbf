"""Claims on a piece of work shared by processes on one machine: a claim file holding the pid.

Several processes started side by side (``paper_tables.py --workers 2``, one per core) go through
the same list of work: the seeds of a table's rows, the audio tables of the training scenes. Each
takes a piece by creating its claim file exclusively (``O_CREAT | O_EXCL``, atomic on a local file
system) and writing its pid into it; a piece whose claim names a live process is left to it, and
one whose process has died is taken over, so a killed worker's piece is done by the next one.
"""

from __future__ import annotations

import os
import time


def alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this machine (one of another user counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def holder(path: str) -> int:
    """The pid written in the claim file ``path``; 0 when it is missing, empty or unreadable."""
    try:
        with open(path) as fh:
            return int(fh.read().strip() or 0)
    except (OSError, ValueError):
        return 0


def claim(path: str) -> str | None:
    """Create the claim file ``path`` for this process and return it; None when a live process on
    this machine holds it. A claim whose process has died is removed and taken; an empty one counts
    as held for 10 s (its maker may be writing its pid), then as abandoned."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pid = holder(path)
            if alive(pid) if pid else _fresh(path):  # an empty claim is being written, or was left by a crash
                return None
            try:
                os.unlink(path)  # its process is gone: take the work over
            except FileNotFoundError:
                pass
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(str(os.getpid()))
        return path
    return None


def _fresh(path: str, seconds: float = 10.0) -> bool:
    """Whether ``path`` was modified in the last ``seconds`` (False when it is gone)."""
    try:
        return time.time() - os.path.getmtime(path) < seconds
    except OSError:
        return False


def release(path: str) -> None:
    """Remove this process's claim file ``path`` (already gone is fine)."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
