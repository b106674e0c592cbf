"""Plain numpy/Python twin of ``waypoint.WaypointEnv``, used to check it macro step by macro step.

The macro step is written as AV-WaN's ``MapNavEnv.step`` loop (``for step_count in
range(PREDICTION_INTERVAL)``: break when the waypoint became unreachable, plan, step, add the
reward, reset on done, else map and break on arrival), over ``reference.ReferenceEnv`` for the
low-level steps and ``reference_maps.TwinMaps`` for the maps and the graph. Given the same draws
(``waypoint.sample_macro_draws``) it must agree with the jitted wrapper.
"""

from __future__ import annotations

import numpy as np

from fsaavn_jax.conventions import FORWARD, LEFT, RIGHT, STOP
from fsaavn_jax.envs.avnav import NUM_DRAWS
from fsaavn_jax.envs.reference import ReferenceEnv, pick
from fsaavn_jax.envs.reference_maps import TwinMaps, heading_step, intensity_np, to_allocentric


class ReferenceWaypointEnv:
    """Numpy twin of ``WaypointEnv`` on unpadded scenes; ``env_kw`` go to ``ReferenceEnv``."""

    def __init__(self, scenes, params, config, **env_kw):
        self.ref = ReferenceEnv(scenes, params, **env_kw)
        self.scenes = scenes
        self.config = config
        m = config.maps
        grid = scenes[0].grid_size
        self.stride = int(round(grid / m.resolution))
        margin = max(m.action_map_size // 2, int(np.ceil(m.egomap_size / self.stride))) + 1
        self.cells = []
        need = np.zeros(2, int)
        for sc in scenes:
            k = np.round((sc.positions - sc.positions.min(0)) / grid).astype(int)
            cell = np.stack([k[:, 1], k[:, 0]], 1) + margin  # (north, east)
            self.cells.append(cell)
            need = np.maximum(need, cell.max(0) + margin + 1)
        self.lattice_shape = tuple(int(n) for n in need)

    def cell(self, st) -> tuple[int, int]:
        return tuple(int(c) for c in self.cells[st.scene_idx][st.agent_node])

    def _see(self, maps: TwinMaps, st, obs):
        depth = self.scenes[st.scene_idx].depth[st.agent_node, st.heading]
        maps.update(depth, self.cell(st), st.heading, intensity_np(obs["spectrogram"]))

    def observe(self, state) -> dict:
        st, maps, obs = state
        return {**obs, **maps.observation(self.cell(st), st.heading)}

    def reset(self, draws):
        obs, st = self.ref.reset(draws)
        maps = TwinMaps(self.lattice_shape, self.stride, self.config.maps)
        self._see(maps, st, obs)
        state = (st, maps, obs)
        return self.observe(state), state

    def _plan(self, maps: TwinMaps, here, heading, goal, u):
        """(action, next lattice point or None): ``Planner.plan`` with a deterministic tie rule."""
        hops = maps.hops_to(goal)
        if here in hops:
            nexts = [(h, q) for h, q in maps.neighbours(here) if hops.get(q) == hops[here] - 1]
            h, q = nexts[0]  # lowest heading first
            turn = (h - heading) % 4
            if turn == 0:
                return FORWARD, q
            if turn == 1:
                return LEFT, q
            if turn == 3:
                return RIGHT, q
            return pick(u, np.array([LEFT, RIGHT])), q
        du, dv = heading_step(heading)
        ahead = (here[0] + du, here[1] + dv)
        if maps.is_free(ahead) and maps.edge_open(here, ahead):
            return pick(u, np.array([FORWARD, LEFT, RIGHT])), None
        return pick(u, np.array([LEFT, RIGHT])), None

    def step(self, draws: np.ndarray, state, action: int):
        """Returns (obs, state, summed reward, done, info) like ``WaypointEnv.step_from_draws``."""
        st, maps, obs = state
        size = self.config.maps.action_map_size
        i, j = divmod(int(action), size)
        goal = to_allocentric(self.cell(st), st.heading, size // 2 - i, j - size // 2)
        stop = int(action) == size * size // 2
        total = np.float32(0.0)
        done = reached = cant = False
        info = None
        steps = 0
        for k in range(self.config.max_low_level_steps):
            here = self.cell(st)
            if k != 0 and here not in maps.hops_to(goal):
                cant = True
                break
            if stop:
                a, nxt = STOP, None
            else:
                a, nxt = self._plan(maps, here, st.heading, goal, draws[k, NUM_DRAWS])
            obs, new, r, done, info = self.ref.step(draws[k, :NUM_DRAWS], st, int(a))
            steps += 1
            total = np.float32(total + r)
            if done:
                maps = TwinMaps(self.lattice_shape, self.stride, self.config.maps)
                self._see(maps, new, obs)
                st = new
                break
            collided = a == FORWARD and new.agent_node == st.agent_node
            st = new
            if collided:
                if nxt is not None:
                    maps.removed.add(frozenset((here, nxt)))
                continue
            self._see(maps, st, obs)
            if self.cell(st) == goal:
                reached = True
                break
        info = dict(info, num_low_level_steps=steps, reached_waypoint=done or reached, cant_reach_waypoint=cant)
        state = (st, maps, obs)
        return self.observe(state), state, total, done, info
