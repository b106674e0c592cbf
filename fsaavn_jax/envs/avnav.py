"""The audio-visual navigation environment with a moving sound source, as pure jittable functions.

gymnax-style API: ``reset(key, params) -> (obs, state)`` and
``step(key, state, action, params) -> (obs, state, reward, done, info)``. ``step`` resets
automatically: the observation returned with ``done`` is the first one of the next episode, and
``info`` carries the raw measurements of the episode that just ended, from which ``metrics.py``
computes SPLT, SNAT, etc.

Dynamics (paper section 3, SoundSpaces action semantics):

* Actions ``STOP=0, FORWARD=1, LEFT=2, RIGHT=3`` (``fsaavn_jax/conventions.py``). FORWARD follows
  ``neighbors[node, heading]``; -1 is a collision and the agent stays. LEFT is heading+1 mod 4,
  RIGHT heading-1 mod 4.
* STOP ends the episode; it is a success only on the target's node. After ``max_steps`` actions
  (500) the episode is truncated as a failure.
* After the agent's action, unless it was STOP, the target ticks (``target.advance_target``).
* Reward, ``config.reward``:
  - ``"paper"`` (section 4): ``slack + approach * [d_now < d_prev] + success_reward * success``,
    with -0.01, +0.25 and +10, where d is the agent-target geodesic distance and d_prev is measured
    before this step's agent move and target tick. (The paper says "Manhattan"; on the navigability
    graph the geodesic is the distance that can actually be closed.)
  - ``"soundspaces"`` (the default): ``slack + scale * (d_prev - d_now) + success_reward * success``,
    d in metres, the SoundSpaces form (scale 1.0 in Table 4; CMHM trains with 0.25).
  The paper form pays for the target's moves as well as the agent's: a target that wanders closer
  earns +0.25 and one that wanders away costs nothing, so an agent that only turns in place gains
  reward (``tests/test_reward_forms.py``); the SoundSpaces form telescopes to the distance closed.

Randomness: each call draws ``NUM_DRAWS`` uniforms from its key (``sample_draws``) and the rest is a
deterministic function of them (``reset_from_draws``/``step_from_draws``), which the numpy twin in
``reference.py`` replays exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from fsaavn_jax.audio.placeholder import PlaceholderAudio, bank_sample_rate
from fsaavn_jax.audio.source import AudioSource, observation_shape
# The action ids are the conventions module's; they are re-exported here (and by ``envs``) for the
# env's users.
from fsaavn_jax.conventions import FORWARD, LEFT, NUM_ACTIONS, NUM_HEADINGS, RIGHT, STOP, TURN_LEFT, TURN_RIGHT
from fsaavn_jax.envs import spaces
from fsaavn_jax.envs.target import advance_target, sample_destination, uniform_index
from fsaavn_jax.metrics import DYNAMIC_KEYS, REQUIRED_KEYS
from fsaavn_jax.scenes.scene import SceneBank

MODALITIES = ("depth", "rgb", "rgbd", "blind")
REWARDS = ("paper", "soundspaces")
HEARINGS = ("binaural", "deaf")

# Positions of the uniform draws in ``sample_draws``' output. A step uses MOVE and NEW_GOAL; its
# automatic reset uses the first seven, so one key serves both without reusing a draw.
(DRAW_SCENE, DRAW_AGENT, DRAW_HEADING, DRAW_TARGET, DRAW_GOAL, DRAW_STATIC, DRAW_SOUND, DRAW_MOVE,
 DRAW_NEW_GOAL) = range(9)
NUM_DRAWS = 9

# Names of the per-episode measurements in ``info``: the contract that ``metrics.py`` defines.
MEASUREMENTS = REQUIRED_KEYS
# What CMHM's DSPL and DSNA need, in ``info`` too when ``EnvConfig.dynamic_metrics`` is on.
DYNAMIC_MEASUREMENTS = DYNAMIC_KEYS


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Compile-time choices (changing one recompiles).

    Attributes:
      modality: visual input, one of depth, rgb, rgbd, blind (audio only).
      reward: "soundspaces" (distance-difference shaping, the default) or "paper" (section 4,
        exploitable: see the module docstring).
      hearing: "binaural" (the spectrogram of the target's sound) or "deaf": the spectrogram is all
        zeros, so the agent navigates from vision alone (the vision-only control of
        docs/results.md; the audio is then not rendered at all).
      dynamic_metrics: also measure what CMHM's DSPL and DSNA need (``DYNAMIC_MEASUREMENTS`` in
        ``info``; ``metrics.py`` defines them): the state is then a ``DynamicEnvState``, which
        carries the intercept. Off by default and in training: orbax restores a checkpoint only
        into a state of the same structure, so one more field in the training state would make
        every existing checkpoint unreadable (a resume would set them all aside as broken).
        ``evaluate/run.py`` turns it on; its states are never checkpointed.
    """

    modality: str = "depth"
    reward: str = "soundspaces"
    hearing: str = "binaural"
    dynamic_metrics: bool = False

    def __post_init__(self):
        if self.modality not in MODALITIES:
            raise ValueError(f"modality must be one of {MODALITIES}, got {self.modality!r}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {self.reward!r}")
        if self.hearing not in HEARINGS:
            raise ValueError(f"hearing must be one of {HEARINGS}, got {self.hearing!r}")


@struct.dataclass
class EnvParams:
    """Run-time parameters (data to the compiled program: changing them does not recompile).

    Attributes:
      bank: the resident scenes.
      max_steps: episode length limit (500 in SoundSpaces and the paper).
      p_move: probability that the target advances after a non-STOP action (0.3, Table 4).
      static_episode_prob: probability that an episode's target never moves (CMHM training: 0.5).
      min_start_hops, max_start_hops: range of the agent-target geodesic distance at the start, in
        hops. When no node of the agent's scene lies in range, any other node is used.
      success_reward, slack_reward: +10 and -0.01 (Table 4).
      approach_reward: +0.25 for a step that brings the agent closer (paper reward).
      distance_reward_scale: reward per metre of distance closed (SoundSpaces reward): 1.0 (Table 4);
        CMHM's training config uses 0.25 (``python -m fsaavn_jax.train --reward cmhm``).
      audio: where the spectrogram comes from: an *audio source* for the bank's slots
        (``audio.source.AudioSource``: static ``sound_names``, the sounds episodes draw from
        uniformly, and ``spectrogram(scene, receiver, heading, source, sound) -> f32[65,F,2]``),
        e.g. ``audio.tap_bank.TapBank`` (procedural scenes, rendered per step) or the SoundSpaces
        loader's tables. Given as ``None`` (the default), it is the placeholder of ``bank``,
        ``audio.placeholder.PlaceholderAudio`` (level from the bank's ``binaural_gain``, no room
        acoustics): see ``__post_init__``. Its structure is static: swapping in another source of
        the same shapes does not recompile.
      episodes: ``None`` (starts drawn uniformly, as below) or a dataset's episodes, an
        ``EpisodeTable`` (``scenes/episodes.py``, e.g. SoundSpaces' from ``load_soundspaces``): a
        reset then plays episode ``floor(u * E)`` of its E, u being the scene draw: its scene, agent
        start node and heading, target start (the episode's goal) and sound; the target's first
        destination and whether it stays static are drawn as usual. Evaluation plays them in order
        (``evaluate.make_episode_set(..., dataset_episodes=E)``). Its length is static: another table of the same length
        does not recompile.
    """

    bank: SceneBank
    max_steps: int = 500
    p_move: float = 0.3
    static_episode_prob: float = 0.0
    min_start_hops: int = 1
    max_start_hops: int = 1 << 20
    success_reward: float = 10.0
    slack_reward: float = -0.01
    approach_reward: float = 0.25
    distance_reward_scale: float = 1.0
    audio: AudioSource = None  # None only as given: __post_init__ replaces it
    episodes: Any = None

    def __post_init__(self):
        # The one place where "no audio source" becomes the placeholder source, so that the env never
        # branches on it. Every construction passes here (``replace`` and pytree unflattening too);
        # only a given None converts, and that needs a concrete bank (the placeholder reads its sample
        # rate on the host), so build params outside jit. A ``bank`` that is not a SceneBank (a
        # prefix tree of in_axes, say) is left alone.
        if self.audio is None and isinstance(self.bank, SceneBank):
            object.__setattr__(self, "audio", PlaceholderAudio.for_bank(self.bank))

    @property
    def num_sounds(self) -> int:
        return self.audio.num_sounds


@struct.dataclass
class EnvState:
    """One environment's state; all fields i32[] unless noted.

    Attributes:
      scene_idx: slot of the scene in the bank.
      agent_node, heading: the agent's node and heading (0..3).
      target_node, target_goal: the source's node and current destination.
      target_static: bool[] the source does not move in this episode.
      sound: the episode's sound, an index into ``params.audio.sound_names`` (always 0 with the
        placeholder's one sound).
      step_count: actions taken so far in this episode.
      start_node, start_heading: the agent's start, for the episode's measurements.
      num_moves: successful FORWARD moves (path length = num_moves * grid_size).
      episode_return: f32[] rewards so far.
    """

    scene_idx: jnp.ndarray
    agent_node: jnp.ndarray
    heading: jnp.ndarray
    target_node: jnp.ndarray
    target_goal: jnp.ndarray
    target_static: jnp.ndarray
    sound: jnp.ndarray
    step_count: jnp.ndarray
    start_node: jnp.ndarray
    start_heading: jnp.ndarray
    num_moves: jnp.ndarray
    episode_return: jnp.ndarray


@struct.dataclass
class DynamicEnvState(EnvState):
    """``EnvState`` and CMHM's intercept, the state of an env with ``EnvConfig.dynamic_metrics``.

    Attributes:
      intercept_hops: i32[] h(start_node, g_k), the geodesic in hops to the target's node after
        the k-th action, at k = min(step_count, k*), where the intercept step k* is the first
        k >= 1 with h(start_node, g_k) <= k (``metrics.py``, after Dav-Nav's ``DSPL`` measure).
        It is recomputed after every action until then and frozen from then on, so it also says
        whether k* has come: exactly when step_count >= 1 and intercept_hops <= step_count (a
        frozen value is h* <= k* <= step_count; before k*, h(start_node, g_k) > k by definition).
    """

    intercept_hops: jnp.ndarray


def sample_draws(key: jax.Array) -> jnp.ndarray:
    """f32[NUM_DRAWS] the uniforms in [0,1) that one reset or step consumes."""
    return jax.random.uniform(key, (NUM_DRAWS,), dtype=jnp.float32)


class AVNavEnv:
    """Audio-visual navigation towards a moving sound source on a bank of grid scenes.

    Observations are dicts: ``depth`` f32[H,W,1], ``rgb`` u8[H,W,3] (as the modality asks) and
    ``spectrogram`` f32[65,F,2] (F = 69 at 44.1 kHz, 26 at 16 kHz).
    """

    def __init__(self, bank: SceneBank, config: EnvConfig = EnvConfig()):
        self.bank = bank
        self.config = config
        # (65, F, 2): every audio source of this bank's rate serves this shape (``audio/source.py``).
        self.spectrogram_shape = observation_shape(bank_sample_rate(bank))

    # ----------------------------------------------------------------------------------- params
    @property
    def default_params(self) -> EnvParams:
        """The bank with the placeholder audio source and the paper's numbers."""
        return EnvParams(bank=self.bank)

    @staticmethod
    def cmhm_params(params: EnvParams) -> EnvParams:
        """``params`` with CMHM's released behaviour: moves w.p. 3/7, half the episodes static."""
        return params.replace(p_move=3.0 / 7.0, static_episode_prob=0.5)

    @staticmethod
    def swap_scenes(params: EnvParams, bank: SceneBank, audio: AudioSource | None = None,
                    episodes=None) -> EnvParams:
        """``params`` serving ``bank`` (and its ``audio`` source and ``episodes`` table) instead;
        shapes and dtypes must match the current ones, so nothing recompiles.

        An audio source and an episode table belong to their scenes: when ``params`` has a source
        other than the placeholder, or a table, the new bank's must be given. Without ``audio``, a
        placeholder source is rebuilt from the new bank.
        """
        if audio is None and not isinstance(params.audio, PlaceholderAudio):
            raise ValueError("params and the swap disagree on audio: pass the new bank's audio source exactly "
                             "when params has one (the old source belongs to the old scenes)")
        if (params.episodes is None) != (episodes is None):
            raise ValueError("params and the swap disagree on episodes: pass the new bank's episode table exactly "
                             "when params has one (the old table belongs to the old scenes)")
        if episodes is not None:
            if episodes.scene.shape != params.episodes.scene.shape:
                raise ValueError(f"the new episode table has {episodes.num_episodes} episodes, the current one "
                                 f"{params.episodes.num_episodes}: a different length recompiles")
            episodes.check_matches(bank)

        def signature(tree):
            return jax.tree_util.tree_map(lambda a: (a.shape, a.dtype), tree)

        old, new = signature(params.bank), signature(bank)
        if old != new:
            diff = {
                k: (getattr(old, k), getattr(new, k))
                for k in old.__dataclass_fields__
                if getattr(old, k) != getattr(new, k)
            }
            raise ValueError(f"the new bank's arrays differ in shape or dtype (old, new): {diff}")
        # audio=None: EnvParams builds the new bank's placeholder.
        swapped = params.replace(bank=bank, audio=audio, episodes=episodes)
        if type(swapped.audio) is not type(params.audio) or signature(swapped.audio) != signature(params.audio):
            raise ValueError("the new audio source differs in type, shapes, dtypes or sounds from the current one")
        swapped.audio.check_matches(bank)
        return swapped

    # ----------------------------------------------------------------------------------- spaces
    def action_space(self, params: EnvParams | None = None) -> spaces.Discrete:
        return spaces.Discrete(NUM_ACTIONS)

    def observation_space(self, params: EnvParams | None = None) -> spaces.Dict:
        h, w = self.bank.image_shape
        obs = {}
        if self.config.modality in ("depth", "rgbd"):
            obs["depth"] = spaces.Box(0.0, 1.0, (h, w, 1), jnp.float32)
        if self.config.modality in ("rgb", "rgbd"):
            obs["rgb"] = spaces.Box(0, 255, (h, w, 3), jnp.uint8)
        obs["spectrogram"] = spaces.Box(0.0, float("inf"), self.spectrogram_shape, jnp.float32)
        return spaces.Dict(obs)

    # ------------------------------------------------------------------------------ observation
    def observe(self, state: EnvState, params: EnvParams) -> dict:
        """The egocentric observation of ``state``: views at (node, heading), binaural spectrogram."""
        bank = params.bank
        s, n, h = state.scene_idx, state.agent_node, state.heading
        obs = {}
        if self.config.modality in ("depth", "rgbd"):
            obs["depth"] = bank.depth[s, n, h]
        if self.config.modality in ("rgb", "rgbd"):
            obs["rgb"] = bank.rgb[s, n, h]
        if self.config.hearing == "deaf":
            obs["spectrogram"] = jnp.zeros(self.spectrogram_shape, jnp.float32)
        else:
            obs["spectrogram"] = params.audio.spectrogram(s, n, h, state.target_node, state.sound)
        return obs

    # ------------------------------------------------------------------------------------ reset
    def reset(self, key: jax.Array, params: EnvParams) -> tuple[dict, EnvState]:
        state = self.reset_from_draws(sample_draws(key), params)
        return self.observe(state, params), state

    def reset_from_draws(self, draws: jnp.ndarray, params: EnvParams) -> EnvState:
        """A new episode from uniforms f32[NUM_DRAWS]: scene, agent node and heading, target, goal, sound
        (or, with ``params.episodes``, the dataset episode the scene draw picks, and goal)."""
        bank = params.bank
        if params.episodes is not None:
            table = params.episodes
            e = uniform_index(draws[DRAW_SCENE], table.scene.shape[0])
            s, agent, heading = table.scene[e], table.start_node[e], table.start_heading[e]
            target, sound = table.goal_node[e], table.sound[e]
            n = bank.num_nodes[s]
            d = bank.dist[s, agent]
        else:
            s = uniform_index(draws[DRAW_SCENE], bank.scene_mask.sum())
            n = bank.num_nodes[s]
            agent = uniform_index(draws[DRAW_AGENT], n)
            heading = uniform_index(draws[DRAW_HEADING], NUM_HEADINGS)
            # The start targets are the nodes at lo..hi hops. ``by_distance`` lists the nodes by (hops,
            # index), so they form one block of it whose bounds are two counts: a gather and two sums
            # instead of a masked search.
            d = bank.dist[s, agent]
            real = jnp.arange(d.shape[0]) < n
            lo = jnp.maximum(params.min_start_hops, 1)
            first = jnp.sum(d < lo)
            last = jnp.sum((d <= params.max_start_hops) & real)
            # No node in range: any other node (the agent itself is first in the list, at 0 hops).
            first, last = jnp.where(last > first, first, 1), jnp.where(last > first, last, n)
            target = bank.by_distance[s, agent, first + uniform_index(draws[DRAW_TARGET], last - first)]
            sound = uniform_index(draws[DRAW_SOUND], params.num_sounds)
        goal = sample_destination(draws[DRAW_GOAL], n, target)
        zero = jnp.zeros((), jnp.int32)
        state = EnvState(
            scene_idx=s,
            agent_node=agent,
            heading=heading,
            target_node=target,
            target_goal=goal,
            target_static=draws[DRAW_STATIC] < params.static_episode_prob,
            sound=sound,
            step_count=zero,
            start_node=agent,
            start_heading=heading,
            num_moves=zero,
            episode_return=jnp.zeros((), jnp.float32),
        )
        if not self.config.dynamic_metrics:
            return state
        # h(start, g_0): a placeholder, as Dav-Nav tests nothing before the first action, and step 1
        # overwrites it (``DynamicEnvState``).
        fields = {f.name: getattr(state, f.name) for f in dataclasses.fields(EnvState)}
        return DynamicEnvState(**fields, intercept_hops=d[target])

    # ------------------------------------------------------------------------------------- step
    def step(self, key: jax.Array, state: EnvState, action: jnp.ndarray, params: EnvParams):
        return self.step_from_draws(sample_draws(key), state, action, params)

    def step_from_draws(self, draws: jnp.ndarray, state: EnvState, action: jnp.ndarray, params: EnvParams):
        """One action from uniforms f32[NUM_DRAWS]; see the module docstring for the rules.

        Returns:
          (obs, state, reward f32[], done bool[], info) where ``info`` holds the finished episode's
          measurements (``MEASUREMENTS``, and ``DYNAMIC_MEASUREMENTS`` with
          ``EnvConfig.dynamic_metrics``; meaningful where ``done``) and a few identifiers.
        """
        bank = params.bank
        s = state.scene_idx
        action = jnp.asarray(action, jnp.int32)
        grid = bank.grid_size[s]

        # Agent.
        ahead = bank.neighbors[s, state.agent_node, state.heading]
        moved = (action == FORWARD) & (ahead >= 0)
        agent = jnp.where(moved, ahead, state.agent_node)
        turn = jnp.where(action == LEFT, TURN_LEFT, jnp.where(action == RIGHT, TURN_RIGHT, 0))
        heading = (state.heading + turn) % NUM_HEADINGS

        # Target.
        target, goal = advance_target(
            draws[DRAW_MOVE],
            draws[DRAW_NEW_GOAL],
            state.target_node,
            state.target_goal,
            (action != STOP) & ~state.target_static,
            params.p_move,
            bank.next_hop[s, state.target_node, state.target_goal],
            bank.num_nodes[s],
        )

        # Reward and termination.
        d_prev = bank.dist[s, state.agent_node, state.target_node]
        d_now = bank.dist[s, agent, target]
        success = (action == STOP) & (agent == target)
        step_count = state.step_count + 1
        done = (action == STOP) | (step_count >= params.max_steps)
        reward = self._reward(d_prev, d_now, success, grid, params)
        episode_return = state.episode_return + reward

        info = {
            "success": success,
            "path_length": (state.num_moves + moved) * grid,
            "shortest_path_length": bank.dist[s, state.start_node, target] * grid,
            "final_distance": d_now * grid,
            "num_actions": step_count,
            # +1: a successful episode must end with STOP, which the agent also has to spend.
            "shortest_num_actions": bank.action_dist[s, state.start_node, state.start_heading, target] + 1,
            "episode_return": episode_return,
            "truncated": done & (action != STOP),
            "scene_idx": s,
            "sound": state.sound,
            "start_node": state.start_node,
            "start_heading": state.start_heading,
            "target_final_node": target,
            # Where the agent stands after this action, before any automatic reset.
            "agent_final_node": agent,
            "agent_final_heading": heading,
        }
        if self.config.dynamic_metrics:
            # CMHM's intercept (``DynamicEnvState``): frozen once found, else this step's target's.
            found = (state.step_count >= 1) & (state.intercept_hops <= state.step_count)
            hops = jnp.where(found, state.intercept_hops, bank.dist[s, state.start_node, target])
            info["dynamic_shortest_path_length"] = hops * grid
            info["dynamic_shortest_num_actions"] = hops

        running = state.replace(
            agent_node=agent,
            heading=heading,
            target_node=target,
            target_goal=goal,
            step_count=step_count,
            num_moves=state.num_moves + moved,
            episode_return=episode_return,
        )
        if self.config.dynamic_metrics:
            running = running.replace(intercept_hops=hops)
        fresh = self.reset_from_draws(draws, params)
        next_state = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), fresh, running)
        # The observation is rendered once, for whichever state continues.
        obs = self.observe(next_state, params)
        info["audio_valid"] = bank.rir_mask[next_state.scene_idx, next_state.agent_node, next_state.target_node]
        return obs, next_state, reward, done, info

    def _reward(self, d_prev, d_now, success, grid, params: EnvParams) -> jnp.ndarray:
        if self.config.reward == "paper":
            shaping = params.approach_reward * (d_now < d_prev).astype(jnp.float32)
        else:
            shaping = params.distance_reward_scale * ((d_prev - d_now).astype(jnp.float32) * grid)
        return (params.slack_reward + shaping + params.success_reward * success.astype(jnp.float32)).astype(
            jnp.float32
        )
