"""Checkpoints of the whole training state, written atomically with orbax, keeping the last k.

What is saved is the complete ``RunnerState``: parameters, optimiser state, environment states,
the current observations, GRU states, the random key and the update counter. Restoring it and
running on is therefore the same computation as never having stopped (the tests check the
parameters bitwise on CPU).

orbax writes each checkpoint into a temporary directory and renames it when complete, so a run
killed mid-write leaves the previous checkpoints intact (and the temporary directory, which the
next ``Checkpointer`` of the run removes). A checkpoint that is complete but corrupt on disk
(truncated array data, a garbled ``_METADATA`` or manifest) fails to restore with a
``CheckpointError`` that names its directory and the reason in one line; ``restore_newest``
then falls back to the next older one (docs/training.md, "Reliability").
"""

from __future__ import annotations

import logging
import os
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(ValueError):
    """A checkpoint is missing or does not restore; the message names its directory."""


def _reason(error: BaseException) -> str:
    """One short line from orbax/TensorStore's error (they append a multi-line JSON spec)."""
    text = str(error)
    for cut in (" See full TensorStore details", " [tensorstore_spec", "\n"):
        text = text.split(cut)[0]
    text = re.sub(r"\s+", " ", text).strip()
    if len(text) > 240:
        text = text[:237] + "..."
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


class _QuietOrbax:
    """Silence orbax's and absl's log records while a restore may fail: a failing restore logs
    every failed array read with a traceback; the one-line ``CheckpointError`` says it instead."""

    NAMES = ("absl", "orbax", "orbax.checkpoint", "jax._src.distributed")

    def __enter__(self):
        self._levels = [(lg, lg.level) for lg in map(logging.getLogger, self.NAMES)]
        for lg, _ in self._levels:
            lg.setLevel(logging.CRITICAL)

    def __exit__(self, *exc):
        for lg, level in self._levels:
            lg.setLevel(level)
        return False


class Checkpointer:
    """Save and restore ``RunnerState`` pytrees under ``run_dir/checkpoints/<update>``.

    ``create=False`` opens the checkpoints of an existing run for reading without creating
    ``checkpoints/`` (evaluation of a run that has none must not leave an empty folder behind).
    """

    def __init__(self, run_dir: str, keep: int = 3, create: bool = True):
        if keep < 1:
            raise ValueError(f"keep must be at least 1 (the newest checkpoint), got {keep}")
        self.run_dir = os.path.abspath(run_dir)
        self.directory = os.path.join(self.run_dir, "checkpoints")
        self._keep = keep
        self._manager = None
        if create or os.path.isdir(self.directory):
            self._manager = self._open()

    def _open(self):
        return ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=self._keep, create=True, cleanup_tmp_directories=True),
        )

    def path(self, update: int) -> str:
        return os.path.join(self.directory, str(int(update)))

    def save(self, update: int, state) -> None:
        """Write ``state`` as the checkpoint of ``update`` and wait until it is on disk.

        A complete checkpoint of ``update`` already there (an interrupt right after the loop's own
        save) is kept: it holds this same state.
        """
        if int(update) in self.updates():
            return
        self._manager.save(int(update), args=ocp.args.StandardSave(state), force=True)
        self._manager.wait_until_finished()

    def latest(self) -> int | None:
        """The update number of the newest complete checkpoint, or None."""
        if self._manager is None:
            return None
        with _QuietOrbax():  # a garbled _CHECKPOINT_METADATA is logged here; restore() names the file
            return self._manager.latest_step()

    def updates(self) -> list[int]:
        """The update numbers of every complete checkpoint kept, oldest first."""
        if self._manager is None:
            return []
        with _QuietOrbax():
            return sorted(int(u) for u in self._manager.all_steps())

    def drop_after(self, update: int) -> list[int]:
        """Delete the checkpoints of the updates after ``update``; returns their update numbers.

        For a run resumed from an older checkpoint (a sweep whose variants were not all saved at the
        newest update): it recomputes those updates and saves them again.
        """
        later = [u for u in self.updates() if u > update]
        for u in later:
            self._manager.delete(u)
        return later

    def set_aside(self, update: int) -> str:
        """Move the checkpoint of ``update`` (one that does not restore) out of ``checkpoints/``
        into ``bad_checkpoints/<update>`` (kept for inspection; the run recomputes the update and
        saves it again); returns the new path."""
        dest_dir = os.path.join(self.run_dir, "bad_checkpoints")
        os.makedirs(dest_dir, exist_ok=True)
        dest, n = os.path.join(dest_dir, str(int(update))), 1
        while os.path.exists(dest):
            dest, n = os.path.join(dest_dir, f"{int(update)}.{n}"), n + 1
        shutil.move(self.path(update), dest)
        self._manager.reload()
        return dest

    def restore(self, like=None, update: int | None = None):
        """The checkpoint of ``update`` (default: the newest), shaped like the pytree ``like``.

        Without ``like`` it comes back as orbax stored it (nested dicts of arrays), for inspection.

        Raises:
          CheckpointError: no checkpoint in the run directory, or it does not restore (naming it).
        """
        update = self.latest() if update is None else update
        if update is None:
            raise CheckpointError(f"no checkpoint under {self.directory}")
        if int(update) not in self.updates():
            raise CheckpointError(f"no checkpoint of update {update} under {self.directory} "
                                  f"(it holds {self.updates() or 'none'})")
        args = ocp.args.StandardRestore()
        if like is not None:
            args = ocp.args.StandardRestore(
                jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), like))
        try:
            with _QuietOrbax():
                state = self._manager.restore(int(update), args=args)
        except Exception as e:  # noqa: BLE001 - orbax/TensorStore raise bare Exception, ValueError, UnicodeDecodeError, ...
            raise CheckpointError(f"checkpoint {self.path(update)} does not restore ({_reason(e)})") from e
        if like is None:
            return state
        # orbax hands the arrays back committed to a device, and jit lowers committed arguments with
        # sharding annotations: a resumed run would compile a program of its own. Uncommitted, as a
        # fresh state comes out of jit, it runs the fresh run's program (one compilation, or a hit
        # in a persistent compile cache). A data-parallel run shards the state after this.
        return jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a)), state)

    def restore_newest(self, like, updates=None, check=None, log=print):
        """(update, state) of the newest checkpoint among ``updates`` (default: all) that restores.

        Each newer one that does not (or for which ``check(update, state)`` returns a reason) is
        reported through ``log``, naming it and why, and moved to ``bad_checkpoints/``.

        Raises:
          CheckpointError: none restores (the message lists each and why).
        """
        candidates = sorted(self.updates() if updates is None else updates, reverse=True)
        failures = []
        for u in candidates:
            try:
                state = self.restore(like, u)
                reason = check(u, state) if check is not None else None
                if reason:
                    raise CheckpointError(f"checkpoint {self.path(u)} is inconsistent ({reason})")
            except CheckpointError as e:
                failures.append(str(e))
                moved = self.set_aside(u)
                log(f"skipped {e}; moved it to {moved}")
                continue
            return u, state
        if not candidates:
            raise CheckpointError(f"no checkpoint under {self.directory}")
        raise CheckpointError(f"no checkpoint under {self.directory} restores: " + "; ".join(failures))

    def close(self) -> None:
        if self._manager is not None:
            self._manager.close()
