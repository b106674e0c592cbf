"""Mixed precision on this CPU: the paper network's conv and linear products in f32 against bf16
operands with f32 accumulation, forward + backward, interleaved call by call in one process.

    python experiments/bench_bf16.py                       # the cpu protocol: 64 px, minibatches of 600
    python experiments/bench_bf16.py --image-size 128 --samples 2400   # bench_train --envs 16, 128 px

Each product is the one the im2col encoders run (models/encoders.py: ``kmat.T @ patches``, the
patches f32[k*k*Cin, samples*Ho*Wo]) or the GRU's input product, with an elementwise producer in
front of it (the patch-building fusion stands in) and a ReLU after it, so that XLA can fuse the
bf16 converts into their neighbours as it would inside the network. The bf16 product is the one
``--precision bf16`` runs (``models.precision.matmul``: bf16 operands and f32 accumulation in the
forward product and in both backward products, f32 gradients). Prints one JSON line per
product (medians of ``--repeats`` interleaved calls, the f32/bf16 ratio, the largest gradient error
relative to the f32 gradient's largest value) and the flags in force first.
"""

from __future__ import annotations

import argparse
import json

if __name__ == "__main__":
    from runtime_flags import describe, prepare

    prepare()  # before jax is imported
    print(json.dumps(describe()), flush=True)

import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fsaavn_jax.models.encoders import audio_cnn_layers, conv_output_dim, visual_cnn_layers  # noqa: E402
from fsaavn_jax.models.precision import matmul  # noqa: E402


def products(image_size: int, samples: int) -> list[tuple[str, int, int, int]]:
    """(name, K, F, M) of each product ``w[K,F].T @ x[K,M]`` of one forward pass over ``samples``."""
    out = []
    for net, (h, w), cin, layers in (("visual", (image_size, image_size), 1, visual_cnn_layers(image_size, image_size)),
                                     ("audio", (65, 69), 2, audio_cnn_layers(65, 69))):
        c = cin
        for i, (k, s) in enumerate(zip(*layers)):
            h, w = conv_output_dim(h, k, s), conv_output_dim(w, k, s)
            f = 32 if i == 0 else 64
            out.append((f"{net} conv{i} {k}x{k}/{s}", k * k * c, f, samples * h * w))
            c = f
        out.append((f"{net} linear", c * h * w, 512, samples))
    out.append(("GRU input 1024->1536", 1024, 1536, samples))
    return out


def timed_grad(k: int, f: int, bf16: bool):
    """jit(value_and_grad) of sum(relu(w.T @ tanh(x))^2) with the product in f32 or bf16 operands."""
    def loss(w, x):
        y = matmul(w.T, jnp.tanh(x), "bf16" if bf16 else "f32")
        return jnp.sum(jax.nn.relu(y) ** 2)
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--image-size", type=int, default=64, help="depth image side (cpu protocol: 64)")
    ap.add_argument("--samples", type=int, default=600,
                    help="samples per forward+backward (cpu protocol: 16 envs x 150 steps / 4 minibatches = 600)")
    ap.add_argument("--repeats", type=int, default=7, help="interleaved calls per variant; medians are printed")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    total = {False: 0.0, True: 0.0}
    for name, k, f, m in products(args.image_size, args.samples):
        w = jnp.asarray(rng.standard_normal((k, f)) / np.sqrt(k), jnp.float32)
        x = jnp.asarray(rng.standard_normal((k, m)), jnp.float32)
        fns = {bf: timed_grad(k, f, bf) for bf in (False, True)}
        outs = {bf: jax.block_until_ready(fn(w, x)) for bf, fn in fns.items()}  # compile + warm
        times = {False: [], True: []}
        for _ in range(args.repeats):
            for bf, fn in fns.items():
                t0 = time.perf_counter()
                jax.block_until_ready(fn(w, x))
                times[bf].append(time.perf_counter() - t0)
        med = {bf: float(np.median(t)) for bf, t in times.items()}
        for bf in med:
            total[bf] += med[bf]
        g32, g16 = outs[False][1][0], outs[True][1][0]
        err = float(jnp.max(jnp.abs(g32 - g16)) / jnp.max(jnp.abs(g32)))
        print(json.dumps({"bench": "bf16", "product": name, "K": k, "F": f, "M": m,
                          "f32_ms": round(med[False] * 1e3, 2), "bf16_ms": round(med[True] * 1e3, 2),
                          "f32_over_bf16": round(med[False] / med[True], 3), "rel_grad_err_w": float(f"{err:.2e}")}),
              flush=True)
    print(json.dumps({"bench": "bf16", "product": "all (sum of medians)", "f32_ms": round(total[False] * 1e3, 1),
                      "bf16_ms": round(total[True] * 1e3, 1),
                      "f32_over_bf16": round(total[False] / total[True], 3)}), flush=True)


if __name__ == "__main__":
    main()
