"""``--render N``: trajectory plots and GIFs of evaluated episodes (``analysis/plots.py``)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from fsaavn_jax.envs import MEASUREMENTS, AVNavEnv
from fsaavn_jax.evaluate.episode_set import EpisodeSet, step_draws
from fsaavn_jax.evaluate.evaluator import EvalResult
from fsaavn_jax.metrics import episode_metrics


def render_episodes(out_dir: str, report: dict, result: EvalResult, env: AVNavEnv, env_params, scenes,
                    n: int) -> list[str]:
    """Trajectory PNG and GIF of the first ``n`` episodes of trial 0 under ``out_dir/render``."""
    from fsaavn_jax.analysis import plots

    bank = env_params.bank
    render_dir = os.path.join(out_dir, "render")
    os.makedirs(render_dir, exist_ok=True)
    d = result.data
    sounds = report["sounds"]
    # The pictures are of the low-level env (a waypoint agent's wrapper holds it as ``env.env``).
    low_env, low_params = (env, env_params) if isinstance(env, AVNavEnv) else (env.env, env_params.env)
    v_observe = jax.jit(jax.vmap(low_env.observe, in_axes=(0, None)))
    v_reset = jax.jit(jax.vmap(low_env.reset_from_draws, in_axes=(0, None)))
    eset = EpisodeSet.load(os.path.join(out_dir, "episode_set.npz"))
    paths = []
    for e in range(min(n, result.episodes)):
        t = 0
        length = int(d["num_actions"][t, e])
        s = int(d["scene_idx"][t, e])
        scene = scenes[s]
        if isinstance(env, AVNavEnv):
            agent = d["agent_node"][t, e, : length + 1]
            heading = d["heading"][t, e, : length + 1]
            target = d["target_node"][t, e, : length + 1]
            actions = d["action"][t, e, :length]
        else:
            agent, heading, target, actions = low_level_path(env, env_params, eset, d, t, e)
        terms = episode_metrics({m: d[m][t, e : e + 1] for m in MEASUREMENTS})
        sound = sounds[int(d["sound"][t, e])] if int(d["sound"][t, e]) < len(sounds) else "?"
        outcome = "success" if bool(d["success"][t, e]) else ("truncated" if bool(d["truncated"][t, e]) else "stopped off target")
        title = (f"{report['model']['method']} ({report['model']['modality']}), {scene.name}, {sound}: "
                 f"SPLT {terms['splt'][0]:.3f}, {outcome} after {length} actions")
        stem = os.path.join(render_dir, f"trial{t}_ep{e:04d}")
        plots.save_trajectory_png(stem + ".png", scene.top_down_map, scene.map_extent, scene.positions[agent],
                                  scene.positions[target], title, grid_size=scene.grid_size)
        # Observations of every step, from the episode's own start state with the recorded nodes.
        state0 = v_reset(jnp.asarray(eset.reset_draws[e : e + 1]), low_params)
        states = jax.tree_util.tree_map(lambda x, k=length + 1: jnp.repeat(x, k, axis=0), state0)
        states = states.replace(agent_node=jnp.asarray(agent, jnp.int32), heading=jnp.asarray(heading, jnp.int32),
                                target_node=jnp.asarray(target, jnp.int32))
        spec = np.asarray(v_observe(states, low_params)["spectrogram"])
        rgb = np.asarray(bank.rgb[s][agent, heading])
        depth = np.asarray(bank.depth[s][agent, heading])[..., 0]
        frames = plots.episode_frames(scene.top_down_map, scene.map_extent, scene.positions[agent], heading,
                                      scene.positions[target], rgb, depth, spec, actions, title,
                                      grid_size=scene.grid_size)
        plots.write_gif(stem + ".gif", frames, fps=4)
        paths += [stem + ".png", stem + ".gif"]
    return paths


def low_level_path(env, env_params, eset: EpisodeSet, d: dict, t: int, e: int):
    """(agent i32[L+1], heading i32[L+1], target i32[L+1], actions i32[L]) of a waypoint agent's
    episode e of trial t, in low-level steps: its macro steps replayed from the episode's own start
    and draws (``step_draws``) with the recorded waypoints, each traced by ``trace_from_draws``.

    The trajectory the evaluator records holds one position per macro step; the replay must land
    on each of them, and its length on the episode's measured ``num_actions`` (else RuntimeError).
    """
    trace, step = jax.jit(env.trace_from_draws), jax.jit(env.step_from_draws)
    state = jax.jit(env.reset_from_draws)(jnp.asarray(eset.reset_draws[e]), env_params)
    key = jnp.asarray(eset.step_keys[t, e])
    macro = d["action"][t, e]
    agent, heading, target = [int(d["agent_node"][t, e, 0])], [int(d["heading"][t, e, 0])], [int(d["target_node"][t, e, 0])]
    actions = []
    for i in range(int((macro >= 0).sum())):
        draws = step_draws(key, i)
        rows = jax.device_get(trace(draws, state, jnp.int32(macro[i]), env_params))
        _, state, _, _, _ = step(draws, state, jnp.int32(macro[i]), env_params)
        taken = np.asarray(rows["taken"])
        agent += rows["agent_node"][taken].tolist()
        heading += rows["heading"][taken].tolist()
        target += rows["target_node"][taken].tolist()
        actions += rows["action"][taken].tolist()
        if (agent[-1], heading[-1], target[-1]) != tuple(int(d[k][t, e, i + 1]) for k in
                                                         ("agent_node", "heading", "target_node")):
            raise RuntimeError(f"episode {e}: the replay of macro step {i} left the recorded trajectory")
    if len(actions) != int(d["num_actions"][t, e]):
        raise RuntimeError(f"episode {e}: the replay took {len(actions)} low-level steps, the evaluation "
                           f"measured {int(d['num_actions'][t, e])}")
    return (np.asarray(agent, np.int32), np.asarray(heading, np.int32), np.asarray(target, np.int32),
            np.asarray(actions, np.int32))
