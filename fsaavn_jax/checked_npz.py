"""Disk caches as ``.npz`` files that are written atomically and verified when read.

The procedural scene cache (``scenes/sets.py``) and the spectrogram table cache
(``audio/spectrogram_table.py``) both use these. A write goes to a uniquely named temporary file in
the same directory, is flushed to disk, and is renamed into place (``os.replace`` is atomic on
POSIX and Windows), so a crash never leaves a half-written file under the final name. Each file
carries a SHA-256 of all its arrays (names, dtypes, shapes and bytes) under ``meta.checksum``; a
file that cannot be opened, is truncated, or whose checksum disagrees raises the caller's error
class with a message that names the file.
"""

from __future__ import annotations

import hashlib
import zipfile
from pathlib import Path

import numpy as np

from fsaavn_jax.run_files import atomic_write

CHECKSUM_KEY = "meta.checksum"


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 hex digest of the arrays' names, dtypes, shapes and contents, in name order."""
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes() if a.dtype.kind not in "OU" else str(a).encode())
    return h.hexdigest()


def write_checked_npz(path, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``arrays`` plus their checksum to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = dict(arrays)
    payload[CHECKSUM_KEY] = np.asarray(checksum(payload))
    atomic_write(path, lambda f: np.savez(f, **payload), binary=True)
    return path


def read_checked_npz(path, error: type[Exception], what: str = "cache file") -> dict[str, np.ndarray]:
    """The arrays of a file written by ``write_checked_npz`` (without the checksum).

    Raises ``error`` naming the file when it is unreadable or truncated, has no checksum, or its
    checksum disagrees with its contents.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise error(f"{what} {path} is unreadable or truncated ({type(e).__name__}: {e})") from e
    stored = arrays.pop(CHECKSUM_KEY, None)
    if stored is None:
        raise error(f"{what} {path} has no checksum")
    if str(stored) != checksum(arrays):
        raise error(f"{what} {path} is corrupt: its checksum does not match its contents")
    return arrays
