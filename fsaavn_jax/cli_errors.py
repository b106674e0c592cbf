"""One-line error reports for the command-line tools (``train``, ``evaluate``).

A tool's ``main`` runs inside :func:`run_cli`: an error a user can act on (a bad flag value, a
missing or corrupt file, malformed data) is printed as one line, ``fsaavn_jax: error: ...``, and
the process exits with status 2, the status argparse uses for usage errors. Anything else is an
internal error: one line too, exit status 1, with a hint to rerun with ``--debug``, which lets
every exception through with its traceback (docs/training.md, "Reliability").
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

PREFIX = "fsaavn_jax: error: "
USAGE_STATUS = 2
INTERNAL_STATUS = 1


class UsageError(ValueError):
    """A command-line value is invalid or does not fit the others; the message names the flag."""


class ErrorParser(argparse.ArgumentParser):
    """argparse whose errors are one line (``fsaavn_jax: error: argument --x: ...``, exit 2), with
    no usage block: the flag and the problem are in the line, ``--help`` lists the rest."""

    def error(self, message: str):
        print(f"{PREFIX}{message} (--help lists the flags)", file=sys.stderr)
        raise SystemExit(USAGE_STATUS)


def one_line(error: BaseException) -> str:
    """The exception's message on one line (messages that span lines are joined with '; ')."""
    text = str(error).strip()
    if isinstance(error, KeyError) and text.startswith("'"):
        text = f"missing key {text}"
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return "; ".join(lines) or type(error).__name__


def is_user_error(error: BaseException) -> bool:
    """Errors whose message says what to fix: bad values (``ValueError``, which ``UsageError``,
    ``SceneError``/``SoundSpacesError``, ``RunFileError`` and ``CheckpointError`` are) and file
    system errors (``OSError``: missing, unreadable, read-only, exists; its message holds the path)."""
    return isinstance(error, (ValueError, OSError)) and not isinstance(error, UnicodeError)


def run_cli(main: Callable[[Sequence[str]], object], argv: Sequence[str] | None = None) -> None:
    """Run ``main(argv)``; report an exception as one line and exit (see the module docstring).

    ``--debug`` anywhere in ``argv`` re-raises instead. ``SystemExit`` (argparse, the signal
    handlers' exit statuses) passes through unchanged.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        main(argv)
    except SystemExit:
        raise
    except KeyboardInterrupt:
        # An interrupt the training loop did not turn into a checkpoint (e.g. during scene loading).
        if debug:
            raise
        print("fsaavn_jax: interrupted", file=sys.stderr)
        raise SystemExit(130)
    except Exception as e:  # noqa: BLE001 - the point is to report every error as one line
        if debug:
            raise
        if isinstance(e, FloatingPointError):  # a non-finite loss: the message names the last good checkpoint
            print(f"fsaavn_jax: {one_line(e)}", file=sys.stderr)
            raise SystemExit(INTERNAL_STATUS)
        if is_user_error(e):
            print(PREFIX + one_line(e), file=sys.stderr)
            raise SystemExit(USAGE_STATUS)
        print(f"{PREFIX}internal error: {type(e).__name__}: {one_line(e)} (rerun with --debug for the traceback)",
              file=sys.stderr)
        raise SystemExit(INTERNAL_STATUS)
