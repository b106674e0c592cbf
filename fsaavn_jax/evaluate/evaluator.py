"""``python -m fsaavn_jax.evaluate``: the paper's metrics on fixed test episodes, tables and pictures.

Evaluate a run (paper section 5 and appendix B)::

    python -m fsaavn_jax.evaluate --run RUN_DIR [--split test] [--episodes 1000] [--trials 5]
                                  [--update N] [--greedy | --sample] [--render N]

restores the run's newest checkpoint (or that of update N), plays the same fixed episodes with it in
the run's environment on the *scene* split ``--split`` (the sounds follow: ``build_env(config,
split)`` takes the sound subset of the run's sound split, telephone/heard/unheard, that belongs to
the split), and writes ``RUN_DIR/eval/<split>-u<update>-<greedy|sample>/``:

* ``eval.json``: SPLT, SSPLT, SRT, R_mean, NAT, SNAT, DTGT, NDTGT, and CMHM's DSPL and DSNA, as
  mean and std over the trials (the paper reports each "averaged over 5 trials"), every trial's
  values, what was evaluated, the episode set's fingerprint, timings;
* ``eval.md`` (a table laid out like the appendix's Tables 5 and 6) and ``eval.tex`` (its LaTeX);
* ``episodes.jsonl``: one record per (trial, episode) with everything ``metrics.py`` needs, so
  every number above can be recomputed from it (``tests/test_evaluate.py`` does);
* ``episode_set.npz``: the episode set (below), and ``trajectories.npz``: agent and target node,
  heading and action at every step of every episode;
* with ``--render N``: ``render/`` with a trajectory plot (PNG, like Fig. 5) and a GIF of each of
  the first N episodes of trial 0 (``analysis/plots.py``).

Compare runs side by side, like Table 1 (best value of each column in bold)::

    python -m fsaavn_jax.evaluate --compare RUN_A RUN_B ... [--split test] [--metrics all] [--latex]

**Episode sets.** An episode is a deterministic function of uniform draws
(``AVNavEnv.reset_from_draws``/``step_from_draws``). Episode e of a set has one start draw vector,
the same in every trial, so all trials start from the same scene, sound, agent node and heading and
target node; trial k of episode e has its own key for the target's motion (the draws of step t are
``uniform(fold_in(key, t))``) and another for the sampled policy's actions. The target's motion
depends only on those draws and on whether the agent has stopped (``envs/target.py``), so every
model meets the same targets moving the same way, step for step, until it stops. The set is made
from a seed and the (env, scene split, sound split) it is for, stored with the results, and
identified by a SHA-256 fingerprint; ``--compare`` warns when the runs of a column were evaluated
on different sets or scenes.

**Episodes.** Each episode runs until the agent's STOP or the step limit (500 in the paper:
"completion of an episode indicates that the robot either catches the target in less than 500
steps, or selects the stop action precisely at the location of the moving target"), without the
env's automatic reset: one batch of episodes is one ``lax.while_loop`` that ends when all of them
have, jitted and vmapped over the batch. The measurements are the env's own ``info`` of each
episode's last step; the env is the run's with ``EnvConfig.dynamic_metrics`` on
(``with_dynamic_metrics``), so that it also measures the intercept that DSPL and DSNA need.

**Greedy or sampled.** ``--sample`` (default) draws each action from the policy's distribution, as
SoundSpaces' evaluator does (``actor_critic.act(..., deterministic=False)``); ``--greedy`` takes
the most likely action. With a greedy policy the trials still differ by the target's motion.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import glob
import hashlib
import json
import os
import sys
import time
import zlib
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fsaavn_jax.envs import MEASUREMENTS, AVNavEnv
from fsaavn_jax.envs import avnav
from fsaavn_jax.metrics import (
    CMHM_METRIC_NAMES,
    DYNAMIC_KEYS,
    METRIC_NAMES,
    compute_metrics,
    episode_metrics,
    summarize_trials,
)

SET_VERSION = 1
SCENE_SPLITS = ("train", "val", "test")
DEFAULT_EPISODES = 1000  # SoundSpaces' test sets hold 1,000 episodes
DEFAULT_TRIALS = 5  # "The reported metric values are averaged over 5 trials" (section 5)

# The identifiers the env puts in ``info`` next to the measurements, and what the records keep.
_INFO_IDS = ("truncated", "scene_idx", "start_node", "start_heading", "target_final_node")

# Display names of the paper's tables.
_FUSION_METHOD = {"fsa": "FSAAVN", "concat": "SoundSpaces", "emul": "SoundSpaces-EMul", "em": "SoundSpaces-EM",
                  "fsa2": "FSAAVN (2 tokens)"}
_FUSION_LABEL = {"fsa": "FSA", "concat": "Concat", "emul": "EMul", "em": "EM", "fsa2": "FSA2"}
_ENCODER_LABEL = {"vit-v": "ViT-V", "vit": "ViT", "capsule-v": "Capsule-V", "capsule": "Capsule"}
_VISION_LABEL = {"depth": "Depth", "rgb": "RGB", "rgbd": "RGBD", "blind": "Blind"}
_AUDIO_LABEL = {"telephone": "Telephone", "heard": "Multiple heard", "unheard": "Multiple unheard"}
_ENV_LABEL = {"replica": "Replica", "mp3d": "Matterport3D"}
# Up or down is better, and the decimals the appendix tables print.
HIGHER_IS_BETTER = {"SPLT": True, "SSPLT": True, "SRT": True, "R_mean": True, "NAT": False, "SNAT": True,
                    "DTGT": False, "NDTGT": False, "DSPL": True, "DSNA": True}
DECIMALS = {"SPLT": 3, "SSPLT": 3, "SRT": 3, "R_mean": 1, "NAT": 1, "SNAT": 3, "DTGT": 2, "NDTGT": 1, "DSPL": 3,
            "DSNA": 3}
TABLE1_METRICS = ("SPLT", "SSPLT", "SRT")


# ------------------------------------------------------------------------------------ episode sets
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


# --------------------------------------------------------------------------------- the episode loop
def _where(mask: jnp.ndarray, a, b):
    """Per-slot select on pytrees with a leading batch axis: mask bool[B], leaves [B, ...]."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)


class Evaluator(NamedTuple):
    """Plays J episodes ("jobs") on B slots; see ``make_evaluator``."""

    init: Callable  # (params, jobs) -> carry
    chunk: Callable  # (params, jobs, carry) -> carry, at most ``iterations`` steps of every slot
    num_jobs: int
    num_slots: int


def make_evaluator(env: AVNavEnv, env_params, policy, num_jobs: int, num_slots: int, greedy: bool = False,
                   iterations: int = 64) -> Evaluator:
    """Jitted functions that play ``num_jobs`` whole episodes on ``num_slots`` vmapped slots.

    ``jobs`` is a dict of ``reset_draws f32[J,D]``, ``step_keys u32[J,2]``, ``policy_keys u32[J,2]``.
    Every slot plays one episode at a time, without the env's automatic reset: from
    ``reset_from_draws(reset_draws[j])``, step i of job j uses the draws ``uniform(fold_in(
    step_keys[j], i))`` and, when sampling, ``categorical(fold_in(policy_keys[j], i), logits)``; the
    GRU state is zeroed at the episode's first step (``first``). When a slot's episode ends (STOP or
    the step limit, the env's ``done``) the slot takes the next job, so all slots stay busy until
    the jobs run out. A job's result depends only on its own draws and keys, never on its slot.

    ``chunk`` runs at most ``iterations`` steps (one ``lax.while_loop``) and returns the carry,
    so the host can show progress between calls; ``carry["out"]`` holds, per job (J leading):

    * the measurements ``MEASUREMENTS`` (and ``metrics.DYNAMIC_KEYS`` when the env emits them) of the
      env's ``info`` at the episode's last step and its ``truncated``, ``scene_idx``,
      ``start_node``, ``start_heading``, ``target_final_node``;
    * ``sound`` i32[J] (0 when the env state has no sound), ``target_start_node`` i32[J];
    * ``agent_node``, ``heading``, ``target_node`` i32[J, L+1]: the state before each step and after
      the last (-1 past the end), and ``action`` i32[J, L] (-1 past the end), L = ``max_steps``.

    ``carry["finished"]`` counts finished jobs and ``carry["job"]`` i32[B] is each slot's job (-1:
    none left).
    """
    max_steps = int(env_params.max_steps)
    num_draws = avnav.NUM_DRAWS
    j_n, b = int(num_jobs), int(num_slots)
    if b > j_n:
        raise ValueError(f"{b} slots for {j_n} episodes: use at most as many slots as episodes")
    v_reset = jax.vmap(env.reset_from_draws, in_axes=(0, None))
    v_observe = jax.vmap(env.observe, in_axes=(0, None))
    v_step = jax.vmap(env.step_from_draws, in_axes=(0, 0, 0, None))
    hidden_size = policy.config.hidden_size
    info_like = jax.eval_shape(
        lambda d: v_step(d, v_reset(d, env_params), jnp.zeros((b,), jnp.int32), env_params)[4],
        jax.ShapeDtypeStruct((b, num_draws), jnp.float32))
    # DSPL/DSNA's measurements where the env has them (``with_dynamic_metrics``).
    keep = tuple(MEASUREMENTS) + tuple(k for k in DYNAMIC_KEYS if k in info_like) + _INFO_IDS

    def start(jobs, job):
        """The first state of jobs i32[B] (any index; masked slots are ignored by the caller)."""
        return v_reset(jobs["reset_draws"][jnp.clip(job, 0, j_n - 1)], env_params)

    def sound_of(state):
        snd = getattr(state, "sound", None)
        return jnp.zeros(state.agent_node.shape, jnp.int32) if snd is None else snd

    def record_start(out, job, valid, state):
        at = jnp.where(valid, job, j_n)  # index J is out of range: mode="drop" skips the write
        out = dict(out)
        out["agent_node"] = out["agent_node"].at[at, 0].set(state.agent_node, mode="drop")
        out["heading"] = out["heading"].at[at, 0].set(state.heading, mode="drop")
        out["target_node"] = out["target_node"].at[at, 0].set(state.target_node, mode="drop")
        out["target_start_node"] = out["target_start_node"].at[at].set(state.target_node, mode="drop")
        out["sound"] = out["sound"].at[at].set(sound_of(state), mode="drop")
        return out

    def init(params, jobs):
        del params
        job = jnp.arange(b, dtype=jnp.int32)
        state = start(jobs, job)
        out = {k: jnp.zeros((j_n,) + info_like[k].shape[1:], info_like[k].dtype) for k in keep}
        out.update({k: jnp.full((j_n, max_steps + 1), -1, jnp.int32) for k in ("agent_node", "heading", "target_node")})
        out["action"] = jnp.full((j_n, max_steps), -1, jnp.int32)
        out["target_start_node"] = jnp.zeros((j_n,), jnp.int32)
        out["sound"] = jnp.zeros((j_n,), jnp.int32)
        out = record_start(out, job, jnp.ones((b,), bool), state)
        return dict(job=job, t=jnp.zeros((b,), jnp.int32), state=state, obs=v_observe(state, env_params),
                    hidden=policy.initialize_carry(b, hidden_size), next_job=jnp.asarray(b, jnp.int32),
                    finished=jnp.zeros((), jnp.int32), out=out)

    def step(params, jobs, c):
        job, t, state, obs = c["job"], c["t"], c["state"], c["obs"]
        live = job >= 0
        safe = jnp.clip(job, 0, j_n - 1)
        obs1 = jax.tree_util.tree_map(lambda x: x[None], obs)
        hidden, logits, _ = policy.apply({"params": params}, c["hidden"], (obs1, (t == 0)[None]))
        logits = logits[0]
        if greedy:
            action = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        else:
            action = jax.vmap(lambda k, i, lg: jax.random.categorical(jax.random.fold_in(k, i), lg))(
                jobs["policy_keys"][safe], t, logits).astype(jnp.int32)
        draws = jax.vmap(lambda k, i: jax.random.uniform(jax.random.fold_in(k, i), (num_draws,)))(
            jobs["step_keys"][safe], t)
        _, state2, _, done, info = v_step(draws, state, action, env_params)
        ended = live & done
        at = jnp.where(live, job, j_n)
        at_end = jnp.where(ended, job, j_n)
        out = dict(c["out"])
        for k in keep:
            out[k] = out[k].at[at_end].set(info[k], mode="drop")
        # Where the agent stands after the action: the env resets a finished episode, so its next state
        # is the next episode's; ``info`` holds the position before that reset.
        out["agent_node"] = out["agent_node"].at[at, t + 1].set(
            jnp.where(done, info["agent_final_node"], state2.agent_node), mode="drop")
        out["heading"] = out["heading"].at[at, t + 1].set(
            jnp.where(done, info["agent_final_heading"], state2.heading), mode="drop")
        # The target after this step's tick, before any reset.
        out["target_node"] = out["target_node"].at[at, t + 1].set(info["target_final_node"], mode="drop")
        out["action"] = out["action"].at[at, t].set(action, mode="drop")
        # Finished slots take the next jobs, in slot order.
        rank = jnp.cumsum(ended.astype(jnp.int32)) - 1
        new_job = c["next_job"] + rank
        refill = ended & (new_job < j_n)
        fresh = start(jobs, new_job)
        out = record_start(out, new_job, refill, fresh)
        job = jnp.where(ended, jnp.where(refill, new_job, -1), job)
        state = _where(refill, fresh, _where(ended, state, state2))
        # One observation per step: the one of the step's own (unused) output is dead code under jit.
        return dict(job=job, t=jnp.where(ended, 0, t + 1), state=state, obs=v_observe(state, env_params),
                    hidden=hidden, next_job=jnp.minimum(c["next_job"] + ended.sum(), j_n),
                    finished=c["finished"] + ended.sum(), out=out)

    def chunk(params, jobs, carry):
        def cond(ic):
            i, c = ic
            return (i < iterations) & jnp.any(c["job"] >= 0)

        def body(ic):
            i, c = ic
            return i + 1, step(params, jobs, c)

        return jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), carry))[1]

    return Evaluator(jax.jit(init), jax.jit(chunk, donate_argnums=2), j_n, b)


@dataclasses.dataclass
class EvalResult:
    """Every episode of every trial: ``data[k]`` has leading axes [T, E] (trajectories [T,E,L+1])."""

    data: dict[str, np.ndarray]
    compile_s: float
    run_s: float
    slots: int = 0  # episodes played at once

    @property
    def trials(self) -> int:
        return int(self.data["success"].shape[0])

    @property
    def episodes(self) -> int:
        return int(self.data["success"].shape[1])

    @property
    def measurements(self) -> tuple[str, ...]:
        """The measurements recorded: ``MEASUREMENTS``, and ``DYNAMIC_KEYS`` when the env had them."""
        return tuple(MEASUREMENTS) + tuple(k for k in DYNAMIC_KEYS if k in self.data)

    def trial_metrics(self) -> list[dict[str, float]]:
        """``compute_metrics`` of each trial's E episodes (with DSPL and DSNA where measured)."""
        return [compute_metrics({m: self.data[m][i] for m in self.measurements}) for i in range(self.trials)]

    @property
    def env_steps(self) -> int:
        return int(self.data["num_actions"].sum())


# Every slot is computed at every iteration, whether or not it still holds an episode: once the jobs
# run out, the longest remaining episode (up to 500 steps) keeps all of them running. With cheap
# observations (placeholder audio, a table lookup) a wide batch still pays; with audio rendered at
# every step (TapBank, about 4 ms per observation on a 2-core CPU) the idle slots' renders dominate:
# 200 test episodes on 200 slots compute about 100k slot-steps for 20k real ones, on 16 slots about
# 28k (docs/evaluation.md).
WIDE_SLOTS, RENDERED_AUDIO_SLOTS = 250, 16


def default_slots(env_params) -> int:
    """How many episodes to play at once when not told: 16 with rendered audio, else 250."""
    from fsaavn_jax.audio.tap_bank import TapBank

    # A waypoint agent's params read as the env's too (agents.WaypointAgentParams).
    return RENDERED_AUDIO_SLOTS if isinstance(env_params.audio, TapBank) else WIDE_SLOTS


def run_episodes(env: AVNavEnv, env_params, policy, params, episode_set: EpisodeSet, greedy: bool = False,
                 batch_size: int | None = None, progress: bool = True) -> EvalResult:
    """Play every (trial, episode) of ``episode_set`` with ``params`` on ``batch_size`` slots
    (default: ``default_slots(env_params)``).

    The T*E episodes are jobs, trial-major; a progress bar counts finished episodes.
    """
    from tqdm import tqdm

    if episode_set.spec.get("num_draws") != avnav.NUM_DRAWS:
        raise ValueError(f"the episode set has {episode_set.spec.get('num_draws')} draws per step; this env "
                         f"uses {avnav.NUM_DRAWS}: make a new set")
    t_n, e_n = episode_set.trials, episode_set.episodes
    total = t_n * e_n
    jobs = {
        "reset_draws": jnp.asarray(np.broadcast_to(episode_set.reset_draws[None], (t_n, e_n, avnav.NUM_DRAWS))
                                   .reshape(total, -1)),
        "step_keys": jnp.asarray(episode_set.step_keys.reshape(total, 2)),
        "policy_keys": jnp.asarray(episode_set.policy_keys.reshape(total, 2)),
    }
    batch_size = default_slots(env_params) if batch_size is None else int(batch_size)
    ev = make_evaluator(env, env_params, policy, total, max(1, min(batch_size, total)), greedy)
    t0 = time.perf_counter()
    init = ev.init.lower(params, jobs).compile()
    carry = init(params, jobs)
    chunk = ev.chunk.lower(params, jobs, carry).compile()
    compile_s = time.perf_counter() - t0
    bar = tqdm(total=total, unit="ep", desc="evaluate", file=sys.stderr, disable=not progress, mininterval=1.0)
    t0 = time.perf_counter()
    done = 0
    while True:
        carry = chunk(params, jobs, carry)
        finished = int(carry["finished"])
        bar.update(finished - done)
        done = finished
        if done >= total:
            break
    bar.close()
    data = {k: np.asarray(v) for k, v in jax.device_get(carry["out"]).items()}
    run_s = time.perf_counter() - t0
    data = {k: v.reshape((t_n, e_n) + v.shape[1:]) for k, v in data.items()}
    return EvalResult(data, compile_s, run_s, ev.num_slots)


# -------------------------------------------------------------------------------------- run access
def _versions() -> dict:
    import flax

    return {"jax": jax.__version__, "flax": flax.__version__, "numpy": np.__version__,
            "backend": jax.default_backend()}


def with_dynamic_metrics(env):
    """``env`` measuring what DSPL and DSNA need (``EnvConfig.dynamic_metrics``), else as it is.

    Only the evaluation's env: the checkpoint restores the training env's state, whose structure
    this must not change. A waypoint agent's env (``agents.WaypointAgentEnv``) gets the option in
    its low-level env, whose last step's ``info`` it passes on, so the intercept is tested after
    every low-level action. Another kind of env is returned unchanged and its episodes get no
    DSPL/DSNA (their tables show a dash).
    """
    from fsaavn_jax.agents import WaypointAgentEnv

    if type(env) is AVNavEnv and not env.config.dynamic_metrics:
        return AVNavEnv(env.bank, dataclasses.replace(env.config, dynamic_metrics=True))
    if type(env) is WaypointAgentEnv and not env.env.config.dynamic_metrics:
        return WaypointAgentEnv(with_dynamic_metrics(env.env), env.waypoint_config)
    return env


def method_name(fusion: str, encoder: str) -> str:
    """The row name the paper's tables give a (fusion, encoder) pair: FSAAVN, SoundSpaces-EM, ViT-V, ..."""
    if encoder == "cnn":
        return _FUSION_METHOD.get(fusion, fusion)
    base = _ENCODER_LABEL.get(encoder, encoder)
    return base if fusion == "concat" else f"{base}-{_FUSION_LABEL.get(fusion, fusion)}"


def episode_records(result: EvalResult, scenes: Sequence[str], sounds: Sequence[str]) -> list[dict]:
    """One JSON-able dict per (trial, episode), trial-major: identifiers, measurements, per-episode terms.

    The measurements keep the names of ``metrics.REQUIRED_KEYS`` so that ``compute_metrics`` reads
    a list of records directly; ``splt`` etc. are the per-episode terms whose means are the metrics.
    """
    d = result.data
    out = []
    dynamic = [k for k in DYNAMIC_KEYS if k in d]
    for t in range(result.trials):
        terms = episode_metrics({m: d[m][t] for m in result.measurements})
        for e in range(result.episodes):
            s_idx, snd = int(d["scene_idx"][t, e]), int(d["sound"][t, e])
            rec = {
                "trial": t, "episode": e,
                "scene": scenes[s_idx] if s_idx < len(scenes) else f"slot{s_idx}", "scene_idx": s_idx,
                "sound": sounds[snd] if snd < len(sounds) else f"sound{snd}", "sound_idx": snd,
                "start_node": int(d["start_node"][t, e]), "start_heading": int(d["start_heading"][t, e]),
                "target_start_node": int(d["target_start_node"][t, e]),
                "target_final_node": int(d["target_final_node"][t, e]),
                "success": bool(d["success"][t, e]),
                "path_length": float(d["path_length"][t, e]),
                "shortest_path_length": float(d["shortest_path_length"][t, e]),
                "final_distance": float(d["final_distance"][t, e]),
                "num_actions": int(d["num_actions"][t, e]),
                "shortest_num_actions": int(d["shortest_num_actions"][t, e]),
                "episode_return": float(d["episode_return"][t, e]),
                "truncated": bool(d["truncated"][t, e]),
            }
            if dynamic:  # CMHM's intercept: metres and hops (metrics.py)
                rec["dynamic_shortest_path_length"] = float(d["dynamic_shortest_path_length"][t, e])
                rec["dynamic_shortest_num_actions"] = int(d["dynamic_shortest_num_actions"][t, e])
            rec.update({k: float(v[e]) for k, v in terms.items()})
            out.append(rec)
    return out


# ------------------------------------------------------------------------------------------ tables
def fmt(metric: str, mean: float, std: float | None = None) -> str:
    """``0.541±0.004`` with the appendix's decimals for ``metric``."""
    d = DECIMALS.get(metric, 3)
    return f"{mean:.{d}f}" if std is None else f"{mean:.{d}f}±{std:.{d}f}"


def _arrow(metric: str) -> str:
    return "↑" if HIGHER_IS_BETTER[metric] else "↓"


def table_metrics(rows: Sequence[dict]) -> tuple[str, ...]:
    """The paper's 8 metrics, then CMHM's DSPL and DSNA when any of ``rows`` (eval.json dicts) has them."""
    return METRIC_NAMES + tuple(m for m in CMHM_METRIC_NAMES if any(m in r["metrics"] for r in rows))


def _cell(r: dict, m: str, dash: str = "–") -> str:
    """``mean±std`` of ``m`` in the report ``r``, or ``dash`` for a report without it (older eval files
    have no DSPL/DSNA)."""
    if m not in r["metrics"]:
        return dash
    return fmt(m, r["metrics"][m]["mean"], r["metrics"][m]["std"])


def appendix_table_md(rows: Sequence[dict]) -> str:
    """Markdown table like the appendix's Tables 5/6: Method, Vision, Audio, the 8 metrics as mean±std,
    then DSPL and DSNA where measured (``table_metrics``; a dash for a report without them).

    ``rows``: eval.json dicts. The best mean of each column is bold when there are several rows.
    """
    names = table_metrics(rows)
    head = ["Method", "Vision", "Audio"] + [f"{m} ({_arrow(m)})" for m in names]
    best = _best(rows, names)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 3 + "---:|" * len(names)]
    for r in rows:
        cells = [r["model"]["method"], _VISION_LABEL.get(r["model"]["modality"], r["model"]["modality"]),
                 _AUDIO_LABEL.get(r["sound_split"], r["sound_split"])]
        for m in names:
            v = _cell(r, m)
            cells.append(f"**{v}**" if len(rows) > 1 and best.get(m) == id(r) else v)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def appendix_table_tex(rows: Sequence[dict], caption: str) -> str:
    """The same table as LaTeX (``lll|cccccccc``, as the appendix, and ``|cc`` for DSPL and DSNA where
    measured; ``\\pm`` for ±)."""
    names = table_metrics(rows)
    best = _best(rows, names)
    head = " & ".join(["Method", "Vision", "Audio"] + [_tex_metric(m) for m in names])
    body = []
    for r in rows:
        cells = [_tex(r["model"]["method"]), _VISION_LABEL.get(r["model"]["modality"], r["model"]["modality"]),
                 _AUDIO_LABEL.get(r["sound_split"], r["sound_split"])]
        for m in names:
            v = _cell(r, m, "--").replace("±", "$\\pm$")
            cells.append(f"\\textbf{{{v}}}" if len(rows) > 1 and best.get(m) == id(r) else v)
        body.append(" & ".join(cells) + " \\\\")
    extra = len(names) - len(METRIC_NAMES)
    spec = "lll|" + "c" * len(METRIC_NAMES) + ("|" + "c" * extra if extra else "")
    return "\n".join([
        "\\begin{table*}[ht!]", "\\centering", f"\\caption{{{_tex(caption)}}}",
        "\\resizebox{1.0\\linewidth}{!}{", f"\\begin{{tabular}}{{{spec}}}", "\\hline", head + " \\\\", "\\hline",
        *body, "\\hline", "\\end{tabular}", "}", "\\end{table*}", ""])


def _tex_metric(m: str) -> str:
    """``SPLT ($\\uparrow$)``, with R_mean as the appendix writes it."""
    arrow = "\\uparrow" if HIGHER_IS_BETTER[m] else "\\downarrow"
    name = "$R_{mean}$" if m == "R_mean" else m
    return f"{name} (${arrow}$)"


def _tex(s: str) -> str:
    return s.replace("_", "\\_").replace("%", "\\%").replace("&", "\\&").replace("#", "\\#")


def _best(rows: Sequence[dict], metrics: Sequence[str]) -> dict:
    """metric -> id() of the row with the best mean (ties: the first); rows lacking it are skipped."""
    out = {}
    for m in metrics:
        cands = [(r["metrics"][m]["mean"], i, r) for i, r in enumerate(rows) if m in r.get("metrics", {})]
        if cands:
            sign = -1.0 if HIGHER_IS_BETTER[m] else 1.0
            out[m] = id(min(cands, key=lambda c: (sign * c[0], c[1]))[2])
    return out


# ---------------------------------------------------------------------------------------- evaluate
def eval_dir_name(split: str, update: int, greedy: bool) -> str:
    return f"{split}-u{int(update)}-{'greedy' if greedy else 'sample'}"


def evaluate_run(run_dir: str, split: str = "test", episodes: int = DEFAULT_EPISODES, trials: int = DEFAULT_TRIALS,
                 update: int | None = None, greedy: bool = False, seed: int = 0, seed_index: int = 0,
                 batch_size: int | None = None, render: int = 0, out_dir: str | None = None, progress: bool = True,
                 command: str | None = None, audio: str | None = None) -> dict:
    """Evaluate a run and write every output (see the module docstring); returns eval.json's dict.

    ``audio`` ("render" or "table") overrides the run's ``--audio`` for procedural scenes: a run
    trained on precomputed tables can be evaluated on the exact per-step render (the table's
    values up to its quantisation, docs/audio.md), without building the test scenes' tables."""
    from fsaavn_jax.agents import METHOD_NAMES
    from fsaavn_jax.runs import build_env, load_run

    if split not in SCENE_SPLITS:
        raise ValueError(f"--split must be one of {SCENE_SPLITS}, got {split!r}")
    loaded = load_run(run_dir, update)
    config = loaded.config
    if audio is not None:
        if audio not in ("render", "table"):
            raise ValueError(f"--audio must be render or table, got {audio!r}")
        config = dataclasses.replace(config, audio=audio)
    if not 0 <= seed_index < config.num_seeds:
        raise ValueError(f"{run_dir} trained {config.num_seeds} seed(s); --seed-index {seed_index} is out of range")
    env, env_params, where, scene_objects = build_env(config, split, with_scenes=True)
    env = with_dynamic_metrics(env)
    if render and not isinstance(env, AVNavEnv):  # a waypoint agent (agents.py): macro steps, not drawn yet
        raise ValueError(f"--render draws step-level episodes; the {config.agent} agent's waypoint episodes are "
                         "not rendered (evaluate without --render)")
    # Every source names its sounds; the placeholder's one is "placeholder".
    sounds = list(env_params.audio.sound_names)
    scenes = [s.name for s in scene_objects]
    sound_split = getattr(config, "split", "telephone")
    table = env_params.episodes
    eset = make_episode_set(config.env, split, sound_split, episodes, trials, seed,
                            dataset_episodes=None if table is None else table.num_episodes)
    out_dir = out_dir or os.path.join(run_dir, "eval", eval_dir_name(split, loaded.update, greedy))
    os.makedirs(out_dir, exist_ok=True)
    set_path = os.path.join(out_dir, "episode_set.npz")
    if os.path.exists(set_path):
        old = EpisodeSet.load(set_path)
        if old.spec == eset.spec and old.fingerprint() != eset.fingerprint():
            raise ValueError(f"{set_path} holds the set {old.spec} with fingerprint {old.fingerprint()[:12]}, but "
                             f"the same spec now gives {eset.fingerprint()[:12]}: the set's definition changed")
    eset.save(set_path)

    print(f"evaluating {run_dir} (update {loaded.update}, {loaded.policy.config.name}) on {where}: "
          f"{eset.episodes}{' dataset' if table is not None else ''} episodes x {trials} trials"
          f"{f' (the first {eset.episodes} of the split, in order)' if table is not None else ''}, "
          f"{'greedy' if greedy else 'sampled'} actions", file=sys.stderr)
    result = run_episodes(env, env_params, loaded.policy, loaded.params(seed_index), eset, greedy=greedy,
                          batch_size=batch_size, progress=progress)
    per_trial = result.trial_metrics()
    summary = summarize_trials(per_trial)
    method = METHOD_NAMES.get(config.agent) or method_name(config.fusion, config.encoder)  # AV-WaN, CMHM: their own
    model = dict(method=method, fusion=config.fusion, encoder=config.encoder,
                 modality=config.modality, hidden_size=config.hidden_size, policy=loaded.policy.config.name)
    report = {
        "run": os.path.abspath(run_dir), "run_name": os.path.basename(os.path.normpath(run_dir)),
        "checkpoint_update": loaded.update, "train_seed": loaded.seeds[seed_index], "seed_index": seed_index,
        "model": model, "env": config.env, "preset": config.preset, "scene_split": split, "sound_split": sound_split,
        "scenes": scenes, "sounds": sounds, "where": where, "audio": getattr(config, "audio", "render"),
        "max_steps": int(env_params.max_steps), "p_move": float(env_params.p_move),
        "policy_actions": "greedy" if greedy else "sample",
        "episode_set": {**eset.spec, "file": "episode_set.npz", "fingerprint": eset.fingerprint()},
        "metrics": {k: {"mean": m, "std": s} for k, (m, s) in summary.items()},
        "trials": per_trial,
        "std": "population standard deviation over the trials (ddof=0, metrics.summarize_trials)",
        "timing": {"compile_s": round(result.compile_s, 2), "run_s": round(result.run_s, 2),
                   "env_steps": result.env_steps, "env_steps_per_s": round(result.env_steps / max(result.run_s, 1e-9), 1),
                   "batch_size": result.slots},
        "command": command, "created": datetime.datetime.now().isoformat(timespec="seconds"), "versions": _versions(),
    }
    write_outputs(out_dir, report, result, scenes, sounds)
    if render:
        render_episodes(out_dir, report, result, env, env_params, scene_objects, render)
    print(appendix_table_md([report]))
    print(f"wrote {out_dir}/eval.json, eval.md, eval.tex, episodes.jsonl, episode_set.npz, trajectories.npz"
          + (f", render/ ({render} episodes)" if render else ""), file=sys.stderr)
    return report


def write_outputs(out_dir: str, report: dict, result: EvalResult, scenes, sounds) -> None:
    """eval.json, eval.md, eval.tex, episodes.jsonl and trajectories.npz in ``out_dir``."""
    with open(os.path.join(out_dir, "eval.json"), "w") as fh:
        json.dump(report, fh, indent=2)
    caption = (f"{_ENV_LABEL.get(report['env'], report['env'])} {report['scene_split']} split, "
               f"{report['episode_set']['episodes']} episodes, averaged over {report['episode_set']['trials']} "
               f"trials (mean ± std), {report['policy_actions']} actions, checkpoint of update "
               f"{report['checkpoint_update']} of {report['run_name']}")
    with open(os.path.join(out_dir, "eval.md"), "w") as fh:
        fh.write(f"# Evaluation of {report['run_name']}\n\n{caption}.\n\n")
        fh.write(appendix_table_md([report]) + "\n\n")
        fh.write(f"- scenes: {', '.join(report['scenes'])} ({report['where']})\n")
        fh.write(f"- sounds: {len(report['sounds'])} ({', '.join(report['sounds'][:8])}"
                 f"{', ...' if len(report['sounds']) > 8 else ''})\n")
        fh.write(f"- model: {report['model']['policy']}; step limit {report['max_steps']}, p_move {report['p_move']}\n")
        fh.write(f"- episode set: `{report['episode_set']['fingerprint'][:16]}` (seed {report['episode_set']['seed']})\n")
        fh.write(f"- {report['timing']['env_steps']} env steps in {report['timing']['run_s']} s "
                 f"(+{report['timing']['compile_s']} s compile) on {report['versions']['backend']}\n")
        if report.get("command"):
            fh.write(f"- command: `{report['command']}`\n")
        fh.write("\nPer-episode records: `episodes.jsonl`; NDTGT follows the appendix formula (see "
                 "`fsaavn_jax/metrics.py` on why the paper's NDTGT column cannot be compared); DSPL and DSNA "
                 "are CMHM's dynamic metrics, as its released code computes them (`fsaavn_jax/metrics.py`).\n")
    with open(os.path.join(out_dir, "eval.tex"), "w") as fh:
        fh.write(appendix_table_tex([report], caption))
    with open(os.path.join(out_dir, "episodes.jsonl"), "w") as fh:
        for rec in episode_records(result, scenes, sounds):
            fh.write(json.dumps(rec) + "\n")
    d = result.data
    np.savez_compressed(os.path.join(out_dir, "trajectories.npz"),
                        **{k: d[k].astype(np.int16) for k in ("agent_node", "heading", "target_node", "action")})


def read_records(path: str) -> list[dict]:
    """The records of an ``episodes.jsonl``."""
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]


# -------------------------------------------------------------------------------------------- render
def render_episodes(out_dir: str, report: dict, result: EvalResult, env: AVNavEnv, env_params, scenes,
                    n: int) -> list[str]:
    """Trajectory PNG and GIF of the first ``n`` episodes of trial 0 under ``out_dir/render``."""
    from fsaavn_jax.analysis import plots

    bank = env_params.bank
    render_dir = os.path.join(out_dir, "render")
    os.makedirs(render_dir, exist_ok=True)
    d = result.data
    sounds = report["sounds"]
    v_observe = jax.jit(jax.vmap(env.observe, in_axes=(0, None)))
    v_reset = jax.jit(jax.vmap(env.reset_from_draws, in_axes=(0, None)))
    eset = EpisodeSet.load(os.path.join(out_dir, "episode_set.npz"))
    paths = []
    for e in range(min(n, result.episodes)):
        t = 0
        length = int(d["num_actions"][t, e])
        s = int(d["scene_idx"][t, e])
        scene = scenes[s]
        agent = d["agent_node"][t, e, : length + 1]
        heading = d["heading"][t, e, : length + 1]
        target = d["target_node"][t, e, : length + 1]
        actions = d["action"][t, e, :length]
        terms = episode_metrics({m: d[m][t, e : e + 1] for m in MEASUREMENTS})
        sound = sounds[int(d["sound"][t, e])] if int(d["sound"][t, e]) < len(sounds) else "?"
        outcome = "success" if bool(d["success"][t, e]) else ("truncated" if bool(d["truncated"][t, e]) else "stopped off target")
        title = (f"{report['model']['method']} ({report['model']['modality']}), {scene.name}, {sound}: "
                 f"SPLT {terms['splt'][0]:.3f}, {outcome} after {length} actions")
        stem = os.path.join(render_dir, f"trial{t}_ep{e:04d}")
        plots.save_trajectory_png(stem + ".png", scene.top_down_map, scene.map_extent, scene.positions[agent],
                                  scene.positions[target], title, grid_size=scene.grid_size)
        # Observations of every step, from the episode's own start state with the recorded nodes.
        state0 = v_reset(jnp.asarray(eset.reset_draws[e : e + 1]), env_params)
        states = jax.tree_util.tree_map(lambda x, k=length + 1: jnp.repeat(x, k, axis=0), state0)
        states = states.replace(agent_node=jnp.asarray(agent, jnp.int32), heading=jnp.asarray(heading, jnp.int32),
                                target_node=jnp.asarray(target, jnp.int32))
        spec = np.asarray(v_observe(states, env_params)["spectrogram"])
        rgb = np.asarray(bank.rgb[s][agent, heading])
        depth = np.asarray(bank.depth[s][agent, heading])[..., 0]
        frames = plots.episode_frames(scene.top_down_map, scene.map_extent, scene.positions[agent], heading,
                                      scene.positions[target], rgb, depth, spec, actions, title,
                                      grid_size=scene.grid_size)
        plots.write_gif(stem + ".gif", frames, fps=4)
        paths += [stem + ".png", stem + ".gif"]
    return paths


# ------------------------------------------------------------------------------------------- compare
def find_eval(path: str, split: str = "test") -> str:
    """The eval.json behind ``path``: the file itself, an eval directory, or a run directory (its newest
    evaluation on ``split``). Raises FileNotFoundError naming what was searched."""
    if os.path.isfile(path):
        return path
    if os.path.isfile(os.path.join(path, "eval.json")):
        return os.path.join(path, "eval.json")
    pattern = os.path.join(path, "eval", f"{split}-u*", "eval.json")
    found = sorted(glob.glob(pattern), key=os.path.getmtime)
    if not found:
        raise FileNotFoundError(f"no evaluation under {pattern}; run python -m fsaavn_jax.evaluate --run {path} "
                                f"--split {split} first")
    return found[-1]


_COLUMN_ORDER = [(e, s) for e in ("replica", "mp3d") for s in ("telephone", "heard", "unheard")]


def compare_table(reports: Sequence[dict], metrics: Sequence[str] = TABLE1_METRICS, latex: bool = False) -> str:
    """One table like the paper's Table 1: rows are models, columns (dataset, sound split) x metrics,
    the best mean of each column in bold; a caption line gives the largest std, as Table 1's does."""
    cols = sorted({(r["env"], r["sound_split"]) for r in reports},
                  key=lambda c: _COLUMN_ORDER.index(c) if c in _COLUMN_ORDER else 99)
    row_keys: list[tuple] = []
    cell: dict[tuple, dict] = {}
    for r in reports:
        key = (r["model"]["method"], _FUSION_LABEL.get(r["model"]["fusion"], r["model"]["fusion"]),
               _VISION_LABEL.get(r["model"]["modality"], r["model"]["modality"]))
        if (key, r["env"], r["sound_split"]) in cell:  # the same model twice in a column: keep both, by run name
            key = key[:2] + (f"{key[2]} ({r['run_name']})",)
        if key not in row_keys:
            row_keys.append(key)
        cell[(key, r["env"], r["sound_split"])] = r
    best = {}
    for c in cols:
        col_reports = [cell[(k,) + c] for k in row_keys if (k,) + c in cell]
        best[c] = _best(col_reports, metrics)
    warnings = []
    for c in cols:
        sets = {(cell[(k,) + c]["episode_set"]["fingerprint"], tuple(cell[(k,) + c]["scenes"]),
                 cell[(k,) + c]["max_steps"]) for k in row_keys if (k,) + c in cell}
        if len(sets) > 1:
            warnings.append(f"warning: the {_ENV_LABEL.get(c[0], c[0])} {_AUDIO_LABEL.get(c[1], c[1])} runs were "
                            f"evaluated on different episode sets, scenes or step limits: not comparable")
    max_std = max((r["metrics"][m]["std"] for r in reports for m in metrics if m in r["metrics"]), default=0.0)
    splits = sorted({r["scene_split"] for r in reports})
    caption = (f"Overall performance comparison (STDEV <= {max_std:.3f}) on the {'/'.join(splits)} split, "
               f"mean over trials")

    def value(k, c, m):
        r = cell.get((k,) + c)
        if r is None or m not in r["metrics"]:  # no run there, or an older eval file without DSPL/DSNA
            return "–" if not latex else "--"
        v = fmt(m, r["metrics"][m]["mean"])
        if len([1 for kk in row_keys if (kk,) + c in cell]) > 1 and best[c].get(m) == id(r):
            return f"\\textbf{{{v}}}" if latex else f"**{v}**"
        return v

    if latex:
        spec = "l|l|l|" + "|".join("c" * len(metrics) for _ in cols)
        groups = " & ".join(f"\\multicolumn{{{len(metrics)}}}{{c|}}{{{_ENV_LABEL.get(e, e)} {_AUDIO_LABEL.get(s, s)}}}"
                            for e, s in cols)
        sub = " & ".join(_tex_metric(m) for _ in cols for m in metrics)
        lines = ["\\begin{table*}[t!]", "\\centering", f"\\caption{{{caption}}}", "\\resizebox{1\\linewidth}{!}{",
                 f"\\begin{{tabular}}{{{spec}}}", "\\hline", f"Model & Fusion & Vision & {groups} \\\\",
                 f" & & & {sub} \\\\", "\\hline"]
        for k in row_keys:
            lines.append(" & ".join([_tex(x) for x in k] + [value(k, c, m) for c in cols for m in metrics]) + " \\\\")
        lines += ["\\hline", "\\end{tabular}", "}", "\\end{table*}"]
        return "\n".join(warnings + lines)
    head = ["Model", "Fusion", "Vision"] + [f"{_ENV_LABEL.get(e, e)} {_AUDIO_LABEL.get(s, s)} {m} ({_arrow(m)})"
                                            for e, s in cols for m in metrics]
    lines = [caption + ".", "", "| " + " | ".join(head) + " |", "|---|---|---|" + "---:|" * (len(cols) * len(metrics))]
    for k in row_keys:
        lines.append("| " + " | ".join(list(k) + [value(k, c, m) for c in cols for m in metrics]) + " |")
    return "\n".join(warnings + lines)


# ------------------------------------------------------------------------------------------------ CLI
def parse_args(argv=None):
    """The command line. Errors (an unknown flag, a value that does not parse or is out of range)
    are one line naming the flag, exit status 2 (``cli_errors``)."""
    from fsaavn_jax.cli_errors import ErrorParser

    ap = ErrorParser(prog="python -m fsaavn_jax.evaluate", description=__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    what = ap.add_mutually_exclusive_group(required=True)
    what.add_argument("--run", help="run directory to evaluate (holds config.json and checkpoints/)")
    what.add_argument("--compare", nargs="+", metavar="RUN", help="print one table of these runs' (newest) "
                      "evaluations on --split, or of these eval directories / eval.json files")
    ap.add_argument("--split", default="test", choices=SCENE_SPLITS, help="scene split; the sounds follow (default: test)")
    ap.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="episodes per trial (default: 1000)")
    ap.add_argument("--trials", type=int, default=DEFAULT_TRIALS, help="trials over the same episodes (default: 5)")
    ap.add_argument("--update", type=int, default=None, help="checkpoint to evaluate (default: the newest)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--greedy", dest="greedy", action="store_true", help="take the most likely action")
    mode.add_argument("--sample", dest="greedy", action="store_false",
                      help="sample actions from the policy, as SoundSpaces' evaluator (default)")
    ap.set_defaults(greedy=False)
    ap.add_argument("--seed", type=int, default=0, help="seed of the episode set (default: 0; keep it to compare)")
    ap.add_argument("--seed-index", type=int, default=0, help="which of a --num-seeds run's seeds to evaluate")
    ap.add_argument("--batch-size", type=int, default=None, help="episodes played at once (one compiled shape; "
                    f"default: {RENDERED_AUDIO_SLOTS} with rendered audio, {WIDE_SLOTS} otherwise)")
    ap.add_argument("--render", type=int, default=0, metavar="N", help="trajectory plots and GIFs of N episodes")
    ap.add_argument("--out", default=None, help="output directory (default: RUN/eval/<split>-u<update>-<mode>)")
    ap.add_argument("--audio", default=None, choices=("render", "table"), help="audio source of procedural scenes "
                    "(default: the run's --audio); render evaluates a table-trained run on the exact render")
    ap.add_argument("--metrics", default="table1", choices=("table1", "all"),
                    help="--compare: SPLT, SSPLT, SRT as Table 1 (default), or all eight and CMHM's DSPL, DSNA")
    ap.add_argument("--latex", action="store_true", help="--compare: print LaTeX instead of Markdown")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--debug", action="store_true", help="let errors through with their Python traceback")
    args = ap.parse_args(argv)
    for name, low in (("episodes", 1), ("trials", 1), ("batch_size", 1), ("render", 0), ("seed", 0),
                      ("seed_index", 0), ("update", 0)):
        value = getattr(args, name)
        if value is not None and value < low:
            what = "a positive integer" if low else "0 or more"
            ap.error(f"argument --{name.replace('_', '-')}: must be {what}, got {value}")
    if args.render > args.episodes:
        ap.error(f"argument --render: at most --episodes ({args.episodes}) episodes, got {args.render}")
    if args.run is not None and not os.path.isdir(args.run):
        ap.error(f"argument --run: {args.run} is not a directory")
    return args


def main(argv=None):
    """Errors are one line (``cli_errors.run_cli``) unless ``--debug``."""
    from fsaavn_jax.cli_errors import run_cli

    run_cli(_main, argv)


def _main(argv):
    args = parse_args(argv)
    if args.compare:
        reports = []
        for p in args.compare:
            from fsaavn_jax.run_files import read_json

            reports.append(read_json(find_eval(p, args.split), "evaluation report"))
        metrics = TABLE1_METRICS if args.metrics == "table1" else table_metrics(reports)
        print(compare_table(reports, metrics, latex=args.latex))
        return
    command = "python -m fsaavn_jax.evaluate " + " ".join(sys.argv[1:] if argv is None else argv)
    evaluate_run(args.run, split=args.split, episodes=args.episodes, trials=args.trials, update=args.update,
                 greedy=args.greedy, seed=args.seed, seed_index=args.seed_index, batch_size=args.batch_size,
                 render=args.render, out_dir=args.out, progress=not args.no_progress, command=command,
                 audio=args.audio)


if __name__ == "__main__":
    main()
