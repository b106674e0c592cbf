"""``--render N``: trajectory plots and GIFs of evaluated episodes (``analysis/plots.py``)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from fsaavn_jax.envs import MEASUREMENTS, AVNavEnv
from fsaavn_jax.evaluate.episode_set import EpisodeSet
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
