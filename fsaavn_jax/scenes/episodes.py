"""A dataset's episodes as arrays over a ``SceneBank``: what SoundSpaces and CMHM evaluate on.

SoundSpaces' AudioGoal episodes (``datasets/audionav/<dataset>/v1/<split>/...json.gz``) fix, per
episode, the agent's start position and rotation, the goal (here the moving target's start), the
sound and the geodesic distance between start and goal. Comparing with SoundSpaces, CMHM or the
paper needs exactly those episodes: the uniform generator of ``envs/avnav.py`` draws others. An
``EpisodeTable`` carries them into the compiled program as data (changing the table does not
recompile as long as its length stays the same); ``data/soundspaces.py`` builds it from the
files.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class EpisodeTable:
    """E episodes over a bank's scene slots.

    Attributes:
      scene: i32[E] the bank slot of the episode's scene.
      start_node: i32[E] the agent's start node (bank node index within that scene).
      start_heading: i32[E] the agent's start heading (0 E, 1 N, 2 W, 3 S).
      goal_node: i32[E] the goal's node: where the target starts.
      sound: i32[E] index into the audio source's ``sound_names``.
      geodesic: f32[E] the dataset's geodesic distance start -> goal in metres
        (``info["geodesic_distance"]``), kept to check the graph against the dataset.
    """

    scene: jnp.ndarray
    start_node: jnp.ndarray
    start_heading: jnp.ndarray
    goal_node: jnp.ndarray
    sound: jnp.ndarray
    geodesic: jnp.ndarray

    @property
    def num_episodes(self) -> int:
        return int(self.scene.shape[0])

    @classmethod
    def from_rows(cls, rows: Sequence[dict]) -> "EpisodeTable":
        """From dicts with the attribute names as keys (one per episode, in order)."""
        if not rows:
            raise ValueError("an episode table needs at least one episode")
        ints = ("scene", "start_node", "start_heading", "goal_node", "sound")
        cols = {k: jnp.asarray(np.array([r[k] for r in rows], np.int32)) for k in ints}
        cols["geodesic"] = jnp.asarray(np.array([r["geodesic"] for r in rows], np.float32))
        return cls(**cols)

    def check_matches(self, bank) -> None:
        """Raise ValueError unless every episode lies in a real scene slot, on real nodes, with a
        heading in 0..3 (a table built for another bank)."""
        scene = np.asarray(self.scene)
        n = np.asarray(bank.num_nodes)
        mask = np.asarray(bank.scene_mask)
        bad = ((scene < 0) | (scene >= mask.size))
        if bad.any():
            raise ValueError(f"episode {int(np.flatnonzero(bad)[0])}: scene slot out of range 0..{mask.size - 1}")
        bad = ~mask[scene]
        for nodes in (np.asarray(self.start_node), np.asarray(self.goal_node)):
            bad = bad | (nodes < 0) | (nodes >= n[scene])
        heading = np.asarray(self.start_heading)
        bad = bad | (heading < 0) | (heading > 3)
        if bad.any():
            e = int(np.flatnonzero(bad)[0])
            raise ValueError(f"episode {e} does not fit the bank: scene slot {int(scene[e])}, start node "
                             f"{int(self.start_node[e])}, goal node {int(self.goal_node[e])}, heading {int(heading[e])}")

    def geodesic_agreement(self, bank) -> dict:
        """How the bank's graph distances agree with the dataset's geodesics, over the episodes
        whose file gives one.

        SoundSpaces measures ``geodesic_distance`` on the scene's navmesh; SPLT, SNAT and the rest
        here measure shortest paths on the 4-connected grid graph (``SceneBank.dist`` x
        ``grid_size``). A grid path is never much shorter than the navmesh's (points sit on the
        mesh) and can be up to sqrt(2) longer on diagonals; a ratio far outside [0.9, 1.5], or
        many episodes off by more than one grid step, means the graph does not match the scene
        (another grid size, nodes lost to the largest-component cut). Returns
        ``{"episodes", "with_geodesic", "ratio_median", "ratio_p5", "ratio_p95",
        "within_one_step"}`` (ratios graph / file; NaN when no episode has a positive geodesic).
        """
        scene = np.asarray(self.scene)
        hops = np.asarray(bank.dist)[scene, np.asarray(self.start_node), np.asarray(self.goal_node)]
        step = np.asarray(bank.grid_size, np.float64)[scene]
        graph = hops.astype(np.float64) * step
        file = np.asarray(self.geodesic, np.float64)
        ok = np.isfinite(file) & (file > 0)
        ratio = graph[ok] / file[ok]
        nan = float("nan")
        return {
            "episodes": self.num_episodes,
            "with_geodesic": int(ok.sum()),
            "ratio_median": float(np.median(ratio)) if ratio.size else nan,
            "ratio_p5": float(np.percentile(ratio, 5)) if ratio.size else nan,
            "ratio_p95": float(np.percentile(ratio, 95)) if ratio.size else nan,
            "within_one_step": float(np.mean(np.abs(graph[ok] - file[ok]) <= step[ok] + 1e-6)) if ratio.size else nan,
        }
