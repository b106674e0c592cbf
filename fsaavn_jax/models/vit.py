"""ViT-tiny encoder (paper appendix A, "ViT encoder"), usable for images and spectrograms.

The paper builds on timm's ``vit_tiny_patch16_224`` with a patch embedding adapted to the input's
channel count and the classifier head replaced by ``Linear(192, 512)``; inputs are brought to
224x224 ("resizing or transposed convolution"; we resize bilinearly). So:

* resize f32[B,H,W,C] -> f32[B,224,224,C];
* patch embedding: conv 16x16/16, C -> 192 (196 patches), prepend a class token, add learned
  position embeddings f32[1,197,192];
* 12 pre-LayerNorm blocks: LN -> 3-head self-attention (qkv bias) -> residual, LN -> MLP
  192-768-192 with exact GELU -> residual (timm/vit_jax ViT-Ti/16);
* final LayerNorm, class token -> ``head`` Linear 192 -> 512. No activation after the head: the
  paper only replaces timm's head, which has none.

Parameter names follow Google's ``vit_jax`` checkpoints (``embedding``, ``cls``,
``Transformer/posembed_input/pos_embedding``, ``Transformer/encoderblock_{i}/LayerNorm_0``,
``MultiHeadDotProductAttention_1/{query,key,value,out}``, ``LayerNorm_2``,
``MlpBlock_3/Dense_{0,1}``, ``Transformer/encoder_norm``), so that the public ViT-Ti/16 ``.npz``
files (the ones timm's ``_load_weights`` also reads) load by name; see :func:`load_vit_npz`.
Nothing is ever downloaded.

``image_size`` (``PolicyConfig.vit_size``, ``--vit-size``) sets the side inputs are resized to,
224 by default as in the paper: (size/16)^2 patches + the class token. The cpu protocol trains its
scratch ViT at 64 px (16 patches, 17 tokens): there a policy with the 197-token ViT-Ti costs about
14x one with the 17-token one (docs/benchmarks.md, session 26). Pretrained weights need 224, the
size their position embeddings hold.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict

from .encoders import Conv2D

# vit_jax initialisation: xavier-uniform dense kernels, zero biases (vit_jax uses normal(1e-6)
# MLP biases; zeros is indistinguishable), lecun-normal patch conv, normal(0.02) position
# embedding, zero class token. The head is xavier too (vit_jax zero-inits it for classification,
# which would make the 512-d feature identically zero at init).
_dense_init = nn.initializers.xavier_uniform()

VIT_PATCH = 16  # ViT-Ti/16's patch side
PRETRAINED_VIT_SIZE = 224  # the input side the public ViT-Ti/16 weights (and the paper) use


def resize_to(x: jax.Array, size: int) -> jax.Array:
    """Bilinear resize f32[B,H,W,C] -> f32[B,size,size,C] (a no-op if already that size)."""
    if x.shape[-3:-1] == (size, size):
        return x
    return jax.image.resize(x, x.shape[:-3] + (size, size, x.shape[-1]), method="bilinear")


class MlpBlock(nn.Module):
    mlp_dim: int

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        x = nn.Dense(self.mlp_dim, kernel_init=_dense_init, name="Dense_0")(x)
        x = nn.gelu(x, approximate=False)
        return nn.Dense(d, kernel_init=_dense_init, name="Dense_1")(x)


class EncoderBlock(nn.Module):
    num_heads: int
    mlp_dim: int

    @nn.compact
    def __call__(self, x):  # f32[B,L,D]
        y = nn.LayerNorm(epsilon=1e-6, name="LayerNorm_0")(x)
        y = nn.MultiHeadDotProductAttention(
            num_heads=self.num_heads, kernel_init=_dense_init, name="MultiHeadDotProductAttention_1"
        )(y, y)
        x = x + y
        y = nn.LayerNorm(epsilon=1e-6, name="LayerNorm_2")(x)
        return x + MlpBlock(self.mlp_dim, name="MlpBlock_3")(y)


class PosEmbed(nn.Module):
    @nn.compact
    def __call__(self, x):  # f32[B,L,D]
        pe = self.param(
            "pos_embedding", nn.initializers.normal(stddev=0.02), (1,) + x.shape[-2:]
        )
        return x + pe


class Transformer(nn.Module):
    depth: int
    num_heads: int
    mlp_dim: int

    @nn.compact
    def __call__(self, x):
        x = PosEmbed(name="posembed_input")(x)
        for i in range(self.depth):
            x = EncoderBlock(self.num_heads, self.mlp_dim, name=f"encoderblock_{i}")(x)
        return nn.LayerNorm(epsilon=1e-6, name="encoder_norm")(x)


class ViTEncoder(nn.Module):
    """ViT-Ti/16 encoder. f32[B,H,W,C] (any H, W, C) -> f32[B,out_features].

    ``normalize=True`` maps inputs from [0, 1] to [-1, 1], the preprocessing the public
    ViT-Ti/16 weights were trained with; the policy sets it when pretrained weights are used.
    """

    out_features: int = 512
    image_size: int = PRETRAINED_VIT_SIZE
    patch_size: int = VIT_PATCH
    width: int = 192
    depth: int = 12
    num_heads: int = 3
    mlp_dim: int = 768
    normalize: bool = False
    impl: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = resize_to(x.astype(jnp.float32), self.image_size)
        if self.normalize:
            x = x * 2.0 - 1.0
        x = Conv2D(
            self.width,
            self.patch_size,
            self.patch_size,
            impl=self.impl,
            kernel_init=nn.initializers.lecun_normal(),
            name="embedding",
        )(x)
        b = x.shape[0]
        x = x.reshape(b, -1, self.width)  # f32[B,P,192], P = (image_size/16)^2 (196 at 224)
        cls = self.param("cls", nn.initializers.zeros, (1, 1, self.width))
        x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, self.width)), x], axis=1)
        x = Transformer(self.depth, self.num_heads, self.mlp_dim, name="Transformer")(x)
        return nn.Dense(self.out_features, kernel_init=_dense_init, name="head")(x[:, 0])


def vit_param_count(in_channels: int, out_features: int = 512, image_size: int = 224,
                    patch: int = 16, width: int = 192, depth: int = 12, mlp: int = 768) -> int:
    """Parameter count of :class:`ViTEncoder` by hand (used by the tests and the summary)."""
    tokens = (image_size // patch) ** 2 + 1
    embed = patch * patch * in_channels * width + width
    block = (2 * width) + (3 * (width * width + width)) + (width * width + width) + (2 * width) \
        + (width * mlp + mlp) + (mlp * width + width)
    return embed + width + tokens * width + depth * block + 2 * width + width * out_features + out_features


def adapt_patch_kernel(kernel: np.ndarray, in_channels: int) -> np.ndarray:
    """Adapt an RGB patch kernel f32[p,p,3,D] to ``in_channels`` inputs (timm ``adapt_input_conv``).

    1 channel: sum over RGB (a grey image gives the same embedding); C != 3 otherwise: repeat the
    RGB filters cyclically and rescale by 3/C so the embedding scale is preserved.
    """
    c = kernel.shape[2]
    if in_channels == c:
        return kernel
    if c != 3:
        raise ValueError(f"can only adapt 3-channel patch kernels, got {c}")
    if in_channels == 1:
        return kernel.sum(axis=2, keepdims=True)
    reps = -(-in_channels // 3)
    return np.tile(kernel, (1, 1, reps, 1))[:, :, :in_channels] * (3.0 / in_channels)


def check_vit_weights_file(path: str | os.PathLike) -> str:
    """Return ``path`` as a string, or raise FileNotFoundError explaining that nothing is downloaded."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"ViT-tiny weights not found at {path!r}. fsaavn_jax does no network download: obtain a "
            "ViT-Ti/16 224px checkpoint in vit_jax .npz format (e.g. the Google 'augreg' "
            "Ti_16-...-res_224.npz used by timm's vit_tiny_patch16_224) and pass its local path, "
            "or use the from-scratch ViT (no weights file)."
        )
    return path


def load_vit_npz(path: str | os.PathLike, params: Any) -> Any:
    """Return ``params`` (a :class:`ViTEncoder` param tree) with ViT-Ti/16 weights from ``path``.

    ``path`` is a local ``.npz`` in the ``vit_jax`` naming (e.g. Google's augreg
    ``Ti_16-i21k-300ep-...-res_224.npz``). Every parameter except ``head`` (512 outputs, newly
    initialised) must be present with a matching shape; the RGB patch kernel is adapted to the
    input's channel count. This function never downloads anything: fetch the file yourself.
    """
    path = check_vit_weights_file(path)
    with np.load(path) as f:
        stored = {k: np.asarray(f[k]) for k in f.files}
    # Only the shapes and dtypes of ``params`` are read (and ``head`` passed through), so this also
    # runs inside a traced init (the trainer's seeds are vmapped): the file's arrays become constants.
    flat = flatten_dict(params, sep="/")
    missing, bad = [], []
    out = {}
    for key, value in flat.items():
        if key.startswith("head/"):
            out[key] = value
            continue
        if key not in stored:
            missing.append(key)
            continue
        w = stored[key]
        if key == "embedding/kernel":
            w = adapt_patch_kernel(w, value.shape[2])
        if w.shape != value.shape:
            bad.append(f"{key}: file {w.shape} vs model {value.shape}")
            continue
        out[key] = jnp.asarray(w, dtype=value.dtype)
    if missing or bad:
        raise ValueError(
            f"{path!r} is not a ViT-Ti/16 224px vit_jax checkpoint: missing {missing[:5]}"
            f"{'...' if len(missing) > 5 else ''}, mismatched {bad[:5]}"
        )
    return unflatten_dict(out, sep="/")
