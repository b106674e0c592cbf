"""``python -m fsaavn_jax.models --summary`` / ``--bench``.

--summary: layer and parameter counts of every (fusion, encoder, modality, env) combination,
computed with ``jax.eval_shape`` (nothing is run).

--bench: forward and forward+backward samples/s of the policy on one observation step
([T=1, B] inputs; the GRU does one step) for the chosen fusions/encoders/batch sizes, native conv
against im2col, on the current backend.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time

import jax
import jax.numpy as jnp

from .encoders import MODALITIES, resolve_conv_impl
from .fusion import FUSIONS
from .policy import ENCODERS, ENV_AUDIO_SHAPES, PolicyConfig, make_policy, summarize


def print_summary(fusions, encoders, modalities, envs) -> None:
    print(f"{'fusion':7s} {'encoder':10s} {'modality':8s} {'env':8s} {'params':>10s} {'layers':>6s}  "
          "parts (params/layers)")
    for fusion, encoder, modality, env in itertools.product(fusions, encoders, modalities, envs):
        cfg = PolicyConfig(fusion, encoder, modality, ENV_AUDIO_SHAPES[env])
        s = summarize(cfg)
        parts = ", ".join(f"{k}={p}/{n}" for k, (p, n) in sorted(s["parts"].items()))
        print(f"{fusion:7s} {encoder:10s} {modality:8s} {env:8s} {s['params']:10d} {s['layers']:6d}  "
              f"{parts}")


def _random_obs(cfg: PolicyConfig, b: int, key):
    k1, k2, k3 = jax.random.split(key, 3)
    h, w = cfg.visual_shape
    obs = {"spectrogram": jax.random.uniform(k1, (1, b) + cfg.audio_shape)}
    if cfg.modality in ("depth", "rgbd"):
        obs["depth"] = jax.random.uniform(k2, (1, b, h, w, 1))
    if cfg.modality in ("rgb", "rgbd"):
        obs["rgb"] = jax.random.randint(k3, (1, b, h, w, 3), 0, 256).astype(jnp.uint8)
    return obs


def _timed(fn, args, repeats):
    """Median seconds of ``repeats`` calls, after one compiling call."""
    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_fsa(batches, repeats) -> None:
    """The FSA module alone: direct O(N^2) against the moment (Taylor) form, N = 1024."""
    from .fusion import FSA

    print(f"{'FSA impl':9s} {'B':>5s} {'fwd/s':>9s} {'fwd+bwd/s':>10s}")
    for b, impl in itertools.product(batches, ("direct", "taylor")):
        k1, k2 = jax.random.split(jax.random.key(0))
        a = jax.nn.relu(jax.random.normal(k1, (b, 512)))
        v = jax.nn.relu(jax.random.normal(k2, (b, 512)))
        m = FSA(impl=impl)
        p = m.init(jax.random.key(1), a, v)
        fwd = jax.jit(m.apply)
        bwd = jax.jit(jax.grad(lambda p, a, v: jnp.sum(m.apply(p, a, v) ** 2)))
        tf, tb = _timed(fwd, (p, a, v), repeats), _timed(bwd, (p, a, v), repeats)
        print(f"{impl:9s} {b:5d} {b / tf:9.1f} {b / tb:10.1f}", flush=True)


def bench_one(fusion, encoder, modality, env, batch, impl, repeats=3, fsa_impl="taylor", image_size=128,
              **sizes):
    """Return (forward samples/s, forward+backward samples/s) on ``image_size``-px views; ``sizes``:
    the encoders' own input sides (PolicyConfig's capsule_size, vit_size)."""
    policy = make_policy(fusion, encoder, modality, env, conv_impl=impl, fsa_impl=fsa_impl,
                         visual_shape=(image_size, image_size), **sizes)
    cfg = policy.config
    key = jax.random.key(0)
    obs = _random_obs(cfg, batch, key)
    done = jnp.zeros((1, batch), bool)
    params = jax.jit(policy.init)(
        key, policy.initialize_carry(1, cfg.hidden_size), (_random_obs(cfg, 1, key), done[:, :1])
    )
    h0 = policy.initialize_carry(batch, cfg.hidden_size)

    fwd = jax.jit(lambda p, o: policy.apply(p, h0, (o, done)))

    def loss(p, o):
        _, logits, value = policy.apply(p, h0, (o, done))
        return jnp.mean(jax.nn.logsumexp(logits, -1)) + jnp.mean(value ** 2)

    bwd = jax.jit(jax.grad(loss))
    return batch / _timed(fwd, (params, obs), repeats), batch / _timed(bwd, (params, obs), repeats)


def run_bench(fusions, encoders, modality, env, batches, impls, repeats, image_size=128, capsule_size=128,
              vit_size=224) -> None:
    print(f"backend={jax.default_backend()} devices={jax.devices()} auto conv={resolve_conv_impl()} "
          f"views {image_size} px, capsule encoders at {capsule_size} px, ViT encoders at {vit_size} px")
    print(f"{'fusion':7s} {'encoder':10s} {'B':>5s} {'conv':7s} {'fwd/s':>9s} {'fwd+bwd/s':>10s}")
    for fusion, encoder, b, impl in itertools.product(fusions, encoders, batches, impls):
        f, fb = bench_one(fusion, encoder, modality, env, b, impl, repeats, image_size=image_size,
                          capsule_size=capsule_size, vit_size=vit_size)
        print(f"{fusion:7s} {encoder:10s} {b:5d} {impl:7s} {f:9.1f} {fb:10.1f}", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m fsaavn_jax.models", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--summary", action="store_true", help="layer/parameter counts")
    ap.add_argument("--bench", action="store_true", help="samples/s benchmark")
    ap.add_argument("--fusion", nargs="+", default=list(FUSIONS), choices=FUSIONS)
    ap.add_argument("--encoder", nargs="+", default=list(ENCODERS), choices=ENCODERS)
    ap.add_argument("--modality", nargs="+", default=list(MODALITIES), choices=MODALITIES)
    ap.add_argument("--env", nargs="+", default=list(ENV_AUDIO_SHAPES), choices=list(ENV_AUDIO_SHAPES))
    ap.add_argument("--batch", nargs="+", type=int, default=[160, 640])
    ap.add_argument("--impl", nargs="+", default=["native", "im2col"], choices=["native", "im2col"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--image-size", type=int, default=128, help="side of the views (the cpu protocol's: 64)")
    ap.add_argument("--capsule-size", type=int, default=128,
                    help="side the capsule encoders resize to (train --capsule-size; the cpu protocol's: 64)")
    ap.add_argument("--vit-size", type=int, default=224,
                    help="side the ViT encoders resize to (train --vit-size; the cpu protocol's: 64)")
    ap.add_argument("--bench-fsa", action="store_true", help="FSA direct vs moment form only")
    args = ap.parse_args(argv)
    if args.bench_fsa:
        bench_fsa(args.batch, args.repeats)
        return
    if not (args.summary or args.bench):
        args.summary = True
    if args.summary:
        print_summary(args.fusion, args.encoder, args.modality, args.env)
    if args.bench:
        run_bench(args.fusion, args.encoder, args.modality[0], args.env[0], args.batch, args.impl,
                  args.repeats, args.image_size, args.capsule_size, args.vit_size)


if __name__ == "__main__":
    main()
