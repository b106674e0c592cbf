"""Capsule encoder (paper appendix A, "Capsule encoder"; Sabour et al. 2017 dynamic routing).

The paper gives the capsule encoder only as a figure (absent from the source we have), says that
inputs are brought to 128x128 ("resizing and transposed convolution"), and that the output is a
512-d vector like the CNN's. Our reading, sized so that it costs about the same as the CNN rather
than CapsNet's 9x9/1 256-channel stem (which at 128x128 would be ~100x the CNN's FLOPs):

* bilinear resize f32[B,H,W,C] -> f32[B,128,128,C] (``image_size``; the paper's views are 128 px,
  so there this is the identity; the cpu protocol sets it to its 64-px views, docs/results.md);
* stem: conv 8x8/4, C -> 32, ReLU (the CNN's first layer): 128 -> 31;
* primary capsules: conv 9x9/2, 32 -> 8 types x 8 dims, then squash: 31 -> 12, so
  12*12*8 = 1152 capsules of 8 dims (the same count as CapsNet on MNIST);
* a capsule layer of 16 capsules x 16 dims with per-(input, output) transforms W f32[1152,16,16,8]
  and 3 iterations of routing-by-agreement;
* flatten (16*16 = 256) -> Linear 512 -> ReLU, like the CNN's output.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from .encoders import Conv2D, conv_output_dim, soundspaces_kaiming
from .vit import resize_to


def squash(s: jax.Array, axis: int = -1, eps: float = 1e-8) -> jax.Array:
    """Capsule non-linearity v = |s|^2/(1+|s|^2) * s/|s| (Sabour et al. Eq. 1)."""
    n2 = jnp.sum(s * s, axis=axis, keepdims=True)
    return s * (n2 / (1.0 + n2)) / jnp.sqrt(n2 + eps)


def dynamic_routing(u_hat: jax.Array, iterations: int = 3) -> jax.Array:
    """Routing by agreement. u_hat f32[B,Nin,Nout,D] (predictions) -> f32[B,Nout,D] (output caps)."""
    # Iteration 0 has logits b = 0, i.e. uniform couplings 1/Nout; written out directly because
    # XLA otherwise constant-folds softmax(zeros[B,Nin,Nout]) at compile time (docs/benchmarks.md, 'models/capsule.py').
    v = squash(jnp.sum(u_hat, axis=1) / u_hat.shape[2])
    b = None
    for _ in range(iterations - 1):
        agree = jnp.einsum("biod,bod->bio", u_hat, v)
        b = agree if b is None else b + agree
        c = jax.nn.softmax(b, axis=-1)  # coupling of each input capsule over the outputs
        v = squash(jnp.einsum("bio,biod->bod", c, u_hat))
    return v


class CapsuleEncoder(nn.Module):
    """Capsule encoder. f32[B,H,W,C] (any H, W, C) -> f32[B,out_features] (ReLU output)."""

    out_features: int = 512
    image_size: int = 128
    stem_channels: int = 32
    primary_types: int = 8
    primary_dim: int = 8
    num_caps: int = 16
    caps_dim: int = 16
    routing_iters: int = 3
    impl: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = resize_to(x.astype(jnp.float32), self.image_size)
        x = nn.relu(Conv2D(self.stem_channels, 8, 4, impl=self.impl, name="stem")(x))
        x = Conv2D(self.primary_types * self.primary_dim, 9, 2, impl=self.impl, name="primary")(x)
        b = x.shape[0]
        u = squash(x.reshape(b, -1, self.primary_dim))  # f32[B,1152,8]
        n_in = u.shape[1]
        w = self.param(
            "W",
            # Each 8->16 transform gets lecun-normal scale (fan_in = 8): u_hat ~ O(|u|).
            nn.initializers.variance_scaling(
                1.0, "fan_in", "normal", in_axis=-1, out_axis=-2, batch_axis=(0, 1)
            ),
            (n_in, self.num_caps, self.caps_dim, self.primary_dim),
        )
        u_hat = jnp.einsum("bik,iodk->biod", u, w)  # f32[B,1152,16,16]
        v = dynamic_routing(u_hat, self.routing_iters)  # f32[B,16,16]
        v = v.reshape(b, -1)
        v = nn.Dense(
            self.out_features, kernel_init=soundspaces_kaiming, bias_init=nn.initializers.zeros,
            name="linear",
        )(v)
        return nn.relu(v)


def min_capsule_size(stem_kernel: int = 8, stem_stride: int = 4, primary_kernel: int = 9) -> int:
    """The smallest ``image_size`` whose stem output still holds one primary-capsule window (40 px)."""
    return next(s for s in range(1, 4096) if conv_output_dim(s, stem_kernel, stem_stride) >= primary_kernel)


def capsule_param_count(in_channels: int, out_features: int = 512, image_size: int = 128,
                        stem: int = 32, types: int = 8, pdim: int = 8, ncaps: int = 16,
                        cdim: int = 16) -> int:
    """Parameter count of :class:`CapsuleEncoder` by hand (used by the tests and the summary)."""
    s1 = conv_output_dim(image_size, 8, 4)
    s2 = conv_output_dim(s1, 9, 2)
    n_in = s2 * s2 * types
    return (8 * 8 * in_channels * stem + stem) + (9 * 9 * stem * types * pdim + types * pdim) \
        + n_in * ncaps * cdim * pdim + (ncaps * cdim * out_features + out_features)
