"""The episode loop: whole episodes of a fixed episode set played on vmapped slots, inside one
jitted ``lax.while_loop`` per chunk of steps (the package docstring, "Episodes", says why).

``make_evaluator`` builds the jitted ``init``/``chunk`` from the steps below (``_start``,
``_act``, ``_record_step``, ``_refill``); ``run_episodes`` compiles them and plays an
``EpisodeSet`` to its end; ``EvalResult`` holds every (trial, episode)'s record.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsaavn_jax.envs import MEASUREMENTS, AVNavEnv
from fsaavn_jax.envs import avnav
from fsaavn_jax.evaluate.episode_set import EpisodeSet, step_draws
from fsaavn_jax.metrics import DYNAMIC_KEYS, compute_metrics

# The identifiers the env puts in ``info`` next to the measurements, and what the records keep.
_INFO_IDS = ("truncated", "scene_idx", "start_node", "start_heading", "target_final_node")


def _where(mask: jnp.ndarray, a, b):
    """Per-slot select on pytrees with a leading batch axis: mask bool[B], leaves [B, ...]."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)


class Evaluator(NamedTuple):
    """Plays J episodes ("jobs") on B slots; see ``make_evaluator``."""

    init: Callable  # (params, jobs) -> carry
    chunk: Callable  # (params, jobs, carry) -> carry, at most ``iterations`` steps of every slot
    num_jobs: int
    num_slots: int



class _Loop(NamedTuple):
    """What every step of the loop reads, fixed when the evaluator is made (closed over, so the
    env's params are constants of the compiled program, not arguments)."""

    reset: Callable  # vmapped ``env.reset_from_draws``: (f32[B,D], env_params) -> state[B]
    observe: Callable  # vmapped ``env.observe``: (state[B], env_params) -> obs[B]
    step: Callable  # vmapped ``env.step_from_draws``: (f32[B,D], state[B], i32[B], env_params) -> 5-tuple
    env_params: object
    policy: object
    greedy: bool
    num_jobs: int  # J
    num_slots: int  # B
    max_steps: int  # L
    info_like: dict  # the env's ``info`` of one step of B slots, as ShapeDtypeStructs
    keep: tuple  # the ``info`` keys recorded at each episode's last step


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
    j_n, b = int(num_jobs), int(num_slots)
    if b > j_n:
        raise ValueError(f"{b} slots for {j_n} episodes: use at most as many slots as episodes")
    loop = _make_loop(env, env_params, policy, greedy, j_n, b)

    def init(params, jobs):
        del params
        return _init_carry(loop, jobs)

    def chunk(params, jobs, carry):
        return _run_chunk(loop, params, jobs, carry, iterations)

    return Evaluator(jax.jit(init), jax.jit(chunk, donate_argnums=2), j_n, b)


def _make_loop(env: AVNavEnv, env_params, policy, greedy: bool, j_n: int, b: int) -> _Loop:
    """The vmapped env functions and what the records keep, for J jobs on B slots."""
    v_reset = jax.vmap(env.reset_from_draws, in_axes=(0, None))
    v_step = jax.vmap(env.step_from_draws, in_axes=(0, 0, 0, None))
    # The shape of one step's ``info``, without running it: which keys this env emits.
    info_like = jax.eval_shape(
        lambda d: v_step(d, v_reset(d, env_params), jnp.zeros((b,), jnp.int32), env_params)[4],
        jax.ShapeDtypeStruct((b, avnav.NUM_DRAWS), jnp.float32))
    # DSPL/DSNA's measurements where the env has them (``with_dynamic_metrics``).
    keep = tuple(MEASUREMENTS) + tuple(k for k in DYNAMIC_KEYS if k in info_like) + _INFO_IDS
    return _Loop(reset=v_reset, observe=jax.vmap(env.observe, in_axes=(0, None)), step=v_step,
                 env_params=env_params, policy=policy, greedy=greedy, num_jobs=j_n, num_slots=b,
                 max_steps=int(env_params.max_steps), info_like=info_like, keep=keep)


def _start(loop: _Loop, jobs: dict, job: jnp.ndarray):
    """The first state of jobs i32[B] (any index; masked slots are ignored by the caller)."""
    return loop.reset(jobs["reset_draws"][jnp.clip(job, 0, loop.num_jobs - 1)], loop.env_params)


def _sound_of(state) -> jnp.ndarray:
    """i32[B] the sound of each slot's episode; 0 when the env state has none (placeholder audio)."""
    snd = getattr(state, "sound", None)
    return jnp.zeros(state.agent_node.shape, jnp.int32) if snd is None else snd


def _record_start(out: dict, job: jnp.ndarray, valid: jnp.ndarray, state, j_n: int) -> dict:
    """``out`` with the start state[B] of jobs i32[B] written where valid bool[B]."""
    at = jnp.where(valid, job, j_n)  # index J is out of range: mode="drop" skips the write
    out = dict(out)
    out["agent_node"] = out["agent_node"].at[at, 0].set(state.agent_node, mode="drop")
    out["heading"] = out["heading"].at[at, 0].set(state.heading, mode="drop")
    out["target_node"] = out["target_node"].at[at, 0].set(state.target_node, mode="drop")
    out["target_start_node"] = out["target_start_node"].at[at].set(state.target_node, mode="drop")
    out["sound"] = out["sound"].at[at].set(_sound_of(state), mode="drop")
    return out


def _empty_out(loop: _Loop) -> dict:
    """The records of J jobs before any is played: measurements zero, trajectories -1 (past the end)."""
    j_n, info_like = loop.num_jobs, loop.info_like
    out = {k: jnp.zeros((j_n,) + info_like[k].shape[1:], info_like[k].dtype) for k in loop.keep}
    out.update({k: jnp.full((j_n, loop.max_steps + 1), -1, jnp.int32) for k in ("agent_node", "heading", "target_node")})
    out["action"] = jnp.full((j_n, loop.max_steps), -1, jnp.int32)
    out["target_start_node"] = jnp.zeros((j_n,), jnp.int32)
    out["sound"] = jnp.zeros((j_n,), jnp.int32)
    return out


def _init_carry(loop: _Loop, jobs: dict) -> dict:
    """The loop's carry with slot i on job i (B <= J, so every slot starts with one)."""
    b = loop.num_slots
    job = jnp.arange(b, dtype=jnp.int32)
    state = _start(loop, jobs, job)
    out = _record_start(_empty_out(loop), job, jnp.ones((b,), bool), state, loop.num_jobs)
    return dict(job=job, t=jnp.zeros((b,), jnp.int32), state=state, obs=loop.observe(state, loop.env_params),
                hidden=loop.policy.initialize_carry(b, loop.policy.config.hidden_size),
                next_job=jnp.asarray(b, jnp.int32), finished=jnp.zeros((), jnp.int32), out=out)


def _act(loop: _Loop, params, jobs: dict, c: dict, safe: jnp.ndarray):
    """(hidden, action i32[B]) of the policy on the carry's observations; ``safe`` i32[B] is each
    slot's job clipped into range (a slot with no job left, -1, reads job 0's key: its action is
    never recorded)."""
    obs1 = jax.tree_util.tree_map(lambda x: x[None], c["obs"])  # a time axis of length 1
    hidden, logits, _ = loop.policy.apply({"params": params}, c["hidden"], (obs1, (c["t"] == 0)[None]))
    logits = logits[0]
    if loop.greedy:
        return hidden, jnp.argmax(logits, axis=-1).astype(jnp.int32)
    # Step i of a job samples with fold_in(its policy key, i): the action depends on the job, not the slot.
    action = jax.vmap(lambda k, i, lg: jax.random.categorical(jax.random.fold_in(k, i), lg))(
        jobs["policy_keys"][safe], c["t"], logits).astype(jnp.int32)
    return hidden, action


def _record_step(loop: _Loop, out: dict, job, live, ended, t, action, state2, done, info) -> dict:
    """``out`` with one step of B slots written: the measurements of the episodes that ``ended``
    bool[B], and every ``live`` slot's position after its action i32[B] at step t i32[B]."""
    j_n = loop.num_jobs
    at = jnp.where(live, job, j_n)
    at_end = jnp.where(ended, job, j_n)
    out = dict(out)
    for k in loop.keep:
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
    return out


def _refill(loop: _Loop, jobs: dict, c: dict, out: dict, ended, state2):
    """(job i32[B], state[B], out) after the slots whose episode ``ended`` bool[B] took the next
    jobs, in slot order (-1 once none is left); the others keep their job and step on to state2."""
    rank = jnp.cumsum(ended.astype(jnp.int32)) - 1
    new_job = c["next_job"] + rank
    refill = ended & (new_job < loop.num_jobs)
    fresh = _start(loop, jobs, new_job)
    out = _record_start(out, new_job, refill, fresh, loop.num_jobs)
    job = jnp.where(ended, jnp.where(refill, new_job, -1), c["job"])
    state = _where(refill, fresh, _where(ended, c["state"], state2))
    return job, state, out


def _step(loop: _Loop, params, jobs: dict, c: dict) -> dict:
    """One step of every slot: act, step the env with the job's draws, record, refill."""
    job, t = c["job"], c["t"]
    live = job >= 0
    safe = jnp.clip(job, 0, loop.num_jobs - 1)
    hidden, action = _act(loop, params, jobs, c, safe)
    # Step i of a job uses uniform(fold_in(its step key, i)): the same target motion in every slot.
    draws = jax.vmap(step_draws)(jobs["step_keys"][safe], t)
    _, state2, _, done, info = loop.step(draws, c["state"], action, loop.env_params)
    ended = live & done
    out = _record_step(loop, c["out"], job, live, ended, t, action, state2, done, info)
    job, state, out = _refill(loop, jobs, c, out, ended, state2)
    # One observation per step: the one of the step's own (unused) output is dead code under jit.
    return dict(job=job, t=jnp.where(ended, 0, t + 1), state=state, obs=loop.observe(state, loop.env_params),
                hidden=hidden, next_job=jnp.minimum(c["next_job"] + ended.sum(), loop.num_jobs),
                finished=c["finished"] + ended.sum(), out=out)


def _run_chunk(loop: _Loop, params, jobs: dict, carry: dict, iterations: int) -> dict:
    """At most ``iterations`` steps, fewer once no slot holds a job: one ``lax.while_loop``."""

    def cond(ic):
        i, c = ic
        return (i < iterations) & jnp.any(c["job"] >= 0)

    def body(ic):
        i, c = ic
        return i + 1, _step(loop, params, jobs, c)

    return jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), carry))[1]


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
# every step (TapBank) the idle slots' renders dominate, so fewer slots finish sooner (the figures:
# docs/benchmarks.md, "Evaluation"; docs/evaluation.md).
WIDE_SLOTS, RENDERED_AUDIO_SLOTS = 250, 16


def default_slots(env_params, backend: str | None = None) -> int:
    """How many episodes to play at once when not told: on the CPU 16 with rendered audio, else
    250; 250 on any other backend (default: jax's), whose batched render costs little per slot."""
    from fsaavn_jax.audio.tap_bank import TapBank

    if (backend or jax.default_backend()) != "cpu":
        return WIDE_SLOTS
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
