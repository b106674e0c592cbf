"""CNN encoders of the SoundSpaces AV-Nav baseline, with two interchangeable conv implementations.

Reference: SoundSpaces ``ss_baselines/av_nav/models/visual_cnn.py`` (``VisualCNN``) and
``audio_cnn.py`` (``AudioCNN``); paper section 4 and appendix A ("Conv8x8, Conv4x4, Conv3x3 and a
512-dim linear layer").

Architecture, exactly as in SoundSpaces (no padding, "VALID"):

* visual: conv 8x8/4 (32) -> ReLU -> conv 4x4/2 (64) -> ReLU -> conv 3x3/2 (64) -> Flatten ->
  Linear 512 -> ReLU. Note the *third* stride is 2 in SoundSpaces' ``VisualCNN`` (habitat's
  ``SimpleCNN`` uses 1). For 128x128 inputs the spatial sizes are 128 -> 31 -> 14 -> 6.
* audio: the same, but the third stride is 1, and when either spectrogram side is below 30 bins
  (the 65x26 MP3D spectrogram) the kernels/strides become 5x5/2, 3x3/2, 3x3/1.
  Replica 65x69 -> 15x16 -> 6x7 -> 4x5; MP3D 65x26 -> 31x11 -> 15x5 -> 13x3.
* no ReLU after the last conv (SoundSpaces comments it out);
* Flatten uses PyTorch's channel-major (C, H, W) order so that a SoundSpaces state dict can be
  ported by transposing kernels only (conv OIHW -> HWIO, linear (out, in) -> (in, out)).

Initialisation: SoundSpaces' ``layer_init`` calls ``nn.init.kaiming_normal_(w,
nn.init.calculate_gain("relu"))``. The second positional argument of ``kaiming_normal_`` is the
leaky-ReLU slope ``a``, not a gain, so it draws N(0, std^2) with
``std = sqrt(2 / (1 + a^2)) / sqrt(fan_in)`` and ``a = sqrt(2)``, i.e. variance ``(2/3)/fan_in``
(not the ``2/fan_in`` that passing a ReLU gain suggests). We reproduce what the code does:
``variance_scaling(2/3, "fan_in", "normal")`` (untruncated normal, as torch), zero biases.

Two conv implementations share one parameter layout (``kernel`` f32[k,k,Cin,Cout] HWIO, ``bias``
f32[Cout], the same names as ``flax.linen.Conv``):

* ``"native"``: ``lax.conv_general_dilated``;
* ``"im2col"``: k*k strided slices concatenated on the channel axis, then one matmul. On the CPU it is
  faster than XLA's native convolution (measured: docs/benchmarks.md, "The networks alone" and
  "B=640"). Where the stride divides the
  kernel (8x8/4, 4x4/2, ViT 16x16/16) the input is first folded into stride x stride blocks
  (space-to-depth), so 4 slices instead of 64 build the same patches (per-layer timings of both
  forms: docs/benchmarks.md, "Convolutions: the space-to-depth gather moves into the previous conv").

``"auto"`` picks im2col on the CPU backend and native elsewhere (cuDNN convs are fast).

On top of im2col, :class:`CNNEncoder` chains conv0 -> conv1 "phase-major" where conv1's stride
divides its kernel (the visual and Replica audio CNNs): conv0 writes its output already folded
into conv1's 2x2 blocks, so that fold is no separate strided gather (and scatter, backward).
Measured per layer and per pair, forward+backward, interleaved in one run
(``experiments/roofline.py --only conv_layers``, docs/benchmarks.md session 4): im2col with
space-to-depth is the fastest of (im2col s2d, im2col k*k slices, native CNHW, native NHWC) for
each 8x8/4 and 4x4/2 layer, k*k-slice im2col for the 3x3 layers, and the chained pair beats the
unchained one, so that is the default.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn
from jax import lax

from fsaavn_jax.envs.avnav import MODALITIES  # the observation sets the env serves (their owner)

# What SoundSpaces' layer_init actually draws: kaiming_normal_(w, a=sqrt(2)) -> var = (2/3)/fan_in.
from .initializers import soundspaces_kaiming
from .precision import Dense, check_precision, matmul
from .precision import conv as precision_conv

CONV_IMPLS = ("auto", "native", "im2col")


def resolve_conv_impl(impl: str = "auto") -> str:
    """Map ``"auto"`` to ``"im2col"`` on CPU and ``"native"`` on other backends."""
    if impl not in CONV_IMPLS:
        raise ValueError(f"conv impl must be one of {CONV_IMPLS}, got {impl!r}")
    if impl == "auto":
        return "im2col" if jax.default_backend() == "cpu" else "native"
    return impl


def uses_channels_first(impl: str = "auto", channels_first: bool | None = None) -> bool:
    """Whether a :class:`CNNEncoder` with these settings runs channel-major: by default when its
    convs are im2col. Its conv outputs (e.g. captured intermediates) are then f32[C,B,H,W]."""
    return resolve_conv_impl(impl) == "im2col" if channels_first is None else channels_first


def conv_output_dim(size: int, kernel: int, stride: int) -> int:
    """Output side of a VALID conv (SoundSpaces ``conv_output_dim`` with padding 0, dilation 1)."""
    return (size - kernel) // stride + 1


def visual_cnn_layers(height: int, width: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(kernels, strides) of SoundSpaces ``VisualCNN``; it has no size-dependent branch."""
    del height, width
    return (8, 4, 3), (4, 2, 2)


def audio_cnn_layers(height: int, width: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(kernels, strides) of SoundSpaces ``AudioCNN``: smaller kernels if a side is below 30."""
    if height < 30 or width < 30:
        return (5, 3, 3), (2, 2, 1)
    return (8, 4, 3), (4, 2, 1)


def cnn_output_hw(height: int, width: int, kernels: Sequence[int], strides: Sequence[int]):
    """Spatial size after the conv stack, e.g. (6, 6) for a 128x128 visual input."""
    h, w = height, width
    for k, s in zip(kernels, strides):
        h, w = conv_output_dim(h, k, s), conv_output_dim(w, k, s)
    if h < 1 or w < 1:
        raise ValueError(f"input {height}x{width} too small for kernels {kernels}, strides {strides}")
    return h, w


def _patch_layout(kernel: jax.Array, stride: int, space_to_depth: bool):
    """(kmat f32[k*k*C,F], kb): the kernel as the patch matrix's right factor, in the column order
    the patches are built in; ``kb`` is the kernel size in stride x stride blocks when the patches
    are built from space-to-depth blocks, else None (plain k*k strided slices, HWIO order)."""
    k, k2, c, f = kernel.shape
    assert k == k2, "square kernels only"
    s = stride
    if space_to_depth and s > 1 and k % s == 0:
        kb = k // s
        # Column order (a, b, i', j', c): row offset a*s+i', column offset b*s+j'.
        kmat = kernel.reshape(kb, s, kb, s, c, f).transpose(0, 2, 1, 3, 4, 5)
        return kmat.reshape(k * k * c, f), kb
    return kernel.reshape(k * k * c, f), None


def _patches(x: jax.Array, kernel: jax.Array, stride: int, space_to_depth: bool, channels_first: bool):
    """(patches, kmat, (ho, wo)): the im2col patch matrix of x f32[N,H,W,C] as f32[N,Ho,Wo,k*k*C],
    or of x f32[C,N,H,W] (``channels_first``) as f32[k*k*C,N,Ho,Wo], with the kernel matrix
    f32[k*k*C,F] whose rows are in the same order (:func:`_patch_layout`)."""
    k = kernel.shape[0]
    h_axis = 2 if channels_first else 1  # W is the next axis; channels are axis 0 or -1
    c_axis = 0 if channels_first else -1
    h, w = x.shape[h_axis], x.shape[h_axis + 1]
    ho, wo = conv_output_dim(h, k, stride), conv_output_dim(w, k, stride)
    s = stride

    def window(v, i, j, step):  # the Ho x Wo grid starting at row i, column j, every step-th
        v = lax.slice_in_dim(v, i, i + step * (ho - 1) + 1, step, axis=h_axis)
        return lax.slice_in_dim(v, j, j + step * (wo - 1) + 1, step, axis=h_axis + 1)

    kmat, kb = _patch_layout(kernel, stride, space_to_depth)
    if kb is not None:
        hb, wb = ho - 1 + kb, wo - 1 + kb  # blocks needed (covers exactly the rows/cols used)
        if channels_first:
            c, n = x.shape[:2]
            xb = x[:, :, : hb * s, : wb * s].reshape(c, n, hb, s, wb, s)
            xb = xb.transpose(3, 5, 0, 1, 2, 4).reshape(s * s * c, n, hb, wb)  # (i', j', c) rows
        else:
            n, c = x.shape[0], x.shape[-1]
            xb = x[:, : hb * s, : wb * s, :].reshape(n, hb, s, wb, s, c)
            xb = xb.transpose(0, 1, 3, 2, 4, 5).reshape(n, hb, wb, s * s * c)  # (i', j', c) inner
        parts = [window(xb, a, b, 1) for a in range(kb) for b in range(kb)]
    else:
        parts = [window(x, i, j, s) for i in range(k) for j in range(k)]
    patches = parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=c_axis)
    return patches, kmat, (ho, wo)


def im2col_conv(x: jax.Array, kernel: jax.Array, stride: int, space_to_depth: bool = True,
                precision: str = "f32") -> jax.Array:
    """VALID conv as patches @ kernel. x f32[N,H,W,C], kernel f32[k,k,C,F] -> f32[N,Ho,Wo,F].

    Plain form: k*k strided slices of x concatenated on channels, in (row offset, column offset,
    channel) order, which is the row-major flattening of an HWIO kernel, then one matmul.

    When the stride divides the kernel (8/4, 4/2, and the ViT's 16/16) and ``space_to_depth``,
    x is first folded into s x s blocks, f32[N,H/s,W/s,s*s*C]; the conv becomes a (k/s)x(k/s)
    stride-1 conv on the blocks, so (k/s)^2 slices (4 instead of 64 for the 8x8/4 layer) build
    the same patch matrix with its columns permuted, and the kernel is permuted to match. Same
    values and FLOPs, far fewer ops for XLA to compile.
    """
    patches, kmat, _ = _patches(x, kernel, stride, space_to_depth, channels_first=False)
    return matmul(patches, kmat, precision)


def im2col_conv_cnhw(x: jax.Array, kernel: jax.Array, stride: int, space_to_depth: bool = True,
                     precision: str = "f32") -> jax.Array:
    """:func:`im2col_conv` on channel-major activations: x f32[C,N,H,W] -> f32[F,N,Ho,Wo].

    The same patches and kernel matrix, built transposed: patches f32[k*k*C, N*Ho*Wo] with the
    long axis contiguous, and y = kmat^T @ patches. Why: the weight gradient contracts over the
    long N*Ho*Wo axis, and XLA's CPU matmul runs that contraction far faster when the long axis
    is the columns of the (row-major) patch matrix than when it is the rows; the 4x4/2 layer and
    the whole visual CNN are faster for it (experiments/roofline.py; docs/benchmarks.md, "Session
    3: faster convolutions and GRU, and what bounds the rate" and "Design measurements behind the
    code").
    """
    patches, kmat, (ho, wo) = _patches(x, kernel, stride, space_to_depth, channels_first=True)
    f, n = kernel.shape[-1], x.shape[1]
    y = matmul(kmat.T, patches.reshape(kmat.shape[0], n * ho * wo), precision)
    return y.reshape(f, n, ho, wo)


# --- Phase-major chaining: a conv writes its output already folded for the next conv ----------
#
# When the next conv's stride s2 divides its kernel, that conv folds its input into s2 x s2
# blocks (space-to-depth) before building its patches. On channel-major activations that fold is
# a strided gather (the innermost output axis reads every s2-th input element) and, in the
# backward pass, its inverse scatter; both run well below the memory stream rate. Instead the
# producing conv can order its patch matrix's columns so that its matmul writes the output
# directly in the folded layout: the fold then moves into the producer's patch-building fusion,
# which is a gather anyway, and the consumer's patches are stride-1 windows. Same products, same
# FLOPs, same values; the parameters are untouched (only how the kernel matrix's rows are
# ordered changes). Measured per layer pair in experiments/roofline.py (docs/benchmarks.md,
# session 4).
#
# The folded ("phase-major") layout of an activation X f32[C,N,H,W] with factor s is
# f32[C*s*s, N, H/s, W/s], row (c, p, q), element [(c,p,q), n, u, v] = X[c, n, s*u+p, s*v+q].


_PHASE_CHAIN_DEFAULT = [True]


@contextlib.contextmanager
def phase_chain_default(on: bool):
    """Within this block, encoders built with ``phase_chain=None`` chain (on) or not (off) when
    they are traced, so that a benchmark can compare both in one process without new config
    fields (experiments/bench_train.py --phase-chain on off). Restored on exit."""
    before = _PHASE_CHAIN_DEFAULT[0]
    _PHASE_CHAIN_DEFAULT[0] = bool(on)
    try:
        yield
    finally:
        _PHASE_CHAIN_DEFAULT[0] = before


def phase_chainable(next_kernel: int | None, next_stride: int | None) -> bool:
    """Whether a conv followed by a (next_kernel, next_stride) conv can hand it a folded input:
    the next stride must exceed 1 and divide its kernel (8/4, 4/2; not 3/2 or 3/1)."""
    return bool(next_kernel and next_stride and next_stride > 1 and next_kernel % next_stride == 0)


def next_blocks(ho: int, wo: int, next_kernel: int, next_stride: int) -> tuple[int, int]:
    """(hb, wb): the s x s blocks of an ho x wo activation that a VALID (next_kernel, next_stride)
    conv reads, s = next_stride dividing next_kernel; rows/columns past hb*s are never read."""
    kb = next_kernel // next_stride
    return (conv_output_dim(ho, next_kernel, next_stride) - 1 + kb,
            conv_output_dim(wo, next_kernel, next_stride) - 1 + kb)


def im2col_conv_to_phase(x: jax.Array, kernel: jax.Array, stride: int, out_phase: int,
                         out_blocks: tuple[int, int], precision: str = "f32") -> jax.Array:
    """VALID conv of channel-major x f32[C,N,H,W] by kernel f32[k,k,C,F] (HWIO), written in the
    folded layout f32[F*s2*s2, N, hb, wb] (s2 = ``out_phase``, (hb, wb) = ``out_blocks``): element
    [(f,p,q), n, u, v] is the conv output Y[f, n, s2*u+p, s2*v+q]; only output rows/columns below
    s2*hb, s2*wb are computed (the next conv reads no others, :func:`next_blocks`).

    Output pixel row i = s2*u + p reads input row s*i + r = S*u + (s*p + r) with S = s*s2, so after
    folding x by S the input a patch element needs sits at block u + e//S, phase e%S with
    e = s*p + r < E = s*(s2-1) + k: a stride-1 window of the folded input. The patch matrix
    f32[k*k*C, s2*s2*N*hb*wb] has rows (r, t, c) (the HWIO kernel's own order) and columns
    (p, q, n, u, v), so ``kernel.reshape(k*k*C, F).T @ patches`` is already in the folded layout.
    """
    k, _, c, f = kernel.shape
    s, s2 = stride, out_phase
    hb, wb = out_blocks
    big = s * s2
    e = s * (s2 - 1) + k  # distinct (block offset, phase) pairs along each axis
    nofs = (e - 1) // big + 1  # block offsets 0..nofs-1
    n, h, w = x.shape[1:]
    nh, nw = hb + nofs - 1, wb + nofs - 1  # folded blocks read
    # Zero rows/columns past the input only complete the last block: a computed output row
    # i < s2*hb <= Ho reads input rows s*i + r <= H - 1, never the padding.
    x = jnp.pad(x, ((0, 0), (0, 0), (0, max(0, nh * big - h)), (0, max(0, nw * big - w))))
    x = x[:, :, : nh * big, : nw * big].reshape(c, n, nh, big, nw, big)
    xf = x.transpose(0, 3, 5, 1, 2, 4)  # f32[C, S, S, N, nh, nw]: (c, phase_r, phase_t)
    # Extended phases: xe[c, e_r, e_t, n, u, v] = folded input at block u + e_r//S, phase e_r%S.
    xe = jnp.stack([jnp.stack([xf[..., a:a + hb, b:b + wb] for b in range(nofs)], 1)
                    for a in range(nofs)], 1)  # f32[C, nofs, nofs, S, S, N, hb, wb]
    xe = xe.transpose(0, 1, 3, 2, 4, 5, 6, 7).reshape(c, nofs * big, nofs * big, n, hb, wb)
    parts = [xe[:, s * p: s * p + k, s * q: s * q + k] for p in range(s2) for q in range(s2)]
    patches = jnp.stack(parts, 3)  # f32[C, k, k, s2*s2, N, hb, wb]
    patches = patches.transpose(1, 2, 0, 3, 4, 5, 6).reshape(k * k * c, s2 * s2 * n * hb * wb)
    y = matmul(kernel.reshape(k * k * c, f).T, patches, precision)  # f32[F, s2*s2*N*hb*wb], columns (p, q, n, u, v)
    return y.reshape(f * s2 * s2, n, hb, wb)


def im2col_conv_from_phase(xb: jax.Array, kernel: jax.Array, stride: int, out_hw: tuple[int, int],
                           precision: str = "f32") -> jax.Array:
    """VALID conv of an input already folded by its stride s (xb f32[C*s*s, N, hb, wb], rows
    (c, p, q), as :func:`im2col_conv_to_phase` writes it), kernel f32[k,k,C,F] with s dividing k
    -> channel-major f32[F, N, ho, wo] (``out_hw``).

    In blocks the conv is (k/s) x (k/s) with stride 1: the patches are (k/s)^2 stride-1 windows of
    xb, rows (a, b, c, p, q) for kernel row s*a + p, column s*b + q; the kernel is permuted to match.
    """
    k, _, c, f = kernel.shape
    s = stride
    kb = k // s
    ho, wo = out_hw
    n = xb.shape[1]
    kmat = kernel.reshape(kb, s, kb, s, c, f).transpose(0, 2, 4, 1, 3, 5).reshape(k * k * c, f)
    parts = [xb[:, :, a:a + ho, b:b + wo] for a in range(kb) for b in range(kb)]
    patches = jnp.concatenate(parts, 0) if len(parts) > 1 else parts[0]
    y = matmul(kmat.T, patches.reshape(k * k * c, n * ho * wo), precision)
    return y.reshape(f, n, ho, wo)


def native_conv(x: jax.Array, kernel: jax.Array, stride: int,
                dimension_numbers=("NHWC", "HWIO", "NHWC"), precision: str = "f32") -> jax.Array:
    """VALID conv with ``lax.conv_general_dilated``. x f32[N,H,W,C] -> f32[N,Ho,Wo,F] (or the
    layout ``dimension_numbers`` names)."""
    return precision_conv(x, kernel, (stride, stride), dimension_numbers, precision)


class Conv2D(nn.Module):
    """Square VALID conv with a choice of implementation; params ``kernel`` (HWIO) and ``bias``.

    Input f32[..., H, W, C] (any leading batch dims) -> f32[..., Ho, Wo, features]; with
    ``channels_first``, f32[C, N, H, W] -> f32[features, N, Ho, Wo] (same params).

    Phase-major chaining (channel-major im2col only; same params, same values): ``out_phase`` s2
    > 1 writes the output folded for a next conv of stride s2, f32[features*s2*s2, N, hb, wb]
    with (hb, wb) = ``out_blocks`` (:func:`im2col_conv_to_phase`); ``in_phase`` says the input
    arrives folded by this conv's own stride, f32[C*s*s, N, H/s, W/s], and ``out_hw`` gives the
    output size (:func:`im2col_conv_from_phase`).

    ``precision``: ``"f32"`` or ``"bf16"`` (its product with bf16 operands and f32 accumulation,
    :mod:`fsaavn_jax.models.precision`), either implementation.
    """

    features: int
    kernel_size: int
    stride: int = 1
    impl: str = "auto"
    channels_first: bool = False
    kernel_init: Any = soundspaces_kaiming
    bias_init: Any = nn.initializers.zeros
    in_phase: bool = False
    out_phase: int = 1
    out_blocks: tuple[int, int] | None = None
    out_hw: tuple[int, int] | None = None
    precision: str = "f32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, s, p = self.kernel_size, self.stride, self.precision
        check_precision(p)
        cin = x.shape[0] if self.channels_first else x.shape[-1]
        if self.in_phase:
            cin //= s * s
        kernel = self.param("kernel", self.kernel_init, (k, k, cin, self.features))
        bias = self.param("bias", self.bias_init, (self.features,))
        im2col = resolve_conv_impl(self.impl) == "im2col"
        if self.in_phase or self.out_phase > 1:
            if not (im2col and self.channels_first):
                raise ValueError("phase-major chaining needs channel-major im2col convs")
            if self.in_phase and self.out_phase > 1:
                raise NotImplementedError("a conv both reading and writing folded activations")
            if self.in_phase:
                return im2col_conv_from_phase(x, kernel, s, self.out_hw, p) + bias[:, None, None, None]
            y = im2col_conv_to_phase(x, kernel, s, self.out_phase, self.out_blocks, p)
            return y + jnp.repeat(bias, self.out_phase ** 2)[:, None, None, None]  # rows (f, p, q)
        if self.channels_first:
            if im2col:
                y = im2col_conv_cnhw(x, kernel, s, precision=p)
            else:
                y = native_conv(x, kernel, s, ("CNHW", "HWIO", "CNHW"), p)
            return y + bias[:, None, None, None]
        lead = x.shape[:-3]
        x = x.reshape((-1,) + x.shape[-3:])
        y = im2col_conv(x, kernel, s, precision=p) if im2col else native_conv(x, kernel, s, precision=p)
        y = y + bias
        return y.reshape(lead + y.shape[1:])


class CNNEncoder(nn.Module):
    """SoundSpaces 3-conv CNN. f32[B,H,W,C] -> f32[B,out_features] (ReLU output, >= 0).

    ``kernels``/``strides`` come from :func:`visual_cnn_layers` or :func:`audio_cnn_layers`.
    Submodules: ``conv0``, ``conv1``, ``conv2``, ``linear``.

    ``channels_first`` (default: when the convs are im2col, i.e. on the CPU) runs the conv stack
    on channel-major activations f32[C,B,H,W] (see :func:`im2col_conv_cnhw` for why); the input
    is transposed once, and PyTorch's channel-major Flatten then needs only a swap of the two
    leading axes. Same params and values either way.

    ``phase_chain`` (default None: on with channel-major im2col, unless traced inside
    :func:`phase_chain_default` (False)) lets a conv whose successor's stride
    divides its kernel (conv0 -> conv1 of the visual and Replica audio CNNs: 8x8/4 then 4x4/2)
    write its output already folded for it (:func:`im2col_conv_to_phase`), so conv1 builds its
    patches from stride-1 windows without a space-to-depth gather of its own. That conv's output
    is then not in f32[C,B,H,W]; when the ``intermediates`` collection is mutable (Flax's
    ``capture_intermediates``, e.g. notebooks/features.ipynb) the encoder runs unchained, so
    captured conv outputs keep that layout. Same params and values either way.

    ``precision`` (``"f32"`` | ``"bf16"``): the convs' and the linear layer's products
    (:mod:`fsaavn_jax.models.precision`); same params either way.
    """

    kernels: tuple[int, ...] = (8, 4, 3)
    strides: tuple[int, ...] = (4, 2, 2)
    channels: tuple[int, ...] = (32, 64, 64)
    out_features: int = 512
    impl: str = "auto"
    channels_first: bool | None = None
    phase_chain: bool | None = None
    precision: str = "f32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        n = len(self.channels)
        cf = uses_channels_first(self.impl, self.channels_first)
        chain = self.phase_chain
        if chain is None:
            chain = _PHASE_CHAIN_DEFAULT[0] and cf and resolve_conv_impl(self.impl) == "im2col"
        chain = chain and not self.is_mutable_collection("intermediates")
        if cf:
            x = jnp.moveaxis(x, -1, 0)  # f32[C,B,H,W]
        h, w = x.shape[-2:] if cf else x.shape[-3:-1]
        folded = False  # whether x arrives folded by this layer's stride
        for i, (k, s, c) in enumerate(zip(self.kernels, self.strides, self.channels)):
            ho, wo = conv_output_dim(h, k, s), conv_output_dim(w, k, s)
            kw = dict(impl=self.impl, channels_first=cf, precision=self.precision, name=f"conv{i}")
            nxt = (self.kernels[i + 1], self.strides[i + 1]) if i + 1 < n else (None, None)
            if chain and not folded and phase_chainable(*nxt):
                kw.update(out_phase=nxt[1], out_blocks=next_blocks(ho, wo, *nxt))
            elif folded:
                kw.update(in_phase=True, out_hw=(ho, wo))
            x = Conv2D(c, k, s, **kw)(x)
            folded = "out_phase" in kw
            if i < n - 1:  # SoundSpaces: no ReLU after the last conv
                x = nn.relu(x)
            h, w = ho, wo
        # PyTorch Flatten of NCHW: channel-major order, for weight compatibility.
        if cf:
            x = jnp.swapaxes(x, 0, 1).reshape(x.shape[1], -1)
        else:
            x = jnp.moveaxis(x, -1, -3).reshape(x.shape[:-3] + (-1,))
        x = Dense(self.out_features, self.precision, kernel_init=soundspaces_kaiming,
                  bias_init=nn.initializers.zeros, name="linear")(x)
        return nn.relu(x)


def make_visual_cnn(height: int = 128, width: int = 128, impl: str = "auto", out_features: int = 512,
                    precision: str = "f32"):
    """The SoundSpaces ``VisualCNN`` for an HxW image."""
    kernels, strides = visual_cnn_layers(height, width)
    cnn_output_hw(height, width, kernels, strides)
    return CNNEncoder(kernels=kernels, strides=strides, out_features=out_features, impl=impl, precision=precision)


def make_audio_cnn(height: int = 65, width: int = 69, impl: str = "auto", out_features: int = 512,
                   precision: str = "f32"):
    """The SoundSpaces ``AudioCNN`` for an HxW spectrogram (65x69 Replica, 65x26 MP3D)."""
    kernels, strides = audio_cnn_layers(height, width)
    cnn_output_hw(height, width, kernels, strides)
    return CNNEncoder(kernels=kernels, strides=strides, out_features=out_features, impl=impl, precision=precision)


# ---------------------------------------------------------------------------------------------
# Observation -> encoder input (MODALITIES: envs.avnav's)


def _field(obs: Any, key: str) -> jax.Array:
    """Read a modality from a dict-like or attribute-style (NamedTuple/dataclass) observation."""
    if isinstance(obs, Mapping):
        return obs[key]
    return getattr(obs, key)


def visual_input(obs: Any, modality: str) -> jax.Array | None:
    """The visual encoder input for a modality, f32[..., H, W, C], or None when blind.

    depth: f32 depth in [0, 1] as given (C=1). rgb: u8 rgb / 255 (C=3). rgbd: concat
    [rgb / 255, depth] on channels (C=4), in SoundSpaces ``VisualCNN.forward`` order (rgb first).
    """
    if modality not in MODALITIES:
        raise ValueError(f"modality must be one of {MODALITIES}, got {modality!r}")
    parts = []
    if modality in ("rgb", "rgbd"):
        parts.append(_field(obs, "rgb").astype(jnp.float32) / 255.0)
    if modality in ("depth", "rgbd"):
        parts.append(_field(obs, "depth").astype(jnp.float32))
    if not parts:
        return None
    return parts[0] if len(parts) == 1 else jnp.concatenate(parts, axis=-1)


def visual_channels(modality: str) -> int:
    """Number of visual input channels: depth 1, rgb 3, rgbd 4, blind 0."""
    return {"depth": 1, "rgb": 3, "rgbd": 4, "blind": 0}[modality]


def audio_input(obs: Any) -> jax.Array:
    """The spectrogram, f32[..., 65, 69 or 26, 2], used as given (already log1p-compressed)."""
    return _field(obs, "spectrogram").astype(jnp.float32)
