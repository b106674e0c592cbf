"""Disk caches as ``.npz`` files that are written atomically and verified when read.

The procedural scene cache (``scenes/sets.py``) and the spectrogram table cache
(``audio/spectrogram_table.py``) both use these. A write goes to a uniquely named temporary file in
the same directory, is flushed to disk, and is renamed into place (``os.replace`` is atomic on
POSIX and Windows), so a crash never leaves a half-written file under the final name. Each file
carries a SHA-256 of all its arrays (names, dtypes, shapes and bytes) under ``meta.checksum``; a
file that cannot be opened, is truncated, or whose checksum disagrees raises the caller's error
class with a message that names the file.

``read_checked_npz(..., mmap=names)`` returns the named members as read-only memory maps of the
file instead of copies in the process's memory. ``np.savez`` stores members uncompressed, so a
member's bytes lie in the file as they would in memory: every process that maps the same file reads
one copy of it in the kernel's page cache (two training processes on one machine then hold one
7.2 GB audio table, not two), and the kernel can drop those pages under memory pressure and read
them again instead of running out of memory. The checksum is still verified over every byte.
"""

from __future__ import annotations

import hashlib
import struct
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
        # The raw bytes through a view, not a copy: a memory-mapped member is hashed page by page.
        h.update(a.reshape(-1).view(np.uint8) if a.dtype.kind not in "OU" else str(a).encode())
    return h.hexdigest()


def write_checked_npz(path, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``arrays`` plus their checksum to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = dict(arrays)
    payload[CHECKSUM_KEY] = np.asarray(checksum(payload))
    atomic_write(path, lambda f: np.savez(f, **payload), binary=True)
    return path


_LOCAL_HEADER = struct.Struct("<4s22xHH")  # a zip member's local header: signature .. name and extra lengths
_LOCAL_SIGNATURE = b"PK\x03\x04"


def _member_memmap(path: Path, info: zipfile.ZipInfo) -> np.ndarray:
    """The ``.npy`` member ``info`` of the zip ``path`` as a read-only memory map.

    Raises ValueError when the member is compressed, its headers are damaged, or the file ends
    before the member's data does (``np.memmap``'s own check: a truncated file)."""
    if info.compress_type != zipfile.ZIP_STORED:
        raise ValueError(f"member {info.filename} is compressed and cannot be memory-mapped")
    with open(path, "rb") as f:
        f.seek(info.header_offset)
        signature, name_len, extra_len = _LOCAL_HEADER.unpack(f.read(_LOCAL_HEADER.size))
        if signature != _LOCAL_SIGNATURE:
            raise ValueError(f"member {info.filename} has no local header")
        f.seek(info.header_offset + _LOCAL_HEADER.size + name_len + extra_len)
        version = np.lib.format.read_magic(f)
        if version not in ((1, 0), (2, 0)):  # the versions np.savez writes for plain arrays
            raise ValueError(f"member {info.filename} has .npy format version {version}")
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
            np.lib.format.read_array_header_2_0
        shape, fortran, dtype = read_header(f)
        offset = f.tell()
    if dtype.hasobject:
        raise ValueError(f"member {info.filename} holds Python objects")
    return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order="F" if fortran else "C")


def read_checked_npz(path, error: type[Exception], what: str = "cache file",
                     mmap: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """The arrays of a file written by ``write_checked_npz`` (without the checksum); the members
    named in ``mmap`` as read-only memory maps of the file (module docstring), the others read.

    Raises ``error`` naming the file when it is unreadable or truncated, has no checksum, or its
    checksum disagrees with its contents.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: (_member_memmap(path, z.zip.getinfo(f"{k}.npy")) if k in mmap else z[k]) for k in z.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise error(f"{what} {path} is unreadable or truncated ({type(e).__name__}: {e})") from e
    stored = arrays.pop(CHECKSUM_KEY, None)
    if stored is None:
        raise error(f"{what} {path} has no checksum")
    if str(stored) != checksum(arrays):
        raise error(f"{what} {path} is corrupt: its checksum does not match its contents")
    return arrays
