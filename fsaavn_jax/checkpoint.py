"""Checkpoints of the whole training state, written atomically with orbax, keeping the last k.

What is saved is the complete ``RunnerState``: parameters, optimiser state, environment states,
the current observations, GRU states, the random key and the update counter. Restoring it and
running on is therefore the same computation as never having stopped (the tests check the
parameters bitwise on CPU).

orbax writes each checkpoint into a temporary directory and renames it when complete, so a run
killed mid-write leaves the previous checkpoints intact.
"""

from __future__ import annotations

import os

import jax
import orbax.checkpoint as ocp


class Checkpointer:
    """Save and restore ``RunnerState`` pytrees under ``run_dir/checkpoints/<update>``."""

    def __init__(self, run_dir: str, keep: int = 3):
        self.directory = os.path.abspath(os.path.join(run_dir, "checkpoints"))
        self._manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
        )

    def save(self, update: int, state) -> None:
        """Write ``state`` as the checkpoint of ``update`` and wait until it is on disk."""
        self._manager.save(int(update), args=ocp.args.StandardSave(state), force=True)
        self._manager.wait_until_finished()

    def latest(self) -> int | None:
        """The update number of the newest complete checkpoint, or None."""
        return self._manager.latest_step()

    def updates(self) -> list[int]:
        """The update numbers of every complete checkpoint kept, oldest first."""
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

    def restore(self, like=None, update: int | None = None):
        """The checkpoint of ``update`` (default: the newest), shaped like the pytree ``like``.

        Without ``like`` it comes back as orbax stored it (nested dicts of arrays), for inspection.

        Raises:
          FileNotFoundError: no checkpoint in the run directory (naming it).
        """
        update = self.latest() if update is None else update
        if update is None:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        if like is None:
            return self._manager.restore(int(update), args=ocp.args.StandardRestore())
        abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), like)
        return self._manager.restore(int(update), args=ocp.args.StandardRestore(abstract))

    def close(self) -> None:
        self._manager.close()
