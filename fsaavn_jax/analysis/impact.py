"""Dynamic modality impact scores (paper section 5.4, Fig. 6) and the episode rollouts they need.

The paper's definition, in full (section 5.4, "On dynamic modality importance"; it has no numbered
equation, and no code was released):

    "To quantify visual (audio) impact, we replace the visual (audio) input with random noise; and
    then we compute the visual (audio) impact score as the absolute difference (normalized) of the
    logarithmic action probabilities from the semi-corrupted model and the intact one."

Our reading, for step t of an episode with observation o_t = (I_t, B_t) and GRU state h_{t-1}:

    log pi(. | o_t, h_{t-1})                     intact model, f32[4] over STOP, FORWARD, LEFT, RIGHT
    log pi(. | (noise, B_t), h_{t-1})           visual input replaced by noise
    log pi(. | (I_t, noise), h_{t-1})           audio input replaced by noise

    D_V(t) = E_noise sum_a | log pi(a | (noise, B_t), h_{t-1}) - log pi(a | o_t, h_{t-1}) |
    D_A(t) = E_noise sum_a | log pi(a | (I_t, noise), h_{t-1}) - log pi(a | o_t, h_{t-1}) |

    visual(t) = D_V(t) / (D_V(t) + D_A(t)),   audio(t) = D_A(t) / (D_V(t) + D_A(t))

* "absolute difference of the logarithmic action probabilities": the L1 distance between the two
  log-probability vectors, summed over the 4 actions (not only the action taken: the paper says
  probabilities, plural, and the bars of Fig. 6 exist at every step whatever the action).
* "(normalized)": the two raw scores of a step are divided by their sum, so a step's visual and
  audio scores are shares that add up to 1 and can be compared with each other and across steps
  (Fig. 6 draws them as two bars per step). A step where neither corruption changes anything
  (D_V = D_A = 0) gets 0 and 0. The raw D_V, D_A are returned too.
* The recurrent policy: the corruption is applied at step t only. The intact episode is rolled out
  once, its GRU states h_{t-1} are kept, and every step is re-evaluated from its intact h_{t-1}
  with only the current input corrupted. (Corrupting a whole prefix would mix the impact of the
  current input with that of everything the GRU remembers, and the corrupted agent would drift
  onto another trajectory; the paper's per-step bars measure the current input.) Because every
  step then depends only on (o_t, h_{t-1}), all steps and episodes are scored at once: ``jax.vmap``
  over steps, each call batched over the episodes and the noise draws.
* "random noise": uniform over the observation space, drawn fresh for each (step, episode, draw):
  depth U[0, 1) (the depth space is [0, 1]), RGB uniform integers 0..255 (u8), and the
  spectrogram, whose space is [0, inf), U[0, m) with m the largest value of that step's intact
  spectrogram (the input's own range). ``num_noise`` draws are averaged (the expectation above),
  and a seed fixes them.

Shapes: T steps, E episodes (parallel environments), H the GRU width, K noise draws.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsaavn_jax.models.policy import ACTIONS, ActorCritic

VISUAL_KEYS = ("depth", "rgb")
AUDIO_KEY = "spectrogram"


class Rollout(NamedTuple):
    """E environments run for T steps by the intact policy (time-major, [T,E] leading axes).

    obs: dict of the observations the policy saw, e.g. rgb u8[T,E,H,W,3], spectrogram f32[T,E,65,F,2].
    first: bool[T,E] obs[t] is the first observation of an episode (the GRU is zeroed before t).
    hidden: f32[T,E,H] the GRU carry fed into step t (h_{t-1}, before the reset that ``first`` asks).
    state: f32[T,E,H] the GRU output at step t (s_t, what the actor and critic read).
    logits: f32[T,E,4] the intact policy's action logits.
    action: i32[T,E] the action taken.
    done: bool[T,E] the episode ended with this action (the env then auto-resets).
    reward: f32[T,E].
    scene, node, heading, target: i32[T,E] where the agent was when it saw obs[t], and the source.
    """

    obs: dict
    first: jax.Array
    hidden: jax.Array
    state: jax.Array
    logits: jax.Array
    action: jax.Array
    done: jax.Array
    reward: jax.Array
    scene: jax.Array
    node: jax.Array
    heading: jax.Array
    target: jax.Array


class ImpactScores(NamedTuple):
    """Per-step impact scores, all f32[T,E].

    visual, audio: the normalised scores (shares of D_V + D_A, in [0, 1], summing to 1 where either
      is non-zero). visual_raw, audio_raw: D_V and D_A, the mean L1 distances between the corrupted
      and intact log action probabilities (nats, >= 0).
    """

    visual: jax.Array
    audio: jax.Array
    visual_raw: jax.Array
    audio_raw: jax.Array


def rollout(policy: ActorCritic, params: Any, env, env_params, key: jax.Array, num_envs: int,
            num_steps: int, greedy: bool = False) -> Rollout:
    """Run ``num_envs`` environments for ``num_steps`` steps with the policy; a ``lax.scan``.

    Each environment starts a fresh episode and auto-resets after each one, so a column holds
    whole episodes back to back (cut them with :func:`episodes`). ``greedy`` takes the most likely
    action instead of sampling. ``params`` is the network's parameter tree (``run.params(i)``).
    Jit it with ``jax.jit(rollout, static_argnames=("policy", "env", "num_envs", "num_steps",
    "greedy"))`` or call it inside a jitted function.
    """
    hidden_size = policy.config.hidden_size
    k_reset, k_run = jax.random.split(key)
    obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, num_envs), env_params)
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def step(carry, k):
        env_state, obs, first, hidden = carry
        k_act, k_env = jax.random.split(k)
        obs1 = jax.tree_util.tree_map(lambda x: x[None], obs)
        new_hidden, logits, _ = policy.apply({"params": params}, hidden, (obs1, first[None]))
        logits = logits[0]
        action = jnp.argmax(logits, -1) if greedy else jax.random.categorical(k_act, logits)
        action = action.astype(jnp.int32)
        next_obs, next_state, reward, done, _ = v_step(
            jax.random.split(k_env, num_envs), env_state, action, env_params
        )
        out = Rollout(obs=obs, first=first, hidden=hidden, state=new_hidden, logits=logits, action=action,
                      done=done, reward=reward, scene=env_state.scene_idx, node=env_state.agent_node,
                      heading=env_state.heading, target=env_state.target_node)
        return (next_state, next_obs, done, new_hidden), out

    carry = (env_state, obs, jnp.ones((num_envs,), bool), policy.initialize_carry(num_envs, hidden_size))
    _, traj = jax.lax.scan(step, carry, jax.random.split(k_run, num_steps))
    return traj


def episodes(first, done) -> list[tuple[int, int, int]]:
    """The complete episodes of a rollout: (env, start, stop) with steps start..stop-1.

    first, done: bool[T,E] (numpy or JAX). An episode is complete when it starts at a ``first``
    step and ends with a ``done`` step inside the rollout.
    """
    first, done = np.asarray(first), np.asarray(done)
    out = []
    for e in range(first.shape[1]):
        start = None
        for t in range(first.shape[0]):
            if first[t, e]:
                start = t
            if done[t, e] and start is not None:
                out.append((e, start, t + 1))
                start = None
    return out


def visual_noise(key: jax.Array, obs: dict) -> dict:
    """``obs`` [..., H, W, C] with every visual input replaced by uniform noise over its space.

    depth f32 U[0, 1), rgb u8 uniform on 0..255; other keys unchanged.
    """
    out = dict(obs)
    k_depth, k_rgb = jax.random.split(key)
    if "depth" in obs:
        out["depth"] = jax.random.uniform(k_depth, obs["depth"].shape, jnp.float32).astype(obs["depth"].dtype)
    if "rgb" in obs:
        out["rgb"] = jax.random.randint(k_rgb, obs["rgb"].shape, 0, 256, jnp.int32).astype(jnp.uint8)
    return out


def audio_noise(key: jax.Array, obs: dict) -> dict:
    """``obs`` with the spectrogram f32[..., 65, F, 2] replaced by U[0, m), m its own per-sample max."""
    spec = obs[AUDIO_KEY]
    top = jnp.max(spec, axis=(-3, -2, -1), keepdims=True)
    out = dict(obs)
    out[AUDIO_KEY] = jax.random.uniform(key, spec.shape, jnp.float32) * top
    return out


def _log_probs(policy: ActorCritic, params: Any, hidden, obs: dict, first) -> jax.Array:
    """One step from given GRU carries: hidden f32[E,H], obs [E,...], first bool[E] -> f32[E,4]."""
    obs1 = jax.tree_util.tree_map(lambda x: x[None], obs)
    _, logits, _ = policy.apply({"params": params}, hidden, (obs1, first[None]))
    return jax.nn.log_softmax(logits[0], axis=-1)


def step_impact(policy: ActorCritic, params: Any, hidden, obs: dict, first, key: jax.Array,
                num_noise: int = 1) -> tuple[jax.Array, jax.Array]:
    """Raw scores (D_V f32[E], D_A f32[E]) of one step for E episodes from their intact carries.

    hidden f32[E,H] is h_{t-1}, obs [E,...] is o_t, first bool[E]. D is the L1 distance between the
    corrupted and intact log action probabilities, averaged over ``num_noise`` draws.
    """
    has_visual = any(k in obs for k in VISUAL_KEYS)
    keys = jax.random.split(key, 2 * num_noise)
    # One batch of (1 + 2K) * E inputs, [intact; K visual-noised; K audio-noised], through one
    # policy call: the values of separate calls (up to float rounding), one network to compile.
    variants = ([obs] + [visual_noise(k, obs) for k in keys[:num_noise]]
                + [audio_noise(k, obs) for k in keys[num_noise:]])
    batch = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, 0), *variants)
    reps = 1 + 2 * num_noise
    logp = _log_probs(policy, params, jnp.tile(hidden, (reps, 1)), batch, jnp.tile(first, reps))
    logp = logp.reshape(reps, -1, logp.shape[-1])  # f32[1+2K, E, 4]
    dist = jnp.abs(logp[1:] - logp[:1]).sum(-1)  # f32[2K, E]
    d_v, d_a = dist[:num_noise].mean(0), dist[num_noise:].mean(0)
    if not has_visual:  # a blind policy has no visual input: corrupting it changes nothing
        d_v = jnp.zeros_like(d_a)
    return d_v, d_a


def normalise(visual_raw: jax.Array, audio_raw: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Each step's shares (D_V / (D_V + D_A), D_A / (D_V + D_A)); 0 and 0 where both are 0."""
    total = visual_raw + audio_raw
    safe = jnp.where(total > 0, total, 1.0)
    return jnp.where(total > 0, visual_raw / safe, 0.0), jnp.where(total > 0, audio_raw / safe, 0.0)


def impact_scores(policy: ActorCritic, params: Any, traj: Rollout, key: jax.Array,
                  num_noise: int = 1, batch_steps: int | None = None) -> ImpactScores:
    """Visual and audio impact scores of every step of a rollout (module docstring), f32[T,E] each.

    Every step t is re-evaluated from the rollout's intact carry ``traj.hidden[t]`` with only its
    own input corrupted; ``jax.vmap`` over the T steps, each call one batch of the E episodes'
    intact input and their ``num_noise`` visual and audio corruptions. ``batch_steps`` bounds the
    memory: that many steps are vmapped at a time (``lax.map``), the same scores up to float
    rounding with threefry keys (rbg keys draw other bits under another batch shape); a trained
    run's 8 x 500 steps in one batch would be 36,000 policy inputs at once. ``key``
    seeds the noise: the same key gives the same scores. Jit with ``static_argnames=("policy",
    "num_noise", "batch_steps")``.
    """
    num_steps = traj.first.shape[0]
    keys = jax.random.split(key, num_steps)

    def one(args):
        h, o, f, k = args
        return step_impact(policy, params, h, o, f, k, num_noise)

    xs = (traj.hidden, traj.obs, traj.first, keys)
    if batch_steps is None or batch_steps >= num_steps:
        d_v, d_a = jax.vmap(one)(xs)
    else:
        d_v, d_a = jax.lax.map(one, xs, batch_size=batch_steps)
    visual, audio = normalise(d_v, d_a)
    return ImpactScores(visual=visual, audio=audio, visual_raw=d_v, audio_raw=d_a)


def summarize(traj: Rollout, scores: ImpactScores) -> dict:
    """What a rollout's impact scores say, as plain floats (``experiments/impact_table.py``'s columns).

    Over the steps where either corruption changed the policy (D_V + D_A > 0):

    * ``audio_share``: the mean audio share; ``audio_dominant``: the fraction of steps whose audio
      share is above 1/2;
    * ``within_episode_sd``: the standard deviation of the audio share over the steps of one complete
      episode, averaged over the complete episodes of at least 2 steps: how much the weighting moves
      *during* an episode, which is what section 5.4 claims of FSA ("dynamically re-weight");
      ``between_episode_sd``: the standard deviation of those episodes' mean shares;
    * ``audio_raw_median``, ``visual_raw_median``: the median raw D_A, D_V (nats);
    * ``audio_share_by_action``: the mean audio share of the steps that took each action.

    Plus ``steps`` (all of them), ``scored_steps`` and ``episodes`` (complete ones).
    """
    visual_raw, audio_raw = np.asarray(scores.visual_raw), np.asarray(scores.audio_raw)
    audio, action = np.asarray(scores.audio), np.asarray(traj.action)
    scored = (visual_raw + audio_raw) > 0
    eps = episodes(traj.first, traj.done)
    per_episode = [audio[a:b, e][scored[a:b, e]] for e, a, b in eps]
    per_episode = [x for x in per_episode if x.size >= 2]

    def mean(x):
        return float(np.mean(x)) if np.size(x) else float("nan")

    return {
        "steps": int(audio.size), "scored_steps": int(scored.sum()), "episodes": len(eps),
        "audio_share": mean(audio[scored]), "audio_dominant": mean(audio[scored] > 0.5),
        "within_episode_sd": mean([x.std() for x in per_episode]),
        "between_episode_sd": float(np.std([x.mean() for x in per_episode])) if per_episode else float("nan"),
        "audio_raw_median": float(np.median(audio_raw[scored])) if scored.any() else float("nan"),
        "visual_raw_median": float(np.median(visual_raw[scored])) if scored.any() else float("nan"),
        "audio_share_by_action": {name: mean(audio[scored & (action == a)]) for a, name in enumerate(ACTIONS)},
    }


def analysis_config(config, split: str | None):
    """The TrainConfig to analyse a run under on scene split ``split`` (None: the run's own).

    Audio tables exist for the training scenes only (docs/audio.md, "Precomputed tables"), so a run
    trained on them is analysed with the render whenever a split is named (on "train" too: its
    7.2 GB of tables are then not loaded), which serves the same spectrograms up to the tables'
    quantisation; every other field is the run's.
    """
    if split is None or config.audio != "table":
        return config
    return dataclasses.replace(config, audio="render")


def analysis_run(run_dir: str, split: str | None = None, update: int | None = None):
    """``runs.load_run(run_dir, update)`` for an analysis on scene split ``split`` (None: the run's own
    training env). On a named split the run is restored without its own audio (``audio=
    "placeholder"``): :func:`analysis_env` builds that split's env, so the run's training audio
    (7.2 GB of tables for the cpu protocol's table rows) is neither read nor built. Raises what
    ``load_run`` raises."""
    from fsaavn_jax.runs import load_run

    return load_run(run_dir, update, audio=None if split is None else "placeholder")


def analysis_env(run, split: str | None = None):
    """(env, env_params) to analyse a ``runs.LoadedRun`` on: its own training env (``split`` None),
    or its config's env on another scene split ("val", "test": scenes the run never trained on),
    with the run's sound split and the sounds of that subset (``runs.build_env``)."""
    if split is None:
        return run.env, run.env_params
    from fsaavn_jax.runs import build_env

    env, env_params, _ = build_env(analysis_config(run.config, split), split)
    return env, env_params


# --------------------------------------------------------------------------- the notebooks' run
@dataclasses.dataclass(frozen=True)
class DefaultRun:
    """The small run the analysis notebooks create when they are given none (tiny preset, RGB)."""

    name: str = "analysis-tiny-rgb"
    modality: str = "rgb"
    num_envs: int = 16
    num_steps: int = 32
    num_updates: int = 6
    seed: int = 0


def ensure_run(out: str, spec: DefaultRun = DefaultRun()) -> str:
    """``out/spec.name``: trained with the tiny preset unless it already holds a checkpoint.

    The notebooks call this when no run directory is given, so they work on a fresh machine; about
    a minute on a 2-core CPU with the defaults (most of it compiling the training program).
    """
    from fsaavn_jax.runs import TrainConfig
    from fsaavn_jax.train import run

    run_dir = os.path.join(out, spec.name)
    if os.path.isdir(os.path.join(run_dir, "checkpoints")):
        return run_dir
    config = TrainConfig(preset="tiny", modality=spec.modality, num_envs=spec.num_envs,
                         num_steps=spec.num_steps, num_updates=spec.num_updates,
                         updates_per_chunk=spec.num_updates, checkpoint_every=spec.num_updates,
                         seed=spec.seed, out=out, name=spec.name)
    return run(config)
