"""A plain numpy/Python twin of ``AVNavEnv``, written for clarity, used to check the jitted env.

It works on a list of ``Scene`` objects (no padding, no bank) and one environment at a time, with
ordinary control flow. Given the same uniform draws (``avnav.sample_draws``) it must agree with
``AVNavEnv.step_from_draws`` step for step. Arithmetic that decides a branch is done in float32, as
in the jitted env, so that the two agree exactly rather than approximately.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from fsaavn_jax.audio.acoustics import Acoustics, render_binaural_np
from fsaavn_jax.audio.placeholder import PLACEHOLDER_LEVEL, placeholder_sound_template
from fsaavn_jax.audio.source import observation_shape
from fsaavn_jax.audio.spectrogram import HOP_LENGTH, N_FFT, WIN_LENGTH, periodic_hann
from fsaavn_jax.conventions import FORWARD, LEFT, RIGHT, STOP
from fsaavn_jax.envs.avnav import (
    DRAW_AGENT,
    DRAW_GOAL,
    DRAW_HEADING,
    DRAW_MOVE,
    DRAW_NEW_GOAL,
    DRAW_SCENE,
    DRAW_SOUND,
    DRAW_STATIC,
    DRAW_TARGET,
)
from fsaavn_jax.scenes.scene import Scene

f32 = np.float32


def pick(u: float, candidates: np.ndarray) -> int:
    """The ``floor(u * k)``-th of k sorted candidate indices, u in [0, 1)."""
    k = len(candidates)
    i = min(int(np.floor(f32(u) * f32(k))), k - 1)
    return int(candidates[i])


@dataclasses.dataclass
class RefState:
    scene_idx: int
    agent_node: int
    heading: int
    target_node: int
    target_goal: int
    target_static: bool
    sound: int
    step_count: int
    start_node: int
    start_heading: int
    num_moves: int
    episode_return: np.float32
    # CMHM's intercept (metrics.py), kept the way Dav-Nav's DSPL measure keeps it: a flag and the hops.
    intercepted: bool = False
    intercept_hops: int = 0


def spectrogram_np(waveform: np.ndarray) -> np.ndarray:
    """f64[65,F,2] SoundSpaces' spectrogram of f[2,T], written out in numpy: reflect-padded centred
    STFT 512/160/400 (periodic Hann), magnitude, 4x4 block mean with zero padding, log1p."""
    out = []
    for x in np.asarray(waveform, np.float64):
        xp = np.pad(x, N_FFT // 2, mode="reflect")
        frames = 1 + len(x) // HOP_LENGTH
        window = np.zeros(N_FFT)
        window[(N_FFT - WIN_LENGTH) // 2:(N_FFT + WIN_LENGTH) // 2] = periodic_hann(WIN_LENGTH)
        stft = np.stack([np.fft.rfft(xp[t * HOP_LENGTH:t * HOP_LENGTH + N_FFT] * window) for t in range(frames)], 1)
        mag = np.abs(stft)  # [257, frames]
        fb, tb = -(-mag.shape[0] // 4), -(-mag.shape[1] // 4)
        mag = np.pad(mag, ((0, fb * 4 - mag.shape[0]), (0, tb * 4 - mag.shape[1])))
        out.append(np.log1p(mag.reshape(fb, 4, tb, 4).mean(axis=(1, 3))))
    return np.stack(out, -1)


class ReferenceEnv:
    """Numpy twin of ``AVNavEnv``; ``params`` is an ``EnvParams`` whose scalar fields are read.

    ``acoustics`` (one ``Acoustics`` per scene) and ``clips`` f32[M,T] make it render the audio the
    way ``audio.tap_bank.TapBank`` does, with ``render_binaural_np`` (scipy convolution) and
    ``spectrogram_np``; without them it serves the placeholder audio (``audio.placeholder``'s
    template and level applied to the scene's gains, written out here in numpy). It does not read
    ``params.audio``: the twin computes its audio itself, to check the env's source.
    """

    def __init__(self, scenes: list[Scene], params, modality: str = "depth", reward: str = "soundspaces",
                 acoustics: list[Acoustics] | None = None, clips: np.ndarray | None = None,
                 hearing: str = "binaural", episodes=None):
        self.scenes = scenes
        # A dataset's episodes (``scenes/episodes.EpisodeTable``) as numpy rows, or None.
        self.episodes = None if episodes is None else {
            k: np.asarray(getattr(episodes, k)) for k in ("scene", "start_node", "start_heading", "goal_node", "sound")}
        self.acoustics = acoustics
        self.clips = None if clips is None else np.asarray(clips, np.float32)
        self.num_sounds = 1 if clips is None else len(self.clips)
        self.modality = modality
        self.hearing = hearing
        self.reward_form = reward
        self.max_steps = int(params.max_steps)
        self.p_move = f32(params.p_move)
        self.static_prob = f32(params.static_episode_prob)
        self.min_hops = int(params.min_start_hops)
        self.max_hops = int(params.max_start_hops)
        self.success_reward = f32(params.success_reward)
        self.slack_reward = f32(params.slack_reward)
        self.approach_reward = f32(params.approach_reward)
        self.distance_scale = f32(params.distance_reward_scale)

    def reset(self, draws: np.ndarray) -> tuple[dict, RefState]:
        state = self._new_episode(draws)
        return self.observe(state), state

    def _new_episode(self, u: np.ndarray) -> RefState:
        if self.episodes is not None:
            # The dataset episode the scene draw picks: everything but the destination and staticness.
            e = pick(u[DRAW_SCENE], np.arange(len(self.episodes["scene"])))
            s, agent, heading, target, sound = (int(self.episodes[k][e]) for k in (
                "scene", "start_node", "start_heading", "goal_node", "sound"))
            scene = self.scenes[s]
            nodes = np.arange(scene.num_nodes)
            d = scene.dist[agent]
        else:
            s = pick(u[DRAW_SCENE], np.arange(len(self.scenes)))
            scene = self.scenes[s]
            nodes = np.arange(scene.num_nodes)
            agent = pick(u[DRAW_AGENT], nodes)
            heading = min(int(np.floor(f32(u[DRAW_HEADING]) * f32(4))), 3)
            d = scene.dist[agent]
            lo = max(self.min_hops, 1)
            # Candidates in order of increasing distance, ties by node index.
            in_range = [j for j in sorted(nodes, key=lambda j: (d[j], j)) if lo <= d[j] <= self.max_hops]
            if not in_range:
                in_range = [j for j in sorted(nodes, key=lambda j: (d[j], j)) if d[j] >= 1]
            target = pick(u[DRAW_TARGET], in_range)
            sound = pick(u[DRAW_SOUND], np.arange(self.num_sounds))
        goal = pick(u[DRAW_GOAL], nodes[nodes != target])
        return RefState(
            scene_idx=s,
            agent_node=agent,
            heading=heading,
            target_node=target,
            target_goal=goal,
            target_static=bool(f32(u[DRAW_STATIC]) < self.static_prob),
            sound=sound,
            step_count=0,
            start_node=agent,
            start_heading=heading,
            num_moves=0,
            episode_return=f32(0.0),
            intercepted=False,
            intercept_hops=int(d[target]),
        )

    def observe(self, st: RefState) -> dict:
        scene = self.scenes[st.scene_idx]
        obs = {}
        if self.modality in ("depth", "rgbd"):
            obs["depth"] = scene.depth[st.agent_node, st.heading]
        if self.modality in ("rgb", "rgbd"):
            obs["rgb"] = scene.rgb[st.agent_node, st.heading]
        if self.hearing == "deaf":  # the vision-only control hears nothing
            obs["spectrogram"] = np.zeros(observation_shape(scene.sample_rate), np.float32)
        elif self.acoustics is None:
            gain = scene.binaural_gain[st.agent_node, st.heading, st.target_node]  # [2]
            template = placeholder_sound_template(observation_shape(scene.sample_rate)[1])
            obs["spectrogram"] = template[:, :, None] * np.log1p(PLACEHOLDER_LEVEL * gain)[None, None, :]
        else:
            ac = self.acoustics[st.scene_idx]
            wave = render_binaural_np(heading=st.heading, clip=self.clips[st.sound], sample_rate=ac.sample_rate,
                                      **ac.pair(st.agent_node, st.target_node))
            obs["spectrogram"] = spectrogram_np(wave)
        return obs

    def step(self, draws: np.ndarray, st: RefState, action: int):
        """Returns (obs, state, reward, done, info) like ``AVNavEnv.step_from_draws``."""
        scene = self.scenes[st.scene_idx]
        grid = f32(scene.grid_size)
        old_agent, old_target = st.agent_node, st.target_node
        agent, heading, moved = st.agent_node, st.heading, 0
        if action == FORWARD:
            nxt = int(scene.neighbors[agent, heading])
            if nxt != -1:
                agent, moved = nxt, 1
        elif action == LEFT:
            heading = (heading + 1) % 4
        elif action == RIGHT:
            heading = (heading - 1) % 4

        target, goal = st.target_node, st.target_goal
        if action != STOP and not st.target_static and f32(draws[DRAW_MOVE]) < self.p_move:
            target = int(scene.next_hop[target, goal])
            if target == goal:
                others = np.arange(scene.num_nodes)
                goal = pick(draws[DRAW_NEW_GOAL], others[others != target])

        d_prev = int(scene.dist[old_agent, old_target])
        d_now = int(scene.dist[agent, target])
        success = action == STOP and agent == target
        steps = st.step_count + 1
        done = action == STOP or steps >= self.max_steps
        if self.reward_form == "paper":
            shaping = self.approach_reward * f32(d_now < d_prev)
        else:
            shaping = self.distance_scale * (f32(d_prev - d_now) * grid)
        reward = f32(self.slack_reward + shaping + self.success_reward * f32(success))
        ret = f32(st.episode_return + reward)

        info = {
            "success": success,
            "path_length": f32(st.num_moves + moved) * grid,
            "shortest_path_length": f32(scene.dist[st.start_node, target]) * grid,
            "final_distance": f32(d_now) * grid,
            "num_actions": steps,
            "shortest_num_actions": int(scene.action_dist[st.start_node, st.start_heading, target]) + 1,
            "episode_return": ret,
            "truncated": done and action != STOP,
            "scene_idx": st.scene_idx,
            "sound": st.sound,
            "start_node": st.start_node,
            "start_heading": st.start_heading,
            "target_final_node": target,
            "agent_final_node": agent,
            "agent_final_heading": heading,
        }
        # CMHM's intercept step: the first action after which the target's node is at most as many
        # hops from the start as actions taken; until then the hops follow the target.
        intercepted, hops = st.intercepted, st.intercept_hops
        if not intercepted:
            hops = int(scene.dist[st.start_node, target])
            intercepted = hops <= steps
        info["dynamic_shortest_path_length"] = f32(hops) * grid
        info["dynamic_shortest_num_actions"] = hops
        if done:
            new = self._new_episode(draws)
        else:
            new = RefState(
                st.scene_idx, agent, heading, target, goal, st.target_static, st.sound, steps,
                st.start_node, st.start_heading, st.num_moves + moved, ret, intercepted, hops,
            )
        info["audio_valid"] = bool(self.scenes[new.scene_idx].rir_mask[new.agent_node, new.target_node])
        return self.observe(new), new, reward, done, info
