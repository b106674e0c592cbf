"""CMHM's upsampling branch (models/cmhm.py, Replica: ConvT 8x8/3 -> ReLU -> Conv 1x13 -> ReLU,
f32[N,65,69,2] -> f32[N,200,200,2]) forward + backward, the project's form against the direct one,
interleaved call by call in one process.

    python experiments/bench_cmhm_upsampling.py                  # 64 samples, 5 repeats
    python experiments/bench_cmhm_upsampling.py --samples 128 --repeats 3

"direct" is the textbook lowering: ``lax.conv_general_dilated`` over the input dilated by the stride
with the flipped kernel (the transposed convolution), then ``lax.conv_general_dilated`` for the
1 x 13 conv, biases added after each. "project" is ``cmhm._Stack`` (phase-major transposed
convolution, the 1 x K conv on the phases, 2-D matmuls, chunks of ``UPSAMPLING_CHUNK`` samples
rematerialised). Both take the same parameters; the script checks that outputs and gradients agree
before it times them. Prints the flags in force, then one JSON line: medians in seconds of
``--repeats`` calls of ``jax.grad`` of sum(y^2) with respect to the parameters, and the ratio.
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
from jax import lax  # noqa: E402

from fsaavn_jax.models.cmhm import UPSAMPLING, _Stack  # noqa: E402

DIMS = ("NHWC", "HWIO", "NHWC")


def direct(params, x):
    """The branch by XLA's convolutions (torch's definition of ConvTranspose2d, padding 0)."""
    for i, (_, (kh, kw), s, transposed) in enumerate(UPSAMPLING["large"]):
        k, b = params[f"layer{i}"]["kernel"], params[f"layer{i}"]["bias"]
        if transposed:
            x = lax.conv_general_dilated(x, jnp.flip(k, (0, 1)), (1, 1), ((kh - 1, kh - 1), (kw - 1, kw - 1)),
                                         lhs_dilation=s, dimension_numbers=DIMS)
        else:
            x = lax.conv_general_dilated(x, k, s, "VALID", dimension_numbers=DIMS)
        x = jax.nn.relu(x + b)
    return x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=64, help="spectrograms per call (a PPO minibatch is 600)")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls of each form, interleaved")
    args = ap.parse_args()
    stack = _Stack(UPSAMPLING["large"])
    x = jax.random.uniform(jax.random.key(0), (args.samples, 65, 69, 2))
    params = stack.init(jax.random.key(1), x[:1])["params"]
    forms = {"project": lambda p: stack.apply({"params": p}, x), "direct": lambda p: direct(p, x)}
    grads = {name: jax.jit(jax.grad(lambda p, f=f: jnp.sum(f(p) ** 2))) for name, f in forms.items()}
    compile_s = {}
    for name, g in grads.items():
        t = time.perf_counter()
        jax.block_until_ready(g(params))
        compile_s[name] = round(time.perf_counter() - t, 2)
    y = {name: np.asarray(jax.jit(f)(params)) for name, f in forms.items()}
    np.testing.assert_allclose(y["project"], y["direct"], rtol=1e-4, atol=1e-4)
    ga, gb = (jax.tree_util.tree_leaves(grads[n](params)) for n in ("project", "direct"))
    grad_err = max(float(np.abs(a - b).max() / (np.abs(b).max() + 1e-30)) for a, b in zip(ga, gb))
    times = {name: [] for name in grads}
    for _ in range(args.repeats):
        for name, g in grads.items():
            t = time.perf_counter()
            jax.block_until_ready(g(params))
            times[name].append(time.perf_counter() - t)
    med = {name: float(np.median(ts)) for name, ts in times.items()}
    print(json.dumps({"samples": args.samples, "repeats": args.repeats, "first_call_s": compile_s,
                      "grad_median_s": {n: round(v, 3) for n, v in med.items()},
                      "direct_over_project": round(med["direct"] / med["project"], 2),
                      "max_grad_rel_err": grad_err}), flush=True)


if __name__ == "__main__":
    main()
