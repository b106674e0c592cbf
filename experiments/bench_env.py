"""Environment-only throughput: the jitted env against its numpy twin, random actions.

For each number of environments it prints one JSON line with the median env-steps/s of the jitted
env (vmapped, ``lax.scan`` over steps, one compiled call per repeat) and of the numpy twin (a Python
loop, one env at a time), their ratio, and the compile time. The jitted run reads every observation
in full (a matrix product, like a policy's first layer), so that XLA cannot skip rendering it.

    python experiments/bench_env.py                       # 1, 64, 256, 1024 envs, replica scenes
    python experiments/bench_env.py --envs 256 --modality rgbd --family mp3d
    python experiments/bench_env.py --host-devices 2      # shard the envs over both CPU cores

Modes: "observed" reads every observation in full (a matrix product, like a policy's first layer);
"dynamics" leaves the observations unused, so XLA prunes their rendering and the figure is that of
the state transition alone (agent, target, reward, auto-reset).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

if __name__ == "__main__":
    from host_devices import apply_host_devices_flag

    apply_host_devices_flag()  # before jax is imported

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from fsaavn_jax.envs import AVNavEnv, EnvConfig, sample_draws
from fsaavn_jax.envs.avnav import MODALITIES
from fsaavn_jax.envs.reference import ReferenceEnv
from fsaavn_jax.scenes import SceneBank, builtin_scenes


def make_jax_runner(env: AVNavEnv, params, num_envs: int, num_steps: int, read_obs: bool = True):
    """A jitted ``run(key) -> checksum`` of ``num_steps`` vmapped steps of ``num_envs`` envs.

    The env axis is sharded over all devices (with ``--host-devices 2`` the two CPU cores each run
    half the environments); environments never communicate, so XLA needs no collectives.
    """
    mesh = jax.sharding.Mesh(np.array(jax.devices()), ("envs",))
    by_env = NamedSharding(mesh, PartitionSpec("envs"))

    @jax.jit
    def run(key):
        k0, k1, kw = jax.random.split(key, 3)
        keys = jax.lax.with_sharding_constraint(jax.random.split(k0, num_envs), by_env)
        obs, states = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
        # Every observation is read in full by a matrix product, as a policy's first layer reads it;
        # XLA cannot fuse a gather into a dot's operand, so the views are really materialised. (A
        # plain sum would be fused with the gather into a slow scalar loop and mislead.)
        probes = {k: jax.random.normal(jax.random.fold_in(kw, i), (v[0].size,)) for i, (k, v) in enumerate(obs.items())}

        def body(carry, k):
            states, checksum = carry
            ka, ks = jax.random.split(k)
            actions = jax.random.randint(ka, (num_envs,), 0, 4)
            keys = jax.lax.with_sharding_constraint(jax.random.split(ks, num_envs), by_env)
            obs, states, r, done, _ = jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, states, actions, params)
            if not read_obs:  # dynamics only: XLA prunes the unused observations
                return (states, checksum + r.sum()), None
            read = sum(jnp.sum(v.reshape(num_envs, -1).astype(jnp.float32) @ probes[name]) for name, v in obs.items())
            return (states, checksum + r.sum() + read), None

        (states, checksum), _ = jax.lax.scan(body, (states, jnp.float32(0)), jax.random.split(k1, num_steps))
        return checksum

    return run


def bench_jax(env, params, num_envs, num_steps, repeats, read_obs):
    run = make_jax_runner(env, params, num_envs, num_steps, read_obs)
    t0 = time.perf_counter()
    jax.block_until_ready(run(jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - t0
    rates = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(jax.random.PRNGKey(i + 1)))
        rates.append(num_envs * num_steps / (time.perf_counter() - t0))
    return statistics.median(rates), compile_s


def bench_twin(scenes, params, modality, total_steps, repeats):
    ref = ReferenceEnv(scenes, params, modality=modality)
    rng = np.random.default_rng(0)
    draws = np.asarray(jax.vmap(sample_draws)(jax.random.split(jax.random.PRNGKey(0), total_steps + 1)))
    actions = rng.integers(0, 4, size=total_steps)
    rates = []
    for _ in range(repeats):
        _, st = ref.reset(draws[-1])
        t0 = time.perf_counter()
        for i in range(total_steps):
            _, st, *_ = ref.step(draws[i], st, int(actions[i]))
        rates.append(total_steps / (time.perf_counter() - t0))
    return statistics.median(rates)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 64, 256, 1024], help="numbers of environments")
    ap.add_argument("--steps", type=int, default=200, help="steps per compiled call")
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats; the median is printed")
    ap.add_argument("--twin-steps", type=int, default=3000, help="steps timed per twin repeat")
    ap.add_argument("--family", default="replica", choices=["replica", "mp3d"], help="built-in scene family")
    ap.add_argument("--modality", default="depth", choices=MODALITIES, help="observation set")
    ap.add_argument("--image-size", type=int, default=128, help="side of the egocentric views")
    ap.add_argument("--host-devices", type=int, default=1, help="CPU devices to shard the envs over (cores)")
    ap.add_argument("--modes", nargs="+", default=["observed", "dynamics"], choices=["observed", "dynamics"],
                    help="observed: every observation is read in full; dynamics: observations unused (pruned)")
    args = ap.parse_args()

    scenes = builtin_scenes(args.family, image_size=args.image_size)
    env = AVNavEnv(SceneBank.stack(scenes), EnvConfig(modality=args.modality))
    params = env.default_params
    twin = bench_twin(scenes, params, args.modality, args.twin_steps, args.repeats)
    for n, mode in ((n, m) for n in args.envs for m in args.modes):
        if n % jax.device_count():
            continue
        steps = args.steps
        rate, compile_s = bench_jax(env, params, n, steps, args.repeats, mode == "observed")
        print(json.dumps({
            "bench": "env",
            "mode": mode,
            "num_envs": n,
            "family": args.family,
            "modality": args.modality,
            "image_size": args.image_size,
            "steps_per_call": steps,
            "jax_steps_per_s": round(rate, 1),
            "twin_steps_per_s": round(twin, 1),
            "speedup": round(rate / twin, 1),
            "compile_s": round(compile_s, 2),
            "backend": jax.default_backend(),
            "devices": jax.device_count(),
            "jax": jax.__version__,
            "machine": platform.machine(),
        }), flush=True)


if __name__ == "__main__":
    main()
