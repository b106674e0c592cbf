"""The text files of a run directory, written so that no kill leaves them half-written or lost.

* ``atomic_write_text``: config.json, sweep.json, and every rewrite of metrics.csv go to a
  temporary file in the same directory, are fsynced, and are renamed over the old file
  (``os.replace`` is atomic), so a reader, or a run killed at any instant, sees the old file
  or the new one, never an empty or partial one.
* ``MetricsLog``: metrics.csv. Rows are appended, one ``write`` per chunk of updates, flushed
  and fsynced before the checkpoint of those updates is saved, so the file always holds at least
  the rows up to the newest checkpoint. Opening it for a resumed run repairs it: a torn last row
  (a kill in the middle of an append) is dropped, rows after the restored update are trimmed (the
  resumed run recomputes them, identically), and the repaired file is written atomically. Rows up
  to the restored update are never dropped.
* ``read_json``: a JSON file whose errors (missing, not UTF-8, not JSON) name the file.

docs/training.md ("Reliability") describes what each kind of kill leaves behind.
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
import uuid
from typing import Sequence


class RunFileError(ValueError):
    """A file of a run directory is missing, unreadable or malformed; the message names it."""


def _fsync_dir(directory: str) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return  # not supported here (e.g. some network file systems): the rename is still atomic
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path, write, binary: bool = False) -> None:
    """Replace ``path`` by the file that ``write(fh)`` fills, atomically: a unique temporary file
    in the same directory (so the rename stays on one file system; "x" creates it with the user's
    umask, unlike mkstemp's 0600), fsynced, renamed over ``path``, the directory fsynced; a failure
    removes the temporary file and leaves ``path`` as it was."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(directory, f".{os.path.basename(path)}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with (open(tmp, "xb") if binary else open(tmp, "x", encoding="utf-8", newline="")) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(directory)


def atomic_write_text(path: str, text: str) -> None:
    """Replace ``path`` by a file holding ``text``, atomically (see the module docstring)."""
    atomic_write(path, lambda fh: fh.write(text))


def write_json(path: str, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def read_json(path: str, what: str = "file"):
    """The JSON value in ``path``; ``RunFileError`` naming the file if it cannot be read or parsed."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except FileNotFoundError as e:
        raise RunFileError(f"{path} does not exist") from e
    except OSError as e:
        raise RunFileError(f"{path}: cannot read the {what} ({e.strerror or e})") from e
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise RunFileError(f"{path}: the {what} is not UTF-8 text (byte {e.start}); it is corrupt") from e
    except json.JSONDecodeError as e:
        raise RunFileError(f"{path}: the {what} is not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from e


def _csv_line(fields: Sequence[str], row: dict) -> str:
    buf = io.StringIO()
    csv.DictWriter(buf, fieldnames=list(fields), lineterminator="\n").writerow(row)
    return buf.getvalue()


def read_metrics(path: str, fields: Sequence[str]) -> tuple[list[dict], list[str]]:
    """(the complete rows of metrics.csv as dicts of strings, notes on what was repaired).

    A last line without its newline, or with the wrong number of columns, is a torn append and is
    dropped (with a note). Any other malformed line raises ``RunFileError`` naming the file and
    line: that is not something a kill produces, and guessing would lose data.
    """
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as e:
        raise RunFileError(f"{path}: cannot read the metrics ({e.strerror or e})") from e
    notes: list[str] = []
    lines = data.split(b"\n")
    torn = lines.pop()  # the bytes after the last newline: b"" when the file ends with a complete line
    if torn:
        notes.append(f"dropped a torn last row ({len(torn)} bytes without a newline)")
    if not lines:  # empty, or a torn header: nothing was recorded yet
        return [], notes
    try:
        text = [ln.decode("utf-8") for ln in lines]
    except UnicodeDecodeError as e:
        raise RunFileError(f"{path}: not UTF-8 text; metrics.csv is corrupt (move it away to start it afresh)") from e
    header = next(csv.reader([text[0]]))
    if header != list(fields):
        raise RunFileError(f"{path}: line 1 is not the metrics header (expected {len(fields)} columns "
                           f"{','.join(fields[:3])},...; got {text[0][:60]!r})")
    rows = []
    for i, line in enumerate(text[1:], start=2):
        values = next(csv.reader([line]), [])
        problem = None
        if len(values) != len(fields):
            problem = f"{len(values)} columns instead of {len(fields)}"
        else:
            row = dict(zip(fields, values))
            try:
                int(row["update"]), int(row["seed"])
            except ValueError:
                problem = f"update {row['update']!r} / seed {row['seed']!r} are not integers"
        if problem is None:
            rows.append(row)
        elif i == len(text):  # a row torn on a newline boundary would end here too
            notes.append(f"dropped a malformed last row (line {i}: {problem})")
        else:
            raise RunFileError(f"{path} line {i}: {problem}; metrics.csv is corrupt (fix or move it away)")
    return rows, notes


class MetricsLog:
    """metrics.csv of one run directory: repaired on open, appended atomically per chunk.

    Args:
      path: the file.
      fields: its columns (the header).
      keep_through: the update the run starts from; rows after it are trimmed.
      log: where notes about repairs go (a callable taking a string).

    Attributes:
      kept: the rows (dicts of strings) kept from an earlier attempt, those through ``keep_through``.
    """

    def __init__(self, path: str, fields: Sequence[str], keep_through: int, log=None):
        self.path, self.fields = path, list(fields)
        log = log or (lambda s: print(s, file=sys.stderr))
        rows: list[dict] = []
        if os.path.exists(path):
            rows, notes = read_metrics(path, self.fields)
            for n in notes:
                log(f"{path}: {n}")
            later = [r for r in rows if int(r["update"]) > keep_through]
            rows = [r for r in rows if int(r["update"]) <= keep_through]
            if later:
                log(f"{path}: trimmed {len(later)} row(s) after update {keep_through} (recomputed by this run)")
        have = max((int(r["update"]) for r in rows), default=0)
        if keep_through > 0 and have < keep_through:
            # Rows are written before the checkpoint of their updates, so this means the file was
            # edited or deleted by hand; the rows of the missing updates cannot be recomputed.
            log(f"{path}: holds rows through update {have} but the run resumes from update {keep_through}: "
                f"the rows of updates {have + 1}..{keep_through} are missing")
        atomic_write_text(path, ",".join(self.fields) + "\n" + "".join(_csv_line(self.fields, r) for r in rows))
        self.kept = rows
        self._fh = open(path, "a", encoding="utf-8", newline="")

    def append(self, rows: Sequence[dict]) -> None:
        """Append ``rows`` in one write and put them on disk (before the checkpoint they precede)."""
        self._fh.write("".join(_csv_line(self.fields, r) for r in rows))
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()
