"""Episode sets: the fixed, seeded evaluation episodes every model is played on (the package
docstring, "Episode sets", says what they hold and why)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from fsaavn_jax.envs import avnav

SET_VERSION = 1
SCENE_SPLITS = ("train", "val", "test")
DEFAULT_EPISODES = 1000  # SoundSpaces' test sets hold 1,000 episodes
DEFAULT_TRIALS = 5  # "The reported metric values are averaged over 5 trials" (section 5)


def _set_seed(env: str, scene_split: str, sound_split: str, seed: int) -> int:
    """A 31-bit seed of its own for each (env, scene split, sound split) and base seed."""
    return zlib.crc32(f"fsaavn-eval/v{SET_VERSION}/{env}/{scene_split}/{sound_split}/{int(seed)}".encode()) & 0x7FFFFFFF


@dataclasses.dataclass(frozen=True, eq=False)
class EpisodeSet:
    """A fixed set of evaluation episodes: E episodes, each played in T trials.

    Attributes:
      spec: what the set is for (JSON-able): version, env, scene_split, sound_split, seed,
        episodes, trials, num_draws.
      reset_draws: f32[E, NUM_DRAWS] episode e's start, the same in every trial
        (``AVNavEnv.reset_from_draws``).
      step_keys: u32[T, E, 2] PRNG key of trial t of episode e for the env: step i consumes
        ``jax.random.uniform(fold_in(key, i), (NUM_DRAWS,))``.
      policy_keys: u32[T, E, 2] PRNG key for the sampled actions: step i uses
        ``categorical(fold_in(key, i), logits)``.
    """

    spec: dict
    reset_draws: np.ndarray
    step_keys: np.ndarray
    policy_keys: np.ndarray

    @property
    def episodes(self) -> int:
        return int(self.reset_draws.shape[0])

    @property
    def trials(self) -> int:
        return int(self.step_keys.shape[0])

    def fingerprint(self) -> str:
        """SHA-256 (hex) of the spec and every array: equal fingerprints, equal episodes."""
        h = hashlib.sha256(json.dumps(self.spec, sort_keys=True).encode())
        for a in (self.reset_draws, self.step_keys, self.policy_keys):
            h.update(str(a.dtype).encode() + str(a.shape).encode())
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    def save(self, path: str) -> None:
        np.savez_compressed(path, spec=json.dumps(self.spec, sort_keys=True), reset_draws=self.reset_draws,
                            step_keys=self.step_keys, policy_keys=self.policy_keys)

    @classmethod
    def load(cls, path: str) -> "EpisodeSet":
        """Read a set written by ``save``. Raises ValueError naming the file when it is not one."""
        try:
            with np.load(path) as z:
                return cls(json.loads(str(z["spec"])), z["reset_draws"], z["step_keys"], z["policy_keys"])
        except (KeyError, ValueError, OSError) as e:
            raise ValueError(f"{path} is not an episode set written by fsaavn_jax.evaluate: {e}") from e


def step_draws(step_key: jnp.ndarray, i) -> jnp.ndarray:
    """f32[NUM_DRAWS] the env's uniforms at step ``i`` of the trial whose key is ``step_key`` u32[2]."""
    return jax.random.uniform(jax.random.fold_in(step_key, i), (avnav.NUM_DRAWS,))


def make_episode_set(env: str, scene_split: str, sound_split: str, episodes: int = DEFAULT_EPISODES,
                     trials: int = DEFAULT_TRIALS, seed: int = 0, dataset_episodes: int | None = None) -> EpisodeSet:
    """The episode set of (env family, scene split, sound split): the same for every model.

    Everything is drawn from ``PRNGKey(_set_seed(...))`` with threefry, so the set is the same on
    every machine and every call; the scenes, nodes and sounds it selects follow from the env it is
    played in (``reset_from_draws`` maps the draws onto the bank).

    ``dataset_episodes`` E: the env plays a dataset's E episodes (``EnvParams.episodes``, SoundSpaces'
    split): the set is then the first ``min(episodes, E)`` of them, in the dataset's order (each
    episode's scene draw is ``(j + 0.5) / E``, which ``reset_from_draws`` maps to episode j), with
    their own seeded target motion and policy keys, as CMHM's test protocol plays its episodes.
    """
    if episodes < 1 or trials < 1:
        raise ValueError(f"an episode set needs at least one episode and one trial, got {episodes} x {trials}")
    if dataset_episodes is not None:
        episodes = min(int(episodes), int(dataset_episodes))
    spec = dict(version=SET_VERSION, env=env, scene_split=scene_split, sound_split=sound_split, seed=int(seed),
                episodes=int(episodes), trials=int(trials), num_draws=avnav.NUM_DRAWS)
    if dataset_episodes is not None:
        spec["dataset_episodes"] = int(dataset_episodes)
    root = jax.random.PRNGKey(_set_seed(env, scene_split, sound_split, seed))
    k_reset, k_step, k_policy = jax.random.split(root, 3)
    reset_draws = jax.random.uniform(k_reset, (episodes, avnav.NUM_DRAWS), dtype=jnp.float32)
    if dataset_episodes is not None:
        # float32 (j + 0.5) / E: floor(u * E) == j exactly for E < 2**23 (uniform_index).
        order = (np.arange(episodes, dtype=np.float64) + 0.5) / int(dataset_episodes)
        reset_draws = reset_draws.at[:, avnav.DRAW_SCENE].set(jnp.asarray(order, jnp.float32))
    step_keys = jax.random.split(k_step, trials * episodes).reshape(trials, episodes, 2)
    policy_keys = jax.random.split(k_policy, trials * episodes).reshape(trials, episodes, 2)
    return EpisodeSet(spec, np.asarray(reset_draws), np.asarray(step_keys, np.uint32),
                      np.asarray(policy_keys, np.uint32))
