"""The waypoint wrapper (envs/waypoint.py): agreement with its numpy twin macro step by macro step,
the macro-action rules on a scripted corridor, episode length in low-level steps, jit/vmap/one trace."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax.envs import MEASUREMENTS, AVNavEnv, EnvConfig, sample_draws
from fsaavn_jax.envs.avnav import DRAW_MOVE, NUM_DRAWS
from fsaavn_jax.envs import maps as M
from fsaavn_jax.envs.maps import MapConfig
from fsaavn_jax.envs.reference_waypoint import ReferenceWaypointEnv
from fsaavn_jax.envs.waypoint import NUM_MACRO_DRAWS, WaypointConfig, WaypointEnv, WaypointState, sample_macro_draws
from fsaavn_jax.scenes import SceneBank, builtin_scenes, from_ascii

IMG = 16
CONFIG = WaypointConfig(maps=MapConfig(gm_size=24))


@pytest.fixture(scope="module")
def replica():
    return builtin_scenes("replica", image_size=IMG)


@pytest.fixture(scope="module")
def batched(replica):
    """A vmapped, jitted macro step that may be traced once in this module."""
    env = AVNavEnv(SceneBank.stack(replica, max_nodes=128), EnvConfig(modality="depth", reward="paper"))
    wenv = WaypointEnv(env, CONFIG)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def step(draws, state, action, params):
        return jax.vmap(wenv.step_from_draws, in_axes=(0, 0, 0, None))(draws, state, action, params)

    reset = jax.jit(jax.vmap(wenv.reset_from_draws, in_axes=(0, None)))
    return wenv, step, reset


def test_jitted_wrapper_agrees_with_numpy_twin(replica, batched):
    wenv, step, reset = batched
    params = wenv.default_params
    params = params.replace(env=params.env.replace(max_steps=60))  # truncations end episodes too
    e, t = 3, 24
    rng = np.random.default_rng(0)
    init = np.asarray(jax.vmap(sample_draws)(jax.random.split(jax.random.PRNGKey(0), e)))
    obs, state = jax.device_get(reset(jnp.asarray(init), params))
    twin = ReferenceWaypointEnv(replica, params.env, CONFIG, modality="depth", reward="paper")
    tstates, tobs = [], []
    for j in range(e):
        o, s = twin.reset(init[j])
        tobs.append(o), tstates.append(s)
    for k in ("gm", "am", "action_map", "depth"):
        for j in range(e):
            np.testing.assert_allclose(obs[k][j], tobs[j][k], rtol=1e-6, err_msg=f"reset {k}")
    episode_steps = np.zeros(e, int)
    episode_reward = np.zeros(e)
    finished = cants = reached = 0
    for i in range(t):
        mask = np.asarray(wenv.action_mask(obs))
        assert mask[:, CONFIG.stop_index].all()
        actions = np.array([rng.choice(np.flatnonzero(m)) if rng.random() > 0.04 else CONFIG.stop_index for m in mask])
        draws = np.asarray(jax.vmap(sample_macro_draws, in_axes=(0, None))(
            jax.random.split(jax.random.PRNGKey(i + 1), e), CONFIG.max_low_level_steps))
        obs, state, r, done, info = jax.device_get(step(jnp.asarray(draws), state, jnp.asarray(actions), params))
        for j in range(e):
            where = f"macro {i} env {j}"
            o, s, tr, td, tinfo = twin.step(draws[j], tstates[j], int(actions[j]))
            tstates[j] = s
            st, maps, _ = s
            assert st.agent_node == state.env.agent_node[j], where
            assert st.heading == state.env.heading[j], where
            assert st.target_node == state.env.target_node[j], where
            assert st.target_goal == state.env.target_goal[j], where
            assert st.step_count == state.env.step_count[j], where
            assert td == done[j], where
            assert tr == r[j], where  # float32 sums in the same order
            for key in ("num_low_level_steps", "reached_waypoint", "cant_reach_waypoint"):
                assert tinfo[key] == info[key][j], f"{where} {key}"
            np.testing.assert_array_equal(maps.obstacle, state.maps.obstacle[j], err_msg=where)
            np.testing.assert_array_equal(maps.explored, state.maps.explored[j], err_msg=where)
            np.testing.assert_allclose(maps.acoustic, state.maps.acoustic[j], rtol=1e-5, err_msg=where)
            for key in ("gm", "am", "action_map", "depth", "spectrogram"):
                np.testing.assert_allclose(obs[key][j], o[key], rtol=1e-5, atol=1e-7, err_msg=f"{where} {key}")
            # Episode length counts low-level steps: the measurements add up over the macro steps.
            episode_steps[j] += info["num_low_level_steps"][j]
            episode_reward[j] += r[j]
            cants += bool(info["cant_reach_waypoint"][j])
            reached += bool(info["reached_waypoint"][j] and not done[j])
            if done[j]:
                finished += 1
                for m in MEASUREMENTS:
                    assert tinfo[m] == pytest.approx(info[m][j], rel=1e-6), f"{where} {m}"
                assert info["num_actions"][j] == episode_steps[j], where
                assert info["episode_return"][j] == pytest.approx(episode_reward[j], abs=1e-4), where
                episode_steps[j], episode_reward[j] = 0, 0.0
    # The comparison covered whole episodes, waypoints reached and dropped. (No planned move collides
    # here: the placeholder walls are always mapped from the pose that faces them; the collision rule
    # is tested on the corridor.)
    assert finished >= 3 and cants > 0 and reached > 0, (finished, cants, reached)


def test_compiles_once_under_vmap_and_a_scene_swap(replica, batched):
    wenv, step, reset = batched
    params = wenv.default_params
    swapped = wenv.params_for(AVNavEnv.swap_scenes(params.env, SceneBank.stack(replica[::-1], max_nodes=128)))
    e = 3  # the batch size of the agreement test: one shape, one trace
    for p in (params, swapped):
        obs, state = reset(jax.vmap(sample_draws)(jax.random.split(jax.random.PRNGKey(3), e)), p)
        draws = jax.vmap(sample_macro_draws, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(4), e), 10)
        obs, state, r, done, info = step(draws, state, jnp.array([22, 31, 40]), p)
        assert obs["gm"].shape == (e, 24, 24, 2) and obs["am"].shape == (e, 20, 20, 1)
        assert obs["action_map"].shape == (e, 9, 9, 1) and r.shape == done.shape == (e,)
    space = wenv.observation_space()
    assert space.contains(jax.tree_util.tree_map(lambda x: np.asarray(x[0]), obs))
    assert wenv.action_space().contains(np.int32(80)) and not wenv.action_space().contains(np.int32(81))


def test_trace_lists_the_low_level_steps_of_the_macro_step(replica):
    """``trace_from_draws`` (for ``evaluate --render``) lists exactly the steps ``step_from_draws``
    takes: as many as it counts, first; and their actions, replayed through the step-level env with
    the macro step's draws, pass through the traced positions to the macro step's own end state."""
    env = AVNavEnv(SceneBank.stack(replica, max_nodes=128), EnvConfig(modality="depth", reward="paper"))
    wenv = WaypointEnv(env, CONFIG)
    params = wenv.default_params
    params = params.replace(env=params.env.replace(max_steps=30))  # an episode ends inside a macro step
    step, trace = jax.jit(wenv.step_from_draws), jax.jit(wenv.trace_from_draws)
    low = jax.jit(env.step_from_draws)
    rng = np.random.default_rng(1)
    obs, state = jax.jit(wenv.reset_from_draws)(sample_draws(jax.random.PRNGKey(5)), params)
    ends = steps = 0
    for i in range(12):
        mask = np.asarray(wenv.action_mask(obs))
        action = jnp.int32(rng.choice(np.flatnonzero(mask)))
        draws = sample_macro_draws(jax.random.PRNGKey(100 + i), CONFIG.max_low_level_steps)
        rows = jax.device_get(trace(draws, state, action, params))
        obs, new, _, done, info = jax.device_get(step(draws, state, action, params))
        n = int(info["num_low_level_steps"])
        np.testing.assert_array_equal(rows["taken"], np.arange(CONFIG.max_low_level_steps) < n)
        es = state.env
        for k in range(n):
            _, es, _, d, inf = low(draws[k, :NUM_DRAWS], es, jnp.int32(rows["action"][k]), params.env)
            seen = (inf["agent_final_node"], inf["agent_final_heading"]) if d else (es.agent_node, es.heading)
            assert (int(rows["agent_node"][k]), int(rows["heading"][k])) == tuple(map(int, seen)), (i, k)
            assert int(rows["target_node"][k]) == int(inf["target_final_node"]), (i, k)
            assert bool(d) == (k == n - 1 and bool(done)), (i, k)
        for f in ("agent_node", "heading", "target_node", "step_count"):
            assert int(getattr(es, f)) == int(getattr(new.env, f)), (i, f)
        ends += bool(done)
        steps += n
        state = new
    assert ends >= 1 and steps > 12, (ends, steps)  # an episode ended, and waypoints took several steps


# ------------------------------------------------------------------------------ scripted corridor
CORRIDOR = "#########\n#.......#\n#########"  # nodes 0..6 from west to east, 0.5 m grid


@pytest.fixture(scope="module")
def corridor():
    scene = from_ascii(CORRIDOR, grid_size=0.5, image_size=8)
    env = AVNavEnv(SceneBank.stack([scene]), EnvConfig(reward="paper"))
    cfg = WaypointConfig(maps=MapConfig(gm_size=24), max_low_level_steps=3)
    wenv = WaypointEnv(env, cfg)
    params = wenv.default_params.replace(env=wenv.default_params.env.replace(p_move=0.0))
    step = jax.jit(wenv.step_from_draws)
    twin = ReferenceWaypointEnv([scene], params.env, cfg)

    @jax.jit
    def start(agent, heading, target):
        """A state with the agent at ``agent`` facing ``heading``, a static target, maps of the first view."""
        es = env.reset_from_draws(jnp.zeros(NUM_DRAWS), params.env)
        es = es.replace(agent_node=jnp.int32(agent), heading=jnp.int32(heading), start_node=jnp.int32(agent),
                        start_heading=jnp.int32(heading), target_node=jnp.int32(target), target_static=jnp.bool_(True))
        spec = env.observe(es, params.env)["spectrogram"]
        return WaypointState(env=es, maps=wenv.update_maps(M.empty_maps(params.geometry), es, spec, params))

    return wenv, params, step, start, twin, scene


def macro(corridor, state, action, u=0.5):
    wenv, params, step, *_ = corridor
    draws = jnp.full((wenv.config.max_low_level_steps, NUM_MACRO_DRAWS), u, jnp.float32).at[:, DRAW_MOVE].set(0.99)
    return jax.device_get(step(draws, state, jnp.int32(action), params))


def test_waypoint_reached_rewards_summed_and_step_cap(corridor):
    wenv, params, step, start, twin, scene = corridor
    s0 = start(0, 0, 6)  # node 0 facing east, target at the far end
    # Two cells ahead: row 4 - 2 = 2, column 4 -> index 22. Two FORWARDs, each -0.01 + 0.25.
    obs, s, r, done, info = macro(corridor, s0, 22)
    assert int(s.env.agent_node) == 2 and int(info["num_low_level_steps"]) == 2
    assert bool(info["reached_waypoint"]) and not bool(done) and not bool(info["cant_reach_waypoint"])
    assert float(r) == pytest.approx(2 * 0.24) and int(s.env.step_count) == 2
    # Four ahead (index 4): the step cap of 3 ends the macro action on the way.
    obs, s, r, done, info = macro(corridor, s0, 4)
    assert int(s.env.agent_node) == 3 and int(info["num_low_level_steps"]) == 3
    assert not bool(info["reached_waypoint"]) and float(r) == pytest.approx(3 * 0.24)
    # One cell behind (row 5, column 4 -> 49) lies past the west wall, unmapped, so free to the
    # planner: it lies behind, a random turn (draw 0.5 -> RIGHT, south); the south view maps the
    # south wall, the west edge stays open: RIGHT again (west); the west view maps the flat west wall
    # across +-1.5 m, cutting the west lattice column for 3 rows either way, and the way round the
    # north starts with a RIGHT turn (north). Three turns, the cap, the agent still on node 0.
    obs, s, r, done, info = macro(corridor, s0, 49)
    assert int(s.env.heading) == 1 and int(s.env.agent_node) == 0 and int(info["num_low_level_steps"]) == 3
    assert not bool(info["cant_reach_waypoint"]) and not bool(info["reached_waypoint"])
    assert float(r) == pytest.approx(3 * -0.01)


def test_stop_on_own_cell(corridor):
    wenv, params, step, start, twin, scene = corridor
    obs, s, r, done, info = macro(corridor, start(3, 1, 3), wenv.config.stop_index)
    assert bool(done) and bool(info["success"]) and int(info["num_low_level_steps"]) == 1
    assert int(info["num_actions"]) == 1 and float(r) == pytest.approx(10.0 - 0.01)
    obs, s, r, done, info = macro(corridor, start(3, 1, 5), wenv.config.stop_index)
    assert bool(done) and not bool(info["success"]) and float(r) == pytest.approx(-0.01)
    # The next episode's maps start afresh from its first view.
    assert int(s.env.step_count) == 0 and float(np.abs(s.maps.acoustic).sum()) > 0
    assert np.count_nonzero(s.maps.acoustic) == 1


def test_masked_cell_is_never_reached(corridor):
    """An obstacle on the grid point one cell ahead: the action map masks it, and a macro action
    that picks it anyway takes one random move and gives up (the reference asserts instead)."""
    wenv, params, step, start, twin, scene = corridor
    s0 = start(2, 0, 6)
    stride = params.geometry.stride
    u, v = (np.asarray(params.geometry.node_cell[0, 3]) * stride).tolist()
    obstacle = np.asarray(s0.maps.obstacle).copy()
    obstacle[u, v] = True
    s0 = s0.replace(maps=s0.maps.replace(obstacle=jnp.asarray(obstacle)))
    mask = np.asarray(jax.jit(lambda st: wenv.action_mask(wenv.observe_maps(st, params)))(s0))
    assert not mask[3 * 9 + 4] and mask.sum() == 80
    # No path at k = 0: the edge ahead is closed (its run ends on the obstacle), so a random turn
    # (draw 0 -> LEFT, north); at k = 1 the waypoint is still unreachable and the macro action ends.
    obs, s, r, done, info = macro(corridor, s0, 3 * 9 + 4, u=0.0)
    assert int(info["num_low_level_steps"]) == 1 and bool(info["cant_reach_waypoint"])
    assert int(s.env.agent_node) == 2 and int(s.env.heading) == 1 and float(r) == pytest.approx(-0.01)


def test_collision_removes_the_planned_edge(corridor):
    """With nothing mapped, a waypoint past the east wall looks free: the planned FORWARD collides,
    the edge is removed for the rest of the episode (both directions), and that step maps nothing."""
    wenv, params, step, start, twin, scene = corridor
    s0 = start(6, 0, 0)
    s0 = s0.replace(maps=M.empty_maps(params.geometry))
    cell = np.asarray(params.geometry.node_cell[0, 6])
    obs, s, r, done, info = macro(corridor, s0, 3 * 9 + 4)
    blocked = np.asarray(s.maps.blocked)
    assert blocked[cell[0], cell[1], 0] and blocked[cell[0], cell[1] + 1, 2]
    assert blocked.sum() == 2 and int(s.env.step_count) == int(info["num_low_level_steps"]) >= 2
    # Reaching the same cell again in a fresh episode: the removal does not survive the reset.
    obs, s2, *_ = macro(corridor, s, wenv.config.stop_index)
    assert not np.asarray(s2.maps.blocked).any()
