"""AV-WaN's waypoint action space around ``AVNavEnv``: one macro action = up to K low-level steps.

The policy picks a cell of the 9 x 9 action map (``maps.action_map``, AV-WaN's
``ACTION_MAP.MAP_SIZE 9``, one navigation-grid step per cell); a planner walks the agent there
(facebookresearch/sound-spaces ``ss_baselines/av_wan/mapnav_env.py`` and ``models/planner.py``;
docs/baselines.md says what is followed exactly and what is not):

* The centre cell (index ``9*9 // 2 = 40``) is **STOP**: one low-level STOP, which ends the episode.
* Otherwise, for ``k = 0 .. K-1`` (K = ``PREDICTION_INTERVAL`` = 10): from the second step on, stop
  early when the waypoint is no longer reachable on the mapped graph; plan one low-level action on
  the shortest path over the lattice graph *as mapped* (grid points without an obstacle cell, edges
  whose run of map cells holds none; unexplored counts as free, edges that caused a collision are
  removed); step the env (the target moves at every low-level step as usual); add the reward; on
  ``done`` the env has reset itself and the maps restart from the new episode's first view; else
  update the maps (not after a collision, as the reference) and stop once the waypoint is reached.
* The planned action: FORWARD when the next node on the path lies ahead, LEFT/RIGHT when it lies
  to the left/right, a uniformly random turn when it lies behind; with no path (only possible at
  k = 0), a random FORWARD/LEFT/RIGHT when the edge ahead is open, else a random turn. Ties between
  shortest paths go to the lowest heading index (E, N, W, S).

Randomness follows ``AVNavEnv``'s scheme: a macro step draws f32[K, NUM_DRAWS + 1] uniforms
(``sample_macro_draws``); low-level step k uses row k's first NUM_DRAWS as ``AVNavEnv`` draws and
the last one for the planner's random choice. ``reference_waypoint.py`` replays them exactly.

Episode measurements are the env's own, counted in low-level steps (``info["num_actions"]`` etc.),
so SPLT, SNAT, NAT compare with the step-level agents; ``info["num_low_level_steps"]`` counts the
steps of this macro action.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from fsaavn_jax.conventions import FORWARD, LEFT, NUM_HEADINGS, RIGHT, STOP, TURN_BACK, TURN_LEFT, TURN_RIGHT
from fsaavn_jax.envs import maps as M
from fsaavn_jax.envs import spaces
from fsaavn_jax.envs.avnav import NUM_DRAWS, AVNavEnv, EnvParams, EnvState, sample_draws
from fsaavn_jax.envs.target import uniform_index

PLAN_DRAW = NUM_DRAWS  # column of the planner's uniform in a macro step's draws
NUM_MACRO_DRAWS = NUM_DRAWS + 1


@dataclasses.dataclass(frozen=True)
class WaypointConfig:
    """Static choices of the wrapper.

    Attributes:
      maps: the map sizes (``maps.MapConfig``; Replica defaults, ``MapConfig.mp3d()`` for MP3D).
      max_low_level_steps: K, the step cap of one macro action (10, AV-WaN's PREDICTION_INTERVAL).
    """

    maps: M.MapConfig = M.MapConfig()
    max_low_level_steps: int = 10

    @property
    def num_waypoints(self) -> int:
        return self.maps.action_map_size ** 2

    @property
    def stop_index(self) -> int:
        return self.num_waypoints // 2


@struct.dataclass
class WaypointParams:
    """``env``: the low-level env's params; ``geometry``: the bank's lattice coordinates."""

    env: EnvParams
    geometry: M.MapGeometry


@struct.dataclass
class WaypointState:
    """The low-level env state and the agent's maps (``maps.MapState``)."""

    env: EnvState
    maps: M.MapState


def sample_macro_draws(key: jax.Array, num_steps: int) -> jnp.ndarray:
    """f32[K, NUM_MACRO_DRAWS] the uniforms one macro step consumes."""
    return jax.random.uniform(key, (num_steps, NUM_MACRO_DRAWS), dtype=jnp.float32)


class WaypointEnv:
    """Macro-action (waypoint) wrapper of ``AVNavEnv`` with AV-WaN's maps in the observation.

    Observations: the env's (``depth``/``rgb``/``spectrogram``) plus ``gm`` f32[G/p,G/p,2] (obstacle,
    explored), ``am`` f32[20,20,1] and ``action_map`` f32[9,9,1] (1 = selectable; the policy masks
    its waypoint distribution with it, as AV-WaN's ``CategoricalNetWithMask``).
    """

    def __init__(self, env: AVNavEnv, config: WaypointConfig = WaypointConfig()):
        self.env = env
        self.config = config
        self.geometry = M.MapGeometry.build(env.bank, config.maps)

    # ----------------------------------------------------------------------------------- params
    @property
    def default_params(self) -> WaypointParams:
        return WaypointParams(env=self.env.default_params, geometry=self.geometry)

    def params_for(self, env_params: EnvParams) -> WaypointParams:
        """``env_params`` (e.g. after ``AVNavEnv.swap_scenes``) with its bank's lattice, same shapes."""
        geometry = M.MapGeometry.build(env_params.bank, self.config.maps, self.geometry.lattice_shape)
        if geometry.stride != self.geometry.stride:
            raise ValueError(f"the new bank's map stride {geometry.stride} differs from {self.geometry.stride}")
        return WaypointParams(env=env_params, geometry=geometry)

    # ----------------------------------------------------------------------------------- spaces
    def action_space(self, params=None) -> spaces.Discrete:
        return spaces.Discrete(self.config.num_waypoints)

    def observation_space(self, params=None) -> spaces.Dict:
        obs = dict(self.env.observation_space().spaces)
        m = self.config.maps
        obs["gm"] = spaces.Box(0.0, 1.0, (m.gm_obs_size, m.gm_obs_size, 2), jnp.float32)
        obs["am"] = spaces.Box(0.0, float("inf"), (m.am_size, m.am_size, 1), jnp.float32)
        obs["action_map"] = spaces.Box(0.0, 1.0, (m.action_map_size, m.action_map_size, 1), jnp.float32)
        return spaces.Dict(obs)

    # ------------------------------------------------------------------------------------- maps
    def agent_cell(self, env_state: EnvState, params: WaypointParams) -> jnp.ndarray:
        """i32[2] the agent's lattice cell (u north, v east)."""
        return params.geometry.node_cell[env_state.scene_idx, env_state.agent_node]

    def update_maps(self, maps: M.MapState, env_state: EnvState, spectrogram: jnp.ndarray,
                    params: WaypointParams) -> M.MapState:
        """The maps after the agent sees the depth view of ``env_state`` and hears ``spectrogram``."""
        bank = params.env.bank
        depth = bank.depth[env_state.scene_idx, env_state.agent_node, env_state.heading]
        cell = self.agent_cell(env_state, params)
        ego = M.ego_map(depth, self.config.maps)
        maps = M.geometric_map_update(maps, ego, cell, env_state.heading, params.geometry.stride)
        return M.acoustic_map_update(maps, cell, M.acoustic_intensity(spectrogram), self.config.maps.am_encoding)

    def observe_maps(self, state: WaypointState, params: WaypointParams) -> dict:
        """The egocentric ``gm``, ``am`` and ``action_map`` of ``state``."""
        m, g = self.config.maps, params.geometry
        cell, h = self.agent_cell(state.env, params), state.env.heading
        return {
            "gm": M.egocentric_geometric_map(state.maps, cell, h, g.stride, m.gm_size, m.gm_pool),
            "am": M.egocentric_acoustic_map(state.maps, cell, h, m.am_size),
            "action_map": M.action_map(state.maps, cell, h, g.stride, m.action_map_size),
        }

    @staticmethod
    def action_mask(obs: dict) -> jnp.ndarray:
        """bool[..., 81] selectable waypoints of an observation (the centre, STOP, always is)."""
        am = obs["action_map"]
        return am.reshape(am.shape[:-3] + (-1,)) > 0

    # ------------------------------------------------------------------------------------ reset
    def reset(self, key: jax.Array, params: WaypointParams):
        return self.reset_from_draws(sample_draws(key), params)

    def reset_from_draws(self, draws: jnp.ndarray, params: WaypointParams):
        """(obs, state) of a new episode from f32[NUM_DRAWS] (``AVNavEnv.reset_from_draws``)."""
        es = self.env.reset_from_draws(draws, params.env)
        obs = self.env.observe(es, params.env)
        maps = self.update_maps(M.empty_maps(params.geometry), es, obs["spectrogram"], params)
        state = WaypointState(env=es, maps=maps)
        return {**obs, **self.observe_maps(state, params)}, state

    # ------------------------------------------------------------------------------------- step
    def step(self, key: jax.Array, state: WaypointState, action: jnp.ndarray, params: WaypointParams):
        return self.step_from_draws(sample_macro_draws(key, self.config.max_low_level_steps), state, action, params)

    def plan(self, maps: M.MapState, cell: jnp.ndarray, heading: jnp.ndarray, goal: jnp.ndarray,
             u: jnp.ndarray, stride: int):
        """One low-level action towards lattice cell ``goal`` i32[2] (``Planner.plan``).

        Returns:
          (action i32[], reachable bool[] (goal free and connected), next_heading i32[]: the heading
          of the first edge on the path, meaningful where reachable).
        """
        free = M.lattice_free(maps, stride)
        edges = M.lattice_edges(maps, stride)
        dist = M.bfs_distance(edges, free, goal, cell)
        big = free.size + 1
        here = dist[cell[0], cell[1]]
        reachable = free[goal[0], goal[1]] & (here < big)
        nbr = cell[None, :] + jnp.asarray(M.HEADING_DUV)  # [4,2]
        lu, lv = free.shape
        nd = dist[jnp.clip(nbr[:, 0], 0, lu - 1), jnp.clip(nbr[:, 1], 0, lv - 1)]
        on_path = edges[cell[0], cell[1]] & (nd == here - 1)
        nxt = jnp.argmax(on_path).astype(jnp.int32)  # lowest heading among the shortest paths
        turn = (nxt - heading) % NUM_HEADINGS
        behind = jnp.where(uniform_index(u, 2) == 0, LEFT, RIGHT)
        planned = jnp.select([turn == 0, turn == TURN_LEFT, turn == TURN_RIGHT], [FORWARD, LEFT, RIGHT], behind)
        # No path: the reference picks at random among the moves that the graph allows.
        ahead_open = edges[cell[0], cell[1], heading]
        fallback = jnp.where(ahead_open, jnp.array([FORWARD, LEFT, RIGHT])[uniform_index(u, 3)], behind)
        return jnp.where(reachable, planned, fallback).astype(jnp.int32), reachable, nxt

    def step_from_draws(self, draws: jnp.ndarray, state: WaypointState, action: jnp.ndarray,
                        params: WaypointParams):
        """One waypoint decision from uniforms f32[K, NUM_MACRO_DRAWS].

        Returns:
          (obs, state, reward f32[] summed over the low-level steps, done bool[], info): ``info`` is
          the last low-level step's (its episode measurements count low-level steps) plus
          ``num_low_level_steps`` i32[], ``reached_waypoint`` bool[] (reached, or the episode ended:
          the reference's ``reaching_waypoint``) and ``cant_reach_waypoint`` bool[].
        """
        cond, body, carry0 = self._macro_loop(draws, state, action, params)
        c = jax.lax.while_loop(cond, body, carry0)
        new_state = c["state"]
        info = dict(c["info"])
        info["num_low_level_steps"] = c["k"]  # a step found unreachable is not taken
        info["reached_waypoint"] = c["done"] | c["reached"]
        info["cant_reach_waypoint"] = c["cant"]
        obs = {**c["obs"], **self.observe_maps(new_state, params)}
        return obs, new_state, c["reward"], c["done"], info

    def trace_from_draws(self, draws: jnp.ndarray, state: WaypointState, action: jnp.ndarray,
                         params: WaypointParams) -> dict:
        """The low-level steps that ``step_from_draws`` takes with the same arguments, one row per k.

        The same loop body, run as a fixed K-step scan that leaves the carry unchanged once the
        macro action has ended (pictures of a waypoint agent's episode need its path, which the
        macro step's ``while_loop`` does not keep).

        Returns:
          dict of ``taken`` bool[K] (row k is a low-level step taken; the taken rows come first,
          ``info["num_low_level_steps"]`` of them), ``action`` i32[K] the low-level action, and
          ``agent_node``, ``heading``, ``target_node`` i32[K] where agent and target are after it
          (on the step that ends the episode: where it ended, before the env's reset).
        """
        cond, body, carry0 = self._macro_loop(draws, state, action, params)

        def scan_body(c, _):
            go = cond(c)
            n = jax.tree_util.tree_map(lambda a, b: jnp.where(go, a, b), body(c), c)
            es, info, done = n["state"].env, n["info"], n["done"]
            row = dict(taken=n["k"] > c["k"], action=n["action"],
                       agent_node=jnp.where(done, info["agent_final_node"], es.agent_node),
                       heading=jnp.where(done, info["agent_final_heading"], es.heading),
                       target_node=info["target_final_node"])
            return n, row

        _, rows = jax.lax.scan(scan_body, carry0, None, length=self.config.max_low_level_steps)
        return rows

    def _macro_loop(self, draws: jnp.ndarray, state: WaypointState, action: jnp.ndarray, params: WaypointParams):
        """(cond, body, carry0) of one macro action's loop over low-level steps (module docstring)."""
        env, cfg, geo = self.env, self.config, params.geometry
        action = jnp.asarray(action, jnp.int32)
        stop = action == cfg.stop_index
        goal = M.waypoint_cell(self.agent_cell(state.env, params), state.env.heading, action,
                               cfg.maps.action_map_size)
        obs_shape, _, _, _, info_shape = jax.eval_shape(env.step_from_draws, draws[0, :NUM_DRAWS], state.env,
                                                        jnp.int32(0), params.env)
        zeros = lambda tree: jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), tree)
        carry0 = dict(k=jnp.int32(0), state=state, obs=zeros(obs_shape), info=zeros(info_shape),
                      reward=jnp.float32(0.0), done=jnp.bool_(False), finished=jnp.bool_(False),
                      reached=jnp.bool_(False), cant=jnp.bool_(False), action=jnp.int32(-1))

        def cond(c):
            return (c["k"] < cfg.max_low_level_steps) & ~c["finished"]

        def body(c):
            st, k = c["state"], c["k"]
            cell = self.agent_cell(st.env, params)
            planned, reachable, nxt = self.plan(st.maps, cell, st.env.heading, goal, draws[k, PLAN_DRAW], geo.stride)
            cant = (k > 0) & ~reachable & ~stop
            a = jnp.where(stop, STOP, planned)
            obs, es, r, done, info = env.step_from_draws(draws[k, :NUM_DRAWS], st.env, a, params.env)
            collided = (a == FORWARD) & (es.agent_node == st.env.agent_node) & ~done
            # After a collision on a planned move the reference removes that edge, and maps nothing.
            cut = collided & reachable & ~stop
            blocked = st.maps.blocked.at[cell[0], cell[1], nxt].set(st.maps.blocked[cell[0], cell[1], nxt] | cut)
            far = cell + jnp.asarray(M.HEADING_DUV)[nxt]
            back = (nxt + TURN_BACK) % NUM_HEADINGS
            blocked = blocked.at[far[0], far[1], back].set(blocked[far[0], far[1], back] | cut, mode="drop")
            base = jax.tree_util.tree_map(lambda e, m: jnp.where(done, e, m), M.empty_maps(geo),
                                          st.maps.replace(blocked=blocked))
            seen = self.update_maps(base, es, obs["spectrogram"], params)
            maps = jax.tree_util.tree_map(lambda a_, b_: jnp.where(collided, a_, b_), base, seen)
            reached = ~done & jnp.all(self.agent_cell(es, params) == goal)
            new = dict(k=k + 1, state=WaypointState(env=es, maps=maps), obs=obs, info=info,
                       reward=c["reward"] + r, done=done, finished=done | reached, reached=reached, cant=cant,
                       action=a)
            # Unreachable from the second step on: the macro action ends before stepping.
            old = dict(c, finished=jnp.bool_(True), cant=jnp.bool_(True))
            return jax.tree_util.tree_map(lambda o, n: jnp.where(cant, o, n), old, new)

        return cond, body, carry0
