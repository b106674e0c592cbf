"""Mixed precision for the network's large products: bf16 operands, f32 accumulation and results.

``--precision bf16`` (``PolicyConfig.precision``) runs the CNN encoders' convolutions and linear
layers and the GRU's input projection (of the paper network's multiply-adds per sample, about 85 %
at 128 px and 70 % at 64 px with FSA, whose two 1024 x 1024 projections make most of the rest;
over 90 % with Concat) with both operands rounded to bfloat16, products
accumulated in float32 and the result in float32, in the forward pass *and* in both products of
each backward pass. Everything else stays float32: the parameters (Adam updates them in f32),
every elementwise operation, the GRU's recurrence (``h @ w_hh`` feeds 150 sequential steps, where
rounding would compound), the fusion (its attention logits) and the heads. Where it should pay:
accelerators with bf16 matrix units (not measured yet). On the CPUs measured (docs/benchmarks.md,
"Session 13") these products ran at about half their f32 speed, so the default is ``f32``.

Why a custom VJP: differentiated by JAX as written (``lax.dot(a.astype(bf16), b.astype(bf16),
preferred_element_type=f32)``), the backward pass multiplies the f32 cotangent by the bf16
operand, which XLA runs as an f32 product, and rounds each gradient to bf16 on its way back
through the cast. Here the cotangent is rounded to bf16 once, both backward products take bf16
operands, and the gradients come back as f32 (``tests/test_precision.py`` checks the dtypes of
every product in the forward and backward programs).
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn
from jax import lax

PRECISIONS = ("f32", "bf16")
BF16 = jnp.bfloat16


def check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")


def _dot(a, b, preferred):
    """a[M,K] @ b[K,N]."""
    return lax.dot_general(a, b, (((1,), (0,)), ((), ())), preferred_element_type=preferred)


def _conv(x, kernel, preferred, strides, dimension_numbers):
    return lax.conv_general_dilated(x, kernel, strides, "VALID", dimension_numbers=dimension_numbers,
                                    preferred_element_type=preferred)


@functools.lru_cache(maxsize=None)
def _bf16_product(kind: str, static: tuple = ()):
    """The bilinear op ``kind`` (``_dot``, or ``_conv`` with ``static`` = (strides, dimension
    numbers)) as f(a f32, b f32) -> f32 with bf16 operands in its forward and backward products."""
    op = {"dot": _dot, "conv": _conv}[kind]
    apply = lambda a, b, preferred: op(a, b, preferred, *static)  # noqa: E731

    def fwd(a, b):
        a16, b16 = a.astype(BF16), b.astype(BF16)
        return apply(a16, b16, jnp.float32), (a16, b16)  # the residuals are bf16: half the memory

    @jax.custom_vjp
    def product(a, b):
        return fwd(a, b)[0]

    def bwd(res, g):
        a16, b16 = res
        # The op's own transposes in each operand, on bf16 operands: both backward products are
        # bf16 x bf16 (the backend accumulates them in f32, rounds the result to bf16).
        g16 = g.astype(BF16)
        (da,) = jax.linear_transpose(lambda x: apply(x, b16, None), a16)(g16)
        (db,) = jax.linear_transpose(lambda y: apply(a16, y, None), b16)(g16)
        return da.astype(jnp.float32), db.astype(jnp.float32)

    product.defvjp(fwd, bwd)
    return product


def matmul(a: jax.Array, b: jax.Array, precision: str = "f32") -> jax.Array:
    """a f32[..., K] @ b f32[K, N] -> f32[..., N]; ``bf16``: the module docstring's scheme (the
    leading axes of ``a`` flattened into one: XLA's CPU dot is far slower with several, and the
    product is the same)."""
    if precision == "f32":
        return a @ b
    check_precision(precision)
    lead = a.shape[:-1]
    y = _bf16_product("dot")(a.reshape(-1, a.shape[-1]), b)
    return y.reshape(lead + b.shape[-1:])


def conv(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], dimension_numbers,
         precision: str = "f32") -> jax.Array:
    """VALID ``lax.conv_general_dilated`` in f32 or with the module docstring's bf16 scheme."""
    if precision == "f32":
        return lax.conv_general_dilated(x, kernel, strides, "VALID", dimension_numbers=dimension_numbers)
    check_precision(precision)
    return _bf16_product("conv", (tuple(strides), tuple(dimension_numbers)))(x, kernel)


class Dense(nn.Module):
    """``flax.linen.Dense`` whose product follows ``precision``: the same parameters (``kernel``
    f32[in, out], ``bias`` f32[out], created in the same order, so the same values from the same
    key) and, in f32, the same result. f32[..., in] -> f32[..., out]."""

    features: int
    precision: str = "f32"
    kernel_init: Any = nn.initializers.lecun_normal()
    bias_init: Any = nn.initializers.zeros

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init, (x.shape[-1], self.features))
        bias = self.param("bias", self.bias_init, (self.features,))
        return matmul(x, kernel, self.precision) + bias
