"""Where a waypoint agent's (AV-WaN, CMHM) env time goes: its parts, timed one by one.

Each part runs vmapped over ``--envs`` envs from states reached by random decisions, jitted, and
``lax.scan``-ed ``--calls`` times per timed call (so dispatch does not count); the medians of
``--repeats`` calls are printed in ms per vmapped call, one JSON line per part:

* ``low_level_step``: one ``AVNavEnv.step`` (depth view, spectrogram, target move, reward);
* ``plan``: one planner call (the lattice graph from the map, BFS to the waypoint, the action), and
  ``bfs``: its breadth-first search with the graph's construction;
* ``update_maps``: the depth projection and the geometric and acoustic map updates;
* ``observe_maps``: the egocentric geometric, acoustic and action-map crops;
* ``macro_step``: one whole waypoint decision (up to 10 low-level steps of the three above),
  and ``low_level_steps_per_macro``: how many it took on average (the vmapped ``while_loop``
  runs until every env's decision has ended, so the slowest env sets the count).

    python experiments/bench_waypoint.py                      # AV-WaN, cpu protocol's scenes, rendered audio
    python experiments/bench_waypoint.py --agent cmhm --audio table
    python experiments/bench_waypoint.py --audio table --gm-pool 2 --parts macro_step --ppo   # the cpu protocol's
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import jax.numpy as jnp

from runtime_flags import describe

from fsaavn_jax.envs import maps as M
from fsaavn_jax.envs.avnav import sample_draws
from fsaavn_jax.envs.waypoint import WaypointState, sample_macro_draws
from fsaavn_jax.runs import build_env, resolve
from fsaavn_jax.train import parse_args


PARTS = ["low_level_step", "plan", "bfs", "update_maps", "observe_maps", "macro_step", "macro_scan", "macro_masked_scan"]


def timed(fn, *args, repeats: int) -> tuple[float, float]:
    """(compile s, median s of ``repeats`` calls) of a jitted ``fn``."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return compile_s, statistics.median(ts)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", default="avwan", choices=["avwan", "cmhm"], help="waypoint agent")
    ap.add_argument("--audio", default="render", choices=["render", "table"], help="training audio source")
    ap.add_argument("--gm-pool", type=int, default=1, help="the policy's geometric map pooled p x p (the cpu protocol's 2)")
    ap.add_argument("--envs", type=int, default=16, help="vmapped envs (the cpu protocol's 16)")
    ap.add_argument("--image-size", type=int, default=64, help="side of the depth view (the cpu protocol's 64)")
    ap.add_argument("--calls", type=int, default=10, help="scanned calls per timed call")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per part; the median is printed")
    ap.add_argument("--warm-decisions", type=int, default=20, help="random decisions before timing (maps fill)")
    ap.add_argument("--parts", nargs="+", default=PARTS, choices=PARTS, help="which parts to time")
    ap.add_argument("--ppo", action="store_true", help="also time the PPO update and its rollout (minutes)")
    args = ap.parse_args(argv)

    config = resolve(parse_args(["--preset", "paper", "--scenes", "procedural", "--env", "replica",
                                 "--num-steps", "150", "--num-minibatches", "4", "--hidden-size", "512",
                                 "--agent", args.agent, "--audio", args.audio, "--image-size",
                                 str(args.image_size), "--table-dtype", "float16", "--num-envs", str(args.envs),
                                 "--gm-pool", str(args.gm_pool)]))
    print(json.dumps(describe()), flush=True)  # the XLA flags and allocator settings in force
    env, params, where = build_env(config)
    wenv = env.waypoint
    n = args.envs
    print(json.dumps({"agent": args.agent, "audio": args.audio, "envs": n, "gm_pool": args.gm_pool, "where": where,
                      "machine": platform.processor() or platform.machine(), "jax": jax.__version__}))

    keys = jax.random.split(jax.random.PRNGKey(0), n)
    _, state = jax.vmap(wenv.reset, in_axes=(0, None))(keys, params)
    num_waypoints = wenv.config.num_waypoints

    @jax.jit
    def warm(state, key):
        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.randint(ka, (n,), 0, num_waypoints)
            _, s, _, _, _ = jax.vmap(wenv.step, in_axes=(0, 0, 0, None))(jax.random.split(ks, n), s, a, params)
            return s, None
        return jax.lax.scan(body, state, jax.random.split(key, args.warm_decisions))[0]

    state = warm(state, jax.random.PRNGKey(1))
    es, maps = state.env, state.maps
    cells = jax.vmap(wenv.agent_cell, in_axes=(0, None))(es, params)
    obs = jax.vmap(wenv.env.observe, in_axes=(0, None))(es, params.env)
    stride = params.geometry.stride
    calls = args.calls

    def scanned(one):
        """jit(f(key) -> checksum) of ``calls`` calls of ``one(key_i)``, each result reduced to a scalar."""
        @jax.jit
        def run(key):
            def body(acc, k):
                out = one(k)
                return acc + sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree_util.tree_leaves(out)), None
            return jax.lax.scan(body, jnp.float32(0), jax.random.split(key, calls))[0]
        return run

    def low_level_step(k):
        d = jax.vmap(sample_draws)(jax.random.split(k, n))
        a = jax.random.randint(k, (n,), 0, 4)
        return jax.vmap(wenv.env.step_from_draws, in_axes=(0, 0, 0, None))(d, es, a, params.env)[:4]

    def plan(k):
        # A random waypoint per call, so that XLA cannot hoist the search out of the scan.
        u = jax.random.uniform(k, (n,))
        idx = jax.random.randint(k, (n,), 0, num_waypoints)
        goals = jax.vmap(M.waypoint_cell, in_axes=(0, 0, 0, None))(cells, es.heading, idx, wenv.config.maps.action_map_size)
        return jax.vmap(lambda m, c, h, g, u_: wenv.plan(m, c, h, g, u_, stride))(maps, cells, es.heading, goals, u)

    def bfs(k):
        """The breadth-first search alone, on the graph of the current maps (``plan`` without the rest)."""
        idx = jax.random.randint(k, (n,), 0, num_waypoints)
        goals = jax.vmap(M.waypoint_cell, in_axes=(0, 0, 0, None))(cells, es.heading, idx, wenv.config.maps.action_map_size)
        free = jax.vmap(M.lattice_free, in_axes=(0, None))(maps, stride)
        edges = jax.vmap(M.lattice_edges, in_axes=(0, None))(maps, stride)
        return jax.vmap(M.bfs_distance)(edges, free, goals, cells)

    def update_maps(k):
        # A random heading and a scaled spectrogram per call: nothing can be hoisted.
        spec = obs["spectrogram"] * jax.random.uniform(k)
        s = es.replace(heading=(es.heading + jax.random.randint(k, (), 0, 4)) % 4)
        return jax.vmap(wenv.update_maps, in_axes=(0, 0, 0, None))(maps, s, spec, params)

    def observe_maps(k):
        s = WaypointState(env=es.replace(heading=(es.heading + jax.random.randint(k, (), 0, 4)) % 4), maps=maps)
        return jax.vmap(wenv.observe_maps, in_axes=(0, None))(s, params)

    def decision(k):
        """(draws f32[n,K,D], waypoint i32[n]) of one random decision per env."""
        ka, kd = jax.random.split(k)
        a = jax.random.randint(ka, (n,), 0, num_waypoints)
        d = jax.vmap(lambda kk: sample_macro_draws(kk, wenv.config.max_low_level_steps))(jax.random.split(kd, n))
        return d, a

    def macro_step(k):
        d, a = decision(k)
        obs_, s, r, done, info = jax.vmap(wenv.step_from_draws, in_axes=(0, 0, 0, None))(d, state, a, params)
        return (obs_, r, done, jnp.max(info["num_low_level_steps"]).astype(jnp.float32))

    def macro_scan(k):
        """The same decision as a fixed 10-step ``lax.scan`` (``trace_from_draws``), to compare loops."""
        d, a = decision(k)
        return jax.vmap(wenv.trace_from_draws, in_axes=(0, 0, 0, None))(d, state, a, params)

    def macro_masked_scan(k):
        """The decision's loop as a fixed K-step scan whose steps after the end leave the carry as it is."""
        d, a = decision(k)

        def one(d_, s_, a_):
            cond, body, carry0 = wenv._macro_loop(d_, s_, a_, params)
            def sb(c, _):
                go = cond(c)
                return jax.tree_util.tree_map(lambda x, y: jnp.where(go, x, y), body(c), c), None
            c = jax.lax.scan(sb, carry0, None, length=wenv.config.max_low_level_steps)[0]
            return c["obs"], c["reward"], c["done"]
        return jax.vmap(one)(d, state, a)

    key = jax.random.PRNGKey(2)
    results = {}
    parts = set(args.parts)
    for name, one in [("low_level_step", low_level_step), ("plan", plan), ("bfs", bfs), ("update_maps", update_maps),
                      ("observe_maps", observe_maps), ("macro_step", macro_step),
                      ("macro_scan", macro_scan), ("macro_masked_scan", macro_masked_scan)]:
        if name not in parts:
            continue
        c, t = timed(scanned(one), key, repeats=args.repeats)
        results[name] = 1e3 * t / calls
        print(json.dumps({"part": name, "ms_per_vmapped_call": round(results[name], 3), "compile_s": round(c, 1)}),
              flush=True)

    @jax.jit
    def loop_len(key):
        def body(acc, k):
            return acc + macro_step(k)[3], None
        return jax.lax.scan(body, jnp.float32(0), jax.random.split(key, calls))[0] / calls

    print(json.dumps({"low_level_steps_per_macro": round(float(loop_len(key)), 2)}))
    if args.ppo:
        ppo_parts(config, env, params, args.repeats)


def ppo_parts(config, env, params, repeats: int) -> None:
    """The cpu protocol's PPO update (16 envs x 150 decisions, 4 epochs x 4 minibatches) and its
    rollout alone, in s per call; the difference is the learning (forward + backward passes)."""
    from fsaavn_jax.ppo import make_train
    from fsaavn_jax.runs import make_policy, ppo_config

    trainer = make_train(ppo_config(config), env, params, make_policy(env, config))
    runner = jax.jit(trainer.init)(jax.random.PRNGKey(3))
    for name, fn in [("rollout", jax.jit(trainer.rollout)), ("update", jax.jit(trainer.update))]:
        c, t = timed(fn, runner, repeats=repeats)
        print(json.dumps({"part": name, "s_per_call": round(t, 2), "compile_s": round(c, 1),
                          "decisions": config.num_envs * config.num_steps}), flush=True)


if __name__ == "__main__":
    main()
