"""Training throughput of the paper-size network: env-steps/s of whole PPO updates.

The network is the paper's: 128x128 depth, 65x69x2 spectrogram, SoundSpaces CNNs, FSA fusion,
GRU 512; PPO with 150-step rollouts and 4 epochs. For each number of environments it prints one
JSON line with the median env-steps/s over timed updates, the compile time, the process's peak
memory, and the model-only bound measured in the same run: one batched forward pass over the
rollout's observations plus ``update_epochs`` forward+backward passes, without the environment
and without the rollout's step-by-step recurrence. ``loop_fraction`` is the bound's time over the
update's time.

    python experiments/bench_train.py                    # 5, 16, 64 envs
    python experiments/bench_train.py --envs 5 --steps 150 --repeats 3 --fusion concat
    python experiments/bench_train.py --envs 16 64 --host-devices 2   # data parallel over 2 cores
    python experiments/bench_train.py --envs 5 --scenes builtin       # placeholder audio, text maps
    python experiments/bench_train.py --envs 5 --encoder-chunk 0 50   # encoders in chunks, A/B

It runs unchanged on a GPU, where the absolute rate is the figure that counts.
"""

from __future__ import annotations

import argparse
import itertools
import json
import resource
import statistics
import sys
import time

if __name__ == "__main__":
    from host_devices import apply_host_devices_flag

    apply_host_devices_flag()  # before jax is imported

import jax

from fsaavn_jax.audio.tap_bank import procedural_audio_bank
from fsaavn_jax.envs import AVNavEnv, EnvConfig
from fsaavn_jax.models.policy import ActorCritic, apply_in_chunks
from fsaavn_jax.ppo import PPOConfig, make_train, policy_config_for, shard_runner
from fsaavn_jax.scenes import SceneBank, builtin_scenes


def peak_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024 if sys.platform != "darwin" else kb / 2**20


def timed(fn, *args, repeats: int):
    out = jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, nargs="+", default=[5, 16, 64], help="numbers of environments")
    ap.add_argument("--steps", type=int, default=150, help="rollout length (paper: 150)")
    ap.add_argument("--repeats", type=int, default=3, help="timed updates; the median is printed")
    ap.add_argument("--fusion", default="fsa", help="fusion (fsa, concat, emul, em, fsa2)")
    ap.add_argument("--modality", default="depth", help="depth, rgb, rgbd, blind")
    ap.add_argument("--image-size", type=int, default=128, help="side of the views")
    ap.add_argument("--hidden", type=int, default=512, help="GRU width")
    ap.add_argument("--host-devices", type=int, default=1, help="CPU devices (cores) to split the envs over")
    ap.add_argument("--scenes", default="procedural", choices=["procedural", "builtin"],
                    help="procedural: the Replica-like train scenes with rendered binaural audio (what training "
                         "uses); builtin: the text maps with placeholder audio (the session-1 figures)")
    ap.add_argument("--num-scenes", type=int, default=None, help="procedural scenes to load (default: all 9)")
    ap.add_argument("--encoder-chunk", type=int, nargs="+", default=[0],
                    help="PPOConfig.encoder_chunk values to compare in the same run (0: encoders in one pass)")
    args = ap.parse_args()

    if args.scenes == "builtin":
        bank, audio = SceneBank.stack(builtin_scenes("replica", image_size=args.image_size)), None
    else:
        bank, audio = procedural_audio_bank("replica", "train", "telephone", image_size=args.image_size,
                                            num_scenes=args.num_scenes)
    env = AVNavEnv(bank, EnvConfig(modality=args.modality, reward="soundspaces"))
    params = env.default_params.replace(audio=audio)
    policy = ActorCritic(policy_config_for(env, fusion=args.fusion, hidden_size=args.hidden))
    for n, chunk in itertools.product(args.envs, args.encoder_chunk):
        ppo = PPOConfig(num_envs=n, num_steps=args.steps, num_updates=1000, encoder_chunk=chunk)
        trainer = make_train(ppo, env, params, policy)
        runner = jax.jit(trainer.init)(jax.random.PRNGKey(0))
        if jax.device_count() > 1:
            if n % jax.device_count():
                continue
            runner = shard_runner(runner)
        t0 = time.perf_counter()
        compiled = trainer.chunk.lower(runner, 1).compile()
        compile_s = time.perf_counter() - t0
        update_s, (runner, _) = timed(compiled, runner, repeats=args.repeats)

        # The model-only bound on the same data: a batched forward over the rollout plus the
        # epochs' forward+backward passes (the encoders chunked as the loss runs them).
        *_, traj = jax.jit(trainer.rollout)(runner)
        p = runner.train_state.params
        h0 = runner.hidden

        def apply(p, h0, traj, chunk=0):
            if chunk:
                return apply_in_chunks(policy, {"params": p}, h0, (traj.obs, traj.first), chunk)
            return policy.apply({"params": p}, h0, (traj.obs, traj.first))

        def loss(p, h0, traj):
            _, logits, value = apply(p, h0, traj, chunk)
            return jax.nn.log_softmax(logits).mean() + value.mean()

        # The rollout is an argument, not a closure: captured arrays would become constants.
        @jax.jit
        def model_only(p, h0, traj):
            fwd = apply(p, h0, traj)[2].sum()

            # Each epoch's gradient feeds the next epoch's parameters, as in training, so that XLA
            # cannot merge the identical passes into one.
            def epoch(p, _):
                g = jax.grad(loss)(p, h0, traj)
                return jax.tree_util.tree_map(lambda a, b: a - 1e-6 * b, p, g), None

            p, _ = jax.lax.scan(epoch, p, None, length=ppo.update_epochs)
            return fwd + jax.tree_util.tree_leaves(p)[0].sum()

        bound_s, _ = timed(model_only, p, h0, traj, repeats=args.repeats)
        steps = n * args.steps
        print(json.dumps({
            "bench": "train",
            "num_envs": n,
            "rollout_steps": args.steps,
            "fusion": args.fusion,
            "modality": args.modality,
            "image_size": args.image_size,
            "hidden": args.hidden,
            "scenes": args.scenes,
            "encoder_chunk": chunk,
            "env_steps_per_s": round(steps / update_s, 1),
            "update_s": round(update_s, 2),
            "model_bound_steps_per_s": round(steps / bound_s, 1),
            "loop_fraction": round(bound_s / update_s, 3),
            "compile_s": round(compile_s, 1),
            "peak_rss_mb": round(peak_rss_mb()),
            "conv_impl": policy.config.conv_impl,
            "backend": jax.default_backend(),
            "devices": jax.device_count(),
            "jax": jax.__version__,
        }), flush=True)


if __name__ == "__main__":
    main()
