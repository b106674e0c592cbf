"""What bounds the training rate on this machine: measured peaks against the paper network's cost.

It measures, in one run, and prints one JSON line each:

- ``peak``: the best f32 matmul rate XLA reaches here (GFLOP/s, median of timed calls, over a few
  shapes of the network's own products) and the streaming memory rate of an elementwise pass
  (GB/s, bytes read + written);
- ``network``: XLA's own count (``cost_analysis``) of the FLOPs and bytes of one forward and one
  forward+backward pass of the paper network per sample (150 steps x 5 envs), and the measured
  time of each;
- ``components``: forward+backward ms of the encoders and the GRU at those shapes, each with its
  alternative implementation in the same run (channel-major vs NHWC im2col convs, the GRU's
  hand-written backward vs JAX's through the scan);
- ``conv_layers``: forward+backward ms of each conv layer of the visual and the Replica audio
  CNN at those shapes (the kernel's gradient, and the input's for every layer after the first, as
  training needs), one line per layer, its implementations interleaved in the same run
  (``im2col_s2d``: channel-major patches from space-to-depth blocks; ``im2col_plain``: k*k strided
  slices; ``native_cnhw``/``native_nhwc``: ``lax.conv_general_dilated`` in either layout), then
  each chainable pair (conv0 -> conv1: the first writes its output folded for the second,
  ``encoders.im2col_conv_to_phase``) against the same pair unchained, then the whole encoders
  (phase-chained default, unchained, native);
- ``audio``: ms per rendered spectrogram observation (Replica-like training scenes, as the
  environment renders them), unless ``--no-audio``;
- ``bound``: env-steps/s under Table 4's schedule (a forward per step in the rollout, then
  ``epochs`` forward+backward passes per sample): if every FLOP ran at the matmul peak
  (``compute``), if only the bytes counted (``memory``), if the two never overlap
  (``sequential``), and each of those with the rendered audio's cost per step added.

    python experiments/roofline.py
    python experiments/roofline.py --no-audio --repeats 3
    python experiments/roofline.py --only conv_layers --repeats 7     # the per-layer A/B alone

Before jax starts it sets the allocator tunables and the YNN reduction fix
(``experiments/runtime_flags.py``) and prints them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

if __name__ == "__main__":
    from runtime_flags import prepare

    prepare()  # before jax is imported

import jax
import jax.numpy as jnp
import numpy as np

from bench_audio import bench_render, median_ms
from fsaavn_jax.data import load as load_data
from fsaavn_jax.models.encoders import (CNNEncoder, audio_cnn_layers, conv_output_dim, im2col_conv_cnhw,
                                       im2col_conv_from_phase, im2col_conv_to_phase, native_conv,
                                       next_blocks, phase_chainable, visual_cnn_layers)
from runtime_flags import describe
from fsaavn_jax.models.gru import ScannedGRU
from fsaavn_jax.models.policy import dummy_obs, init_policy, make_policy


def median_s(fn, args, repeats):
    return 1e-3 * median_ms(fn, args, repeats)


def cost(fn, args):
    """(FLOPs, bytes accessed) of the compiled ``fn`` by XLA's cost analysis."""
    analysis = jax.jit(fn).lower(*args).compile().cost_analysis()
    analysis = analysis[0] if isinstance(analysis, (list, tuple)) else analysis
    return float(analysis["flops"]), float(analysis["bytes accessed"])


def peaks(repeats):
    key = jax.random.PRNGKey(0)
    rates = {}
    # The network's largest products: conv1 patches @ kernel, GRU input projection, a square one.
    for m, k, n in [(147_000, 512, 64), (750, 1024, 1536), (2048, 2048, 2048)]:
        a, b = jax.random.normal(key, (m, k)), jax.random.normal(key, (k, n))
        rates[f"{m}x{k}x{n}"] = 2 * m * k * n / median_s(jax.jit(jnp.matmul), (a, b), repeats) / 1e9
    x = jax.random.normal(key, (64 * 2**20,))  # 256 MB
    stream = 2 * x.nbytes / median_s(jax.jit(lambda v: v * 2.0 + 1.0), (x,), repeats) / 1e9
    return max(rates.values()), rates, stream


def network(steps, envs, repeats):
    policy = make_policy()
    key = jax.random.PRNGKey(0)
    variables = init_policy(policy, key, envs)
    obs = {k: jax.random.uniform(key, v.shape) for k, v in dummy_obs(policy.config, steps, envs).items()}
    hidden = policy.initialize_carry(envs)
    first = jnp.zeros((steps, envs), bool)

    def forward(v):
        return policy.apply(v, hidden, (obs, first))

    def loss(v):
        _, logits, value = forward(v)
        return logits.sum() + value.sum()

    backward = jax.grad(loss)
    n = steps * envs
    out = {"samples": n}
    for name, fn in (("fwd", forward), ("fwd_bwd", backward)):
        flops, nbytes = cost(fn, (variables,))
        out[f"{name}_MFLOP_per_sample"] = flops / n / 1e6
        out[f"{name}_MB_per_sample"] = nbytes / n / 1e6
        out[f"{name}_ms"] = 1e3 * median_s(jax.jit(fn), (variables,), repeats)
    return out


def components(steps, envs, repeats):
    key = jax.random.PRNGKey(1)
    n = steps * envs
    out = {}
    for name, layers, shape in (("visual", visual_cnn_layers(128, 128), (n, 128, 128, 1)),
                                ("audio", audio_cnn_layers(65, 69), (n, 65, 69, 2))):
        x = jax.random.uniform(key, shape)
        for cf in (True, False):
            enc = CNNEncoder(kernels=layers[0], strides=layers[1], channels_first=cf)
            params = enc.init(key, x[:1])
            grad = jax.jit(jax.grad(lambda p, x: enc.apply(p, x).sum()))
            out[f"{name}_cnn_{'cnhw' if cf else 'nhwc'}_fwd_bwd_ms"] = 1e3 * median_s(grad, (params, x), repeats)
    x = jax.random.normal(key, (steps, envs, 1024))
    first = jnp.zeros((steps, envs), bool).at[::37].set(True)
    h0 = jnp.zeros((envs, 512))
    for custom in (True, False):
        gru = ScannedGRU(512, custom_vjp=custom)
        params = gru.init(key, h0, (x, first))
        grad = jax.jit(jax.grad(lambda p, x: gru.apply(p, h0, (x, first))[1].sum(), argnums=(0, 1)))
        out[f"gru_{'hand_vjp' if custom else 'scan_autodiff'}_fwd_bwd_ms"] = 1e3 * median_s(grad, (params, x), repeats)
    return out


def interleaved_ms(fns, repeats):
    """Median ms of each ``name: (fn, args)``, the calls taken in turn (one of each per round) so
    that a machine shared with other work slows every variant alike."""
    for fn, args in fns.values():
        jax.block_until_ready(fn(*args))  # compile and warm
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, (fn, args) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append(time.perf_counter() - t0)
    return {name: 1e3 * statistics.median(t) for name, t in times.items()}


def _conv_variants(k, s):
    """name -> conv(x f32[C,N,H,W], kernel) -> f32[F,N,Ho,Wo] for one (kernel, stride) layer."""
    to_nhwc, to_cnhw = (lambda v: v.transpose(1, 2, 3, 0)), (lambda v: v.transpose(3, 0, 1, 2))
    variants = {
        "im2col_s2d": lambda x, w: im2col_conv_cnhw(x, w, s),
        "im2col_plain": lambda x, w: im2col_conv_cnhw(x, w, s, space_to_depth=False),
        "native_cnhw": lambda x, w: native_conv(x, w, s, ("CNHW", "HWIO", "CNHW")),
        # NHWC input and output, the transposes outside the timed function (see conv_layers).
        "native_nhwc": lambda x, w: native_conv(x, w, s),
    }
    if not (s > 1 and k % s == 0):
        del variants["im2col_s2d"]  # the same code path as im2col_plain then
    return variants, to_nhwc, to_cnhw


def conv_layers(steps, envs, repeats):
    """Per-layer forward+backward A/B (docs/benchmarks.md, session 4). Yields one dict per line."""
    n = steps * envs
    key = jax.random.PRNGKey(2)
    for enc_name, (kernels, strides), (h, w, c) in (("visual", visual_cnn_layers(128, 128), (128, 128, 1)),
                                                    ("audio", audio_cnn_layers(65, 69), (65, 69, 2))):
        chans = (c, 32, 64, 64)
        sizes = [(h, w)]
        for k, s in zip(kernels, strides):
            sizes.append((conv_output_dim(sizes[-1][0], k, s), conv_output_dim(sizes[-1][1], k, s)))
        layer_inputs = []
        for i, (k, s) in enumerate(zip(kernels, strides)):
            k1, k2, k3 = jax.random.split(jax.random.fold_in(key, 10 * i + len(enc_name)), 3)
            x = jax.random.uniform(k1, (chans[i], n) + sizes[i])
            wt = jax.random.normal(k2, (k, k, chans[i], chans[i + 1])) / np.sqrt(k * k * chans[i])
            ct = jax.random.normal(k3, (chans[i + 1], n) + sizes[i + 1])
            layer_inputs.append((x, wt, ct))
            argnums = (1,) if i == 0 else (0, 1)  # the observation needs no gradient
            variants, to_nhwc, to_cnhw = _conv_variants(k, s)
            fns = {}
            for name, conv in variants.items():
                nhwc = name.endswith("nhwc")
                args = (to_nhwc(x), wt, to_nhwc(ct)) if nhwc else (x, wt, ct)
                g = jax.jit(jax.grad(lambda x, w, ct, conv=conv: jnp.vdot(conv(x, w), ct), argnums=argnums))
                fns[name] = (g, args)
            ms = interleaved_ms(fns, repeats)
            yield {"bench": "conv_layer", "encoder": enc_name, "layer": f"conv{i}", "kernel": k, "stride": s,
                   "in": [chans[i], n, *sizes[i]], "out": [chans[i + 1], n, *sizes[i + 1]],
                   "fwd_bwd_ms": {name: round(v, 1) for name, v in ms.items()},
                   "fastest": min(ms, key=ms.get)}
        # Chainable pairs: conv i writes folded for conv i+1 vs both unchained (bias, ReLU between).
        for i in range(len(kernels) - 1):
            if not phase_chainable(kernels[i + 1], strides[i + 1]):
                continue
            (x, w0, _), (_, w1, _) = layer_inputs[i], layer_inputs[i + 1]
            ct = layer_inputs[i + 1][2]
            s0, k1_, s1 = strides[i], kernels[i + 1], strides[i + 1]
            blocks = next_blocks(*sizes[i + 1], k1_, s1)

            def chained(x, w0, w1):
                y = jax.nn.relu(im2col_conv_to_phase(x, w0, s0, s1, blocks))
                return im2col_conv_from_phase(y, w1, s1, sizes[i + 2])

            def unchained(x, w0, w1):
                return im2col_conv_cnhw(jax.nn.relu(im2col_conv_cnhw(x, w0, s0)), w1, s1)

            argnums = (1, 2) if i == 0 else (0, 1, 2)
            fns = {name: (jax.jit(jax.grad(lambda x, w0, w1, ct, f=f: jnp.vdot(f(x, w0, w1), ct), argnums=argnums)),
                          (x, w0, w1, ct)) for name, f in (("chained", chained), ("unchained", unchained))}
            ms = interleaved_ms(fns, repeats)
            yield {"bench": "conv_pair", "encoder": enc_name, "layers": f"conv{i}+conv{i + 1}",
                   "fwd_bwd_ms": {name: round(v, 1) for name, v in ms.items()},
                   "chained_speedup": round(ms["unchained"] / ms["chained"], 3)}
        # The whole encoder (3 convs + linear), as the policy runs it.
        xin = jax.random.uniform(key, (n, h, w, c))
        encs = {"im2col_chained": CNNEncoder(kernels=kernels, strides=strides, impl="im2col"),
                "im2col_unchained": CNNEncoder(kernels=kernels, strides=strides, impl="im2col", phase_chain=False),
                "native_nhwc": CNNEncoder(kernels=kernels, strides=strides, impl="native")}
        params = encs["im2col_chained"].init(key, xin[:1])
        fns = {name: (jax.jit(jax.grad(lambda p, x, e=e: e.apply(p, x).sum())), (params, xin))
               for name, e in encs.items()}
        ms = interleaved_ms(fns, repeats)
        yield {"bench": "conv_encoder", "encoder": enc_name, "samples": n,
               "fwd_bwd_ms": {name: round(v, 1) for name, v in ms.items()},
               "chained_vs_unchained": round(ms["im2col_unchained"] / ms["im2col_chained"], 3)}


def audio_ms(repeats):
    data = load_data("replica", "train", "procedural", "telephone", image_size=32)
    bank, taps = data.bank, data.audio
    return bench_render(bank, taps, 16, repeats)[0]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=150, help="rollout length (paper: 150)")
    ap.add_argument("--envs", type=int, default=5, help="environments (paper: 5 on Replica)")
    ap.add_argument("--epochs", type=int, default=4, help="PPO epochs (paper: 4)")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per figure; medians are printed")
    ap.add_argument("--no-audio", action="store_true", help="skip the rendered-audio measurement")
    ap.add_argument("--only", choices=["conv_layers"], default=None,
                    help="run only this section (conv_layers: the per-layer conv A/B)")
    args = ap.parse_args()
    r = lambda v: round(v, 2)  # noqa: E731
    print(json.dumps(describe()), flush=True)
    if args.only == "conv_layers":
        for line in conv_layers(args.steps, args.envs, args.repeats):
            print(json.dumps(line), flush=True)
        return

    peak, rates, stream = peaks(args.repeats)
    print(json.dumps({"bench": "peak", "matmul_GFLOPs": r(peak), "by_shape": {k: r(v) for k, v in rates.items()},
                      "stream_GBs": r(stream), "backend": jax.default_backend()}), flush=True)
    net = network(args.steps, args.envs, args.repeats)
    print(json.dumps({"bench": "network", **{k: r(v) for k, v in net.items()}}), flush=True)
    print(json.dumps({"bench": "components", **{k: r(v) for k, v in components(args.steps, args.envs,
                                                                                args.repeats).items()}}), flush=True)
    for line in conv_layers(args.steps, args.envs, args.repeats):
        print(json.dumps(line), flush=True)
    per_step_flops = 1e6 * (net["fwd_MFLOP_per_sample"] + args.epochs * net["fwd_bwd_MFLOP_per_sample"])
    per_step_bytes = 1e6 * (net["fwd_MB_per_sample"] + args.epochs * net["fwd_bwd_MB_per_sample"])
    measured_s = 1e-3 * (net["fwd_ms"] + args.epochs * net["fwd_bwd_ms"]) / net["samples"]
    t_compute, t_memory = per_step_flops / (peak * 1e9), per_step_bytes / (stream * 1e9)
    bound = {"compute": 1 / t_compute, "memory": 1 / t_memory, "sequential": 1 / (t_compute + t_memory),
             "measured_network": 1 / measured_s}
    if not args.no_audio:
        ms = audio_ms(args.repeats)
        print(json.dumps({"bench": "audio", "ms_per_obs": r(ms), "batch": 16}), flush=True)
        extra = 1e-3 * ms
        bound.update({"compute_with_audio": 1 / (max(t_compute, t_memory) + extra),
                      "sequential_with_audio": 1 / (t_compute + t_memory + extra),
                      "measured_network_with_audio": 1 / (measured_s + extra)})
    print(json.dumps({"bench": "bound", "unit": "env-steps/s", "epochs": args.epochs,
                      "MFLOP_per_step": r(per_step_flops / 1e6), "MB_per_step": r(per_step_bytes / 1e6),
                      **{k: r(v) for k, v in bound.items()}}), flush=True)


if __name__ == "__main__":
    main()
