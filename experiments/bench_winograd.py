"""A Winograd form of the 4x4/2 conv1 layers against the project's im2col form, forward + backward.

    python experiments/bench_winograd.py                    # 750 samples, 7 repeats
    python experiments/bench_winograd.py --samples 160 --repeats 5

After space-to-depth the 4x4/2 conv1 of the visual and the Replica audio CNN is a 2x2 stride-1 conv
over 4C block channels (``encoders.im2col_conv_from_phase``). Winograd's minimal filtering
F(2x2, 2x2) computes each 2x2 output tile from a 3x3 input tile with 9 products per (input, output)
channel pair instead of 16, i.e. 1.78x fewer multiplies in the layer's matmuls, forward and
backward (the transforms are linear, so autodiff keeps the same structure). This script checks
that it gives the im2col values and gradients, then times ``jax.grad`` of both, interleaved call
by call, at the layers' shapes. One JSON line per layer: medians in ms and the relative errors.
It is a measurement of a route for issue 14 (docs/benchmarks.md, session 29), not a code path
of the package.
"""

from __future__ import annotations

import argparse
import json

if __name__ == "__main__":
    from runtime_flags import describe, prepare

    prepare()  # before jax is imported
    print(json.dumps(describe()), flush=True)

import statistics  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from fsaavn_jax.models.encoders import (audio_cnn_layers, cnn_output_hw, conv_output_dim,  # noqa: E402
                                       im2col_conv_from_phase, next_blocks, visual_cnn_layers)

# F(2, 2) for a correlation y[o] = g[0] d[o] + g[1] d[o+1], o = 0, 1: the products
# (d0 - d1) g0, d1 (g0 + g1), (d2 - d1) g1, summed as y0 = m0 + m1, y1 = m1 + m2.
BT = np.array([[1, -1, 0], [0, 1, 0], [0, -1, 1]], np.float32)  # input transform
G = np.array([[1, 0], [1, 1], [0, 1]], np.float32)  # kernel transform
AT = np.array([[1, 1, 0], [0, 1, 1]], np.float32)  # output transform


def _combine(coeffs: np.ndarray, terms: list) -> list:
    """[sum_a coeffs[i, a] * terms[a] for each row i], skipping zero coefficients."""
    return [sum(float(c) * t for c, t in zip(row, terms) if c) for row in coeffs]


def winograd_conv_from_phase(xb: jax.Array, kernel: jax.Array, stride: int, out_hw: tuple[int, int]) -> jax.Array:
    """:func:`encoders.im2col_conv_from_phase` for k = 2 s (a 2x2 conv on the blocks) by F(2x2, 2x2):
    xb f32[C*s*s, N, hb, wb], kernel f32[k,k,C,F] -> f32[F, N, ho, wo]."""
    k, _, c, f = kernel.shape
    s, kb = stride, kernel.shape[0] // stride
    assert kb == 2, "F(2x2, 2x2) needs a 2x2 kernel in blocks"
    ho, wo = out_hw
    cc, n, hb, wb = xb.shape
    th, tw = -(-ho // 2), -(-wo // 2)  # output tiles; an odd side computes one row/column more, cropped
    xb = jnp.pad(xb, ((0, 0), (0, 0), (0, max(0, 2 * th + 1 - hb)), (0, max(0, 2 * tw + 1 - wb))))
    g = kernel.reshape(kb, s, kb, s, c, f).transpose(0, 2, 4, 1, 3, 5).reshape(kb, kb, cc, f)  # rows (c, p, q)
    u = jnp.einsum("ia,jb,abcf->ijfc", G, G, g).reshape(9, f, cc)
    d = [[xb[:, :, a:a + 2 * th - 1:2, b:b + 2 * tw - 1:2] for b in range(3)] for a in range(3)]
    rows = [_combine(BT, [d[a][b] for a in range(3)]) for b in range(3)]  # rows[b][i]
    v = jnp.stack([t for i in range(3) for t in _combine(BT, [rows[b][i] for b in range(3)])])
    m = jnp.einsum("pfc,pcx->pfx", u, v.reshape(9, cc, n * th * tw)).reshape(3, 3, f, n, th, tw)
    out_rows = [_combine(AT, [m[i, j] for i in range(3)]) for j in range(3)]  # out_rows[j][r]
    y = jnp.stack([jnp.stack(_combine(AT, [out_rows[j][r] for j in range(3)]), -1) for r in range(2)], -3)
    return y.reshape(f, n, 2 * th, 2 * tw)[:, :, :ho, :wo]  # y was f32[F, N, th, 2, tw, 2]


def conv1_shapes() -> dict:
    """name -> (C, (hb, wb), (ho, wo)) of the visual (128x128) and Replica audio (65x69) conv1."""
    out = {}
    for name, (h, w), (kernels, strides) in (("visual", (128, 128), visual_cnn_layers(128, 128)),
                                             ("audio", (65, 69), audio_cnn_layers(65, 69))):
        h0, w0 = cnn_output_hw(h, w, kernels[:1], strides[:1])
        k1, s1 = kernels[1], strides[1]
        out[name] = (32, next_blocks(h0, w0, k1, s1), (conv_output_dim(h0, k1, s1), conv_output_dim(w0, k1, s1)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=750, help="batch (150 steps x 5 envs by default)")
    ap.add_argument("--repeats", type=int, default=7, help="timed calls per form; medians are printed")
    args = ap.parse_args()
    for name, (c, (hb, wb), (ho, wo)) in conv1_shapes().items():
        xb = jax.random.normal(jax.random.PRNGKey(0), (4 * c, args.samples, hb, wb))
        kernel = 0.05 * jax.random.normal(jax.random.PRNGKey(1), (4, 4, c, 64))
        grads = {}
        for label, conv in (("im2col", im2col_conv_from_phase), ("winograd", winograd_conv_from_phase)):
            def loss(x, w, conv=conv):
                return jnp.sum(jnp.tanh(conv(x, w, 2, (ho, wo))))
            grads[label] = jax.jit(jax.grad(loss, argnums=(0, 1)))
        ref, got = im2col_conv_from_phase(xb, kernel, 2, (ho, wo)), winograd_conv_from_phase(xb, kernel, 2, (ho, wo))
        g_ref, g_got = grads["im2col"](xb, kernel), grads["winograd"](xb, kernel)
        rel = lambda a, b: float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(a)))  # noqa: E731
        times = {label: [] for label in grads}
        for _ in range(args.repeats):
            for label, fn in grads.items():
                t = time.perf_counter()
                jax.block_until_ready(fn(xb, kernel))
                times[label].append(time.perf_counter() - t)
        ms = {label: round(1e3 * statistics.median(v), 1) for label, v in times.items()}
        print(json.dumps({"bench": "winograd_conv1", "encoder": name, "samples": args.samples,
                          "blocks_in": [4 * c, hb, wb], "out": [64, ho, wo], "fwd_bwd_ms": ms,
                          "winograd_speedup": round(ms["im2col"] / ms["winograd"], 3),
                          "rel_err": {"y": rel(ref, got), "dx": rel(g_ref[0], g_got[0]),
                                      "dkernel": rel(g_ref[1], g_got[1])}}), flush=True)


if __name__ == "__main__":
    main()
