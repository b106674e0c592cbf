"""What each ``--agent`` trains: its environment (step-level or waypoint) and its network.

* ``fsaavn`` (default): ``AVNavEnv`` as built, the ``policy.ActorCritic`` of ``--fusion``/``--encoder``.
* ``avwan``: AV-WaN (``models/avwan.py``) on the waypoint wrapper with AV-WaN's maps
  (``envs/waypoint.py``; geometric map 200 cells on Replica, 400 on MP3D; 9 x 9 action map).
* ``cmhm``: CMHM (``models/cmhm.py``) on the waypoint wrapper with Dav-Nav's maps (geometric map
  200 cells on both datasets, 3 x 3 action map).

Both baselines train with SoundSpaces' reward and ``distance_reward_scale`` 0.25, as their train
yamls (``runs.resolve`` fills that default; docs/baselines.md).

The waypoint agents' env is :class:`WaypointAgentEnv`, ``WaypointEnv`` seen through the interface
that ``ppo.py``, ``train.py`` and ``evaluate/`` use for ``AVNavEnv``: ``reset``/``step`` as
``WaypointEnv``; ``reset_from_draws(f32[NUM_DRAWS]) -> state`` and ``observe(state)`` as
``AVNavEnv`` (the evaluator's), and ``step_from_draws(f32[NUM_DRAWS])`` too: it expands the draws into
the macro step's f32[K, NUM_MACRO_DRAWS] by a hash (``macro_draws``). Its params (:class:`WaypointAgentParams`) read and ``replace`` the
low-level env's fields (``p_move``, ``max_steps``, ``bank``, ...), and its state
(:class:`WaypointAgentState`) reads the low-level state's (``agent_node``, ``heading``, ...), so the
code written for ``EnvParams``/``EnvState`` runs on them unchanged.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from fsaavn_jax.envs import AVNavEnv
from fsaavn_jax.envs.maps import MapConfig
from fsaavn_jax.envs.waypoint import WaypointConfig, WaypointEnv, WaypointParams, WaypointState, sample_macro_draws

AGENTS = ("fsaavn", "avwan", "cmhm")
WAYPOINT_AGENTS = ("avwan", "cmhm")
METHOD_NAMES = {"avwan": "AV-WaN", "cmhm": "CMHM"}
# SoundSpaces' distance reward weight of each agent's train yaml (AV-WaN and Dav-Nav: 0.25; FSAAVN's Table 4: 1.0).
DISTANCE_REWARD_SCALE = {"fsaavn": 1.0, "avwan": 0.25, "cmhm": 0.25}
# Linear learning-rate and clip decay (ppo.PPOConfig's anneal_lr and anneal_clip, both together), the
# default of --anneal-lr/--anneal-clip per agent: off in FSAAVN's Table 4; on in AV-WaN's train yamls
# (sound-spaces ss_baselines/av_wan/config/audionav/*/train_*.yaml) and Dav-Nav's
# (baselines/dav_nav/config/audionav/*/*/*/train_multiple.yaml): use_linear_lr_decay and
# use_linear_clip_decay True. The schedule is ppo.linear_schedule.
LINEAR_DECAY = {"fsaavn": False, "avwan": True, "cmhm": True}


GM_POOLS = (1, 2)  # 2: the cpu protocol's 0.2 m map cells (docs/baselines.md)


def map_config(agent: str, env_name: str, gm_pool: int = 1) -> MapConfig:
    """The maps of a waypoint agent: AV-WaN's per dataset, Dav-Nav's (200 cells, 3 x 3 actions) for
    CMHM; the policy sees the geometric map pooled ``gm_pool`` x ``gm_pool`` (``MapConfig.gm_pool``)."""
    if agent == "avwan":
        return (MapConfig.replica if env_name == "replica" else MapConfig.mp3d)(gm_pool=gm_pool)
    if agent == "cmhm":
        return MapConfig(gm_size=200, action_map_size=3, gm_pool=gm_pool)
    raise ValueError(f"{agent!r} is not a waypoint agent ({WAYPOINT_AGENTS})")


@struct.dataclass
class WaypointAgentParams(WaypointParams):
    """``WaypointParams`` that also read as the low-level ``EnvParams`` (``params.p_move`` etc.)."""

    def __getattr__(self, name):
        if name.startswith("__") or name in ("env", "geometry"):  # not set yet (copy, unpickling)
            raise AttributeError(name)
        return getattr(self.env, name)


def _replace(self, **updates):
    """Own fields (``env``, ``geometry``) as usual; any other field is the low-level env's."""
    own = {k: updates.pop(k) for k in ("env", "geometry") if k in updates}
    out = dataclasses.replace(self, **own)
    return dataclasses.replace(out, env=out.env.replace(**updates)) if updates else out


WaypointAgentParams.replace = _replace  # after struct.dataclass, which sets its own replace


@struct.dataclass
class WaypointAgentState(WaypointState):
    """``WaypointState`` that also reads as the low-level ``EnvState`` (``state.agent_node`` etc.)."""

    def __getattr__(self, name):
        if name.startswith("__") or name in ("env", "maps"):
            raise AttributeError(name)
        return getattr(self.env, name)


def _as_agent_state(state: WaypointState) -> WaypointAgentState:
    return WaypointAgentState(env=state.env, maps=state.maps)


def _as_waypoint_state(state: WaypointState) -> WaypointState:
    """The plain ``WaypointState`` (its ``while_loop`` carry must keep one pytree type)."""
    return WaypointState(env=state.env, maps=state.maps)


class WaypointAgentEnv:
    """``WaypointEnv`` with ``AVNavEnv``'s evaluation interface (see the module docstring)."""

    def __init__(self, env: AVNavEnv, config: WaypointConfig):
        self.waypoint = WaypointEnv(env, config)
        self.env = env
        self.bank = env.bank
        self.config = env.config  # EnvConfig (modality, reward, hearing), as AVNavEnv.config
        self.waypoint_config = config

    @property
    def default_params(self) -> WaypointAgentParams:
        return self.params_for(self.env.default_params)

    def params_for(self, env_params) -> WaypointAgentParams:
        p = self.waypoint.params_for(env_params)
        return WaypointAgentParams(env=p.env, geometry=p.geometry)

    def action_space(self, params=None):
        return self.waypoint.action_space(params)

    def observation_space(self, params=None):
        return self.waypoint.observation_space(params)

    def reset(self, key: jax.Array, params: WaypointAgentParams):
        obs, state = self.waypoint.reset(key, params)
        return obs, _as_agent_state(state)

    def step(self, key: jax.Array, state: WaypointAgentState, action, params: WaypointAgentParams):
        obs, state, reward, done, info = self.waypoint.step(key, _as_waypoint_state(state), action, params)
        return obs, _as_agent_state(state), reward, done, info

    def reset_from_draws(self, draws, params: WaypointAgentParams) -> WaypointAgentState:
        """The state of a new episode from f32[NUM_DRAWS] (``AVNavEnv.reset_from_draws``'s signature)."""
        return _as_agent_state(self.waypoint.reset_from_draws(draws, params)[1])

    def observe(self, state: WaypointAgentState, params: WaypointAgentParams) -> dict:
        """The observation of ``state``: the low-level env's and the maps' (what ``reset``/``step`` return)."""
        return {**self.env.observe(state.env, params.env), **self.waypoint.observe_maps(state, params)}

    def step_from_draws(self, draws, state: WaypointAgentState, action, params: WaypointAgentParams):
        """One macro step from f32[NUM_DRAWS] uniforms (``AVNavEnv.step_from_draws``'s signature, which
        ``evaluate/evaluator.py`` calls): they are hashed into a key (``fold_in`` of their float32 bits) that
        draws the macro step's f32[K, NUM_MACRO_DRAWS] (``sample_macro_draws``), so the same draws
        always give the same macro step. ``macro_step_from_draws`` takes those directly."""
        return self.macro_step_from_draws(self.macro_draws(draws), state, action, params)

    def trace_from_draws(self, draws, state: WaypointAgentState, action, params: WaypointAgentParams) -> dict:
        """The low-level steps of ``step_from_draws(draws, state, action, params)``
        (``WaypointEnv.trace_from_draws``: ``taken`` bool[K], ``action``, ``agent_node``, ``heading``,
        ``target_node`` i32[K]), for ``evaluate --render``."""
        return self.waypoint.trace_from_draws(self.macro_draws(draws), _as_waypoint_state(state), action, params)

    def macro_draws(self, draws) -> jax.Array:
        """f32[K, NUM_MACRO_DRAWS] the macro step's uniforms, a pure function of f32[NUM_DRAWS] ``draws``."""
        bits = jax.lax.bitcast_convert_type(jnp.asarray(draws, jnp.float32), jnp.uint32)
        key = jax.lax.fori_loop(0, bits.shape[0], lambda i, k: jax.random.fold_in(k, bits[i]), jax.random.PRNGKey(0))
        return sample_macro_draws(key, self.waypoint_config.max_low_level_steps)

    def macro_step_from_draws(self, draws, state: WaypointAgentState, action, params: WaypointAgentParams):
        """One macro step from f32[K, NUM_MACRO_DRAWS] (``WaypointEnv.step_from_draws``)."""
        obs, state, reward, done, info = self.waypoint.step_from_draws(draws, _as_waypoint_state(state), action,
                                                                        params)
        return obs, _as_agent_state(state), reward, done, info


def wrap_env(agent: str, env_name: str, env: AVNavEnv, env_params, gm_pool: int = 1):
    """(env, env_params) that ``agent`` trains on: the step-level env, or its waypoint wrapper."""
    if agent == "fsaavn":
        return env, env_params
    wenv = WaypointAgentEnv(env, WaypointConfig(maps=map_config(agent, env_name, gm_pool)))
    return wenv, wenv.params_for(env_params)


def make_network(agent: str, env, hidden_size: int, **actor_critic):
    """The network of ``agent`` for ``env``'s observations; ``actor_critic``: the FSAAVN
    ``PolicyConfig`` fields (fusion, encoder, a sweep's switch), for ``fsaavn`` only."""
    space = env.observation_space().spaces
    audio_shape = space["spectrogram"].shape
    if agent == "fsaavn":
        from fsaavn_jax.models.policy import ActorCritic
        from fsaavn_jax.ppo import policy_config_for

        return ActorCritic(policy_config_for(env, hidden_size=hidden_size, **actor_critic))
    maps = env.waypoint_config.maps
    if agent == "avwan":
        from fsaavn_jax.models.avwan import AVWaNConfig, AVWaNPolicy

        return AVWaNPolicy(AVWaNConfig(audio_shape=audio_shape, gm_size=maps.gm_obs_size, am_size=maps.am_size,
                                       action_map_size=maps.action_map_size, hidden_size=hidden_size))
    if agent == "cmhm":
        from fsaavn_jax.models.cmhm import CMHMConfig, CMHMPolicy

        return CMHMPolicy(CMHMConfig(audio_shape=audio_shape, visual_shape=env.bank.image_shape,
                                     modality=env.config.modality, gm_size=maps.gm_obs_size,
                                     action_map_size=maps.action_map_size, hidden_size=hidden_size))
    raise ValueError(f"agent must be one of {AGENTS}, got {agent!r}")


def problems(config) -> list[tuple[str, str]]:
    """[(field, what is wrong)] of a ``TrainConfig``'s agent against its other fields (``config_check``)."""
    agent = getattr(config, "agent", "fsaavn")
    if agent not in WAYPOINT_AGENTS:
        return [] if getattr(config, "gm_pool", 1) == 1 else [
            ("gm_pool", f"pools a waypoint agent's geometric map; {agent} has none, got {config.gm_pool}")]
    out = []
    name = METHOD_NAMES[agent]
    if config.fusion != "fsa" or config.encoder != "cnn":
        out.append(("agent", f"{agent} has its own network ({name}); --fusion and --encoder are FSAAVN's, "
                             f"got --fusion {config.fusion} --encoder {config.encoder}"))
    if any(s.split("=")[0].strip() == "fusion" for s in config.sweep):
        out.append(("sweep", f"fusion: the {agent} agent has no fusion to sweep"))
    if getattr(config, "precision", "f32") != "f32":
        out.append(("precision", f"is for FSAAVN's network; the {agent} agent trains in f32, got {config.precision}"))
    if config.encoder_chunk:
        out.append(("encoder_chunk", f"is for FSAAVN's encoders; the {agent} agent trains without it, "
                                     f"got {config.encoder_chunk}"))
    gm_pool = getattr(config, "gm_pool", 1)
    if gm_pool not in GM_POOLS:
        out.append(("gm_pool", f"must be one of {GM_POOLS} (the maps' CNNs are defined for 200/400 cells and "
                               f"the 200 map pooled 2 x 2), got {gm_pool}"))
    if agent == "cmhm" and config.modality == "blind":
        out.append(("modality", "cmhm's visual branch needs depth, rgb or rgbd, got blind"))
    return out
