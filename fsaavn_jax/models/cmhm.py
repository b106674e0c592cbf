"""The CMHM policy (Younes et al., RA-L 2023, "Catch Me If You Hear Me") as a Flax module.

Layer specs from robot-learning-freiburg/Dav-Nav ``baselines/dav_nav``: ``models/audio_autoencoder.py``
(``AudioAutoEncoder``), ``models/audio_visual_cnn.py`` (``AudioVisualCNN``) and ``ppo/policy.py``
(``AudioNavBaselineNet``), which reuses AV-WaN's ``VisualCNN``, GRU and ``CategoricalNetWithMask``
(``avwan.py`` here). Three branches, each ``hidden`` wide, concatenated (3 x hidden) into the GRU:

1. **Audio autoencoder** on the spectrogram f32[65,F,2]: the encoder is AV-WaN's audio CNN convs
   (32, 64, 32; no ReLU after the third), then Flatten, Linear(hidden), ReLU: the audio features.
   Its ``upsampling`` branch turns the *spectrogram itself* (not the encoder's output) into a
   2-channel G x G "mask" for the map branch: Replica (65 x 69) ConvT 8x8/3 (32) -> ReLU ->
   Conv 1x13 (2) -> ReLU: 200 x 212 -> 200 x 200; MP3D (65 x 26) ConvT (5,2)/(3,4) (32) -> ReLU ->
   ConvT (4,2)/(1,2) (32) -> ReLU -> Conv 1x5 (2) -> ReLU: 197 x 102 -> 200 x 204 -> 200 x 200.
   The ``decoder`` reconstructs the spectrogram from the encoder's conv output (for the optional
   auxiliary MSE loss): ReLU, ConvT 4x4/1 (64), ReLU, ConvT 10x10/1 (32), ReLU, ConvT 5x5/4 (2),
   ReLU (Replica: 4x5 -> 7x8 -> 16x17 -> 65x69); MP3D ReLU, ConvT 3x3/1 (64), ReLU, ConvT 3x3/2 (32),
   ReLU, ConvT (5,6)/2 (2), ReLU (13x3 -> 15x5 -> 31x11 -> 65x26).
2. **Audio-visual CNN** on [gm, mask] (4 channels, G = 200 in both of Dav-Nav's datasets): AV-WaN's
   geometric-map CNN (8x8/4, 4x4/2, 3x3/1; 32, 64, 32), Flatten, Linear(hidden), ReLU.
3. **Visual CNN** on depth (Dav-Nav's default ``ENCODE_DEPTH: True``, ``ENCODE_RGB: False``):
   AV-WaN's ``VisualCNN``.

GRU(3 x hidden -> hidden), masked actor over the M x M action map (Dav-Nav's default
``ACTION_MAP.MAP_SIZE`` is 3: 9 waypoints), critic: as ``avwan.py``. The auxiliary loss
(``aux_coef``) is 0 in Dav-Nav's default config and its train yamls do not set it, so it is left
out of the PPO loss here; :meth:`CMHMPolicy.reconstruction_loss` computes it for whoever wants it,
and the decoder's parameters exist (initialised, untrained) as they do in the reference.

Initialisation as the reference: ``layer_init`` (``soundspaces_kaiming``, zero bias) on the
encoder, the Linear layers and the map/visual CNNs; the ``upsampling`` and ``decoder`` layers
are not touched by ``layer_init`` (it only handles ``nn.Conv2d``/``nn.Linear``, and the upsampling
Sequential is not passed to it), so they keep PyTorch's default: weights and biases uniform in
+-1/sqrt(fan_in), fan_in as torch computes it (``out * kh * kw`` for a ConvTranspose2d weight).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np
from jax import lax

from .avwan import (
    MAP_CHANNELS,
    WaypointNetConfig,
    WaypointPolicy,
    audio_cnn_layers,
    avwan_visual_cnn_layers,
    gm_cnn_layers,
    leading_axes,
    make_cnn,
)
from fsaavn_jax.envs.maps import mean_pool  # the map's pooling (MapConfig.gm_pool), applied to the mask

from .encoders import Conv2D, cnn_output_hw, visual_input
from .initializers import soundspaces_kaiming
from .policy import dummy_obs  # reads only audio_shape, visual_shape and modality

# (features, (kh, kw), (sh, sw), transposed) of each layer; every layer is followed by a ReLU.
# "small": a spectrogram side below 30 (MP3D's 65 x 26), as the reference's branch.
UPSAMPLING = {
    "large": ((32, (8, 8), (3, 3), True), (2, (1, 13), (1, 1), False)),
    "small": ((32, (5, 2), (3, 4), True), (32, (4, 2), (1, 2), True), (2, (1, 5), (1, 1), False)),
}
DECODER = {  # the decoder also starts with a ReLU on the encoder's (un-ReLU'd) conv output
    "large": ((64, (4, 4), (1, 1), True), (32, (10, 10), (1, 1), True), (2, (5, 5), (4, 4), True)),
    "small": ((64, (3, 3), (1, 1), True), (32, (3, 3), (2, 2), True), (2, (5, 6), (2, 2), True)),
}


def spectrogram_branch(height: int, width: int) -> str:
    return "small" if height < 30 or width < 30 else "large"


def layer_output_hw(hw: tuple[int, int], layers) -> tuple[int, int]:
    """Spatial size after ``layers`` (VALID convs: (n - k) // s + 1; transposed: (n - 1) * s + k)."""
    h, w = hw
    for _, (kh, kw), (sh, sw), transposed in layers:
        if transposed:
            h, w = (h - 1) * sh + kh, (w - 1) * sw + kw
        else:
            h, w = (h - kh) // sh + 1, (w - kw) // sw + 1
    return h, w


def torch_default_uniform(fan_in: int):
    """PyTorch's default Conv/ConvTranspose init for weights and biases: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / math.sqrt(fan_in)

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


# Samples per chunk of the upsampling branch. Its activations are ~30 MB a sample (200 x 212 x 32
# floats and their neighbours); a PPO minibatch of 600 in one piece needs ~10 GB for the backward,
# and jaxlib 0.10.2's YNNPACK failed ("YNNPACK operation failed") on it. Chunks are rematerialised.
UPSAMPLING_CHUNK = 64


def conv_valid(x: jax.Array, kernel: jax.Array, bias: jax.Array | None = None) -> jax.Array:
    """Stride-1 VALID convolution without XLA's conv: f32[N,H,W,C], kernel f32[kh,kw,C,O] ->
    f32[N,H-kh+1,W-kw+1,O].

    Why not ``lax.conv_general_dilated``: on the CPU its kernel gradient for these shapes was ~10x
    slower than a matmul (docs/baselines.md, "CMHM's upsampling"). Where C <= O the kh*kw shifted
    windows are concatenated into patches (C*kh*kw columns, small here) and multiplied once;
    otherwise each input pixel is multiplied once by every tap, u = x @ K f32[N,H,W,kh*kw*O], and the
    output sums u's shifted windows (O*kh*kw small there). Every product is a 2-D matmul: with the
    pixels left as three batch-like axes, XLA's CPU dot, its bias add and its kernel gradient
    were 4-10x slower (same page); so ``bias`` f32[O], where given, is added to the 2-D product.
    """
    kh, kw, c, o = kernel.shape
    n, ho, wo = x.shape[0], x.shape[1] - kh + 1, x.shape[2] - kw + 1
    taps = [(a, b) for a in range(kh) for b in range(kw)]
    if c <= o:
        patches = jnp.concatenate([x[:, a:a + ho, b:b + wo] for a, b in taps], axis=-1)
        y = patches.reshape(-1, kh * kw * c) @ kernel.reshape(kh * kw * c, o)
        return (y if bias is None else y + bias).reshape(n, ho, wo, o)
    u = x.reshape(-1, c) @ kernel.transpose(2, 0, 1, 3).reshape(c, kh * kw * o)
    u = u.reshape(x.shape[:3] + (kh, kw, o))
    y = sum(u[:, a:a + ho, b:b + wo, a, b] for a, b in taps)
    return y if bias is None else y + bias


def transpose_phases(x: jax.Array, kernel: jax.Array, strides: tuple[int, int],
                     bias: jax.Array | None = None) -> jax.Array:
    """``nn.ConvTranspose2d`` (padding 0) in phase-major form: f32[N,H,W,C], kernel f32[kh,kw,C,O] ->
    z f32[N,P,Q,sh,sw,O] with y[sh*p + r, sw*q + c] = z[p, q, r, c], where y is the transposed
    convolution's output, f32[(H-1)*sh+kh, (W-1)*sw+kw] per channel, extended by zeros to P*sh x Q*sw.

    Why: the direct form, a convolution over the input dilated by the stride, multiplies mostly
    inserted zeros (8/9 of them for CMHM's 8x8/3 upsampling). Per axis, write the kernel tap
    a = j*s + r (the kernel zero-padded to J*s taps, J = ceil(k/s)); then
    y[s*p + r] = sum_j x[p - j] * k[j*s + r]: for each phase r a full correlation of x with J
    taps, so all s_h*s_w phases are the output channels of one J_h x J_w convolution of x padded
    by J - 1 (P = H + J_h - 1). Past (n-1)*s + k only the zero-padded taps meet x: y is 0 there
    (``bias`` f32[O] there, where given: it is added to every phase).
    """
    (kh, kw), (sh, sw) = kernel.shape[:2], strides
    c, o = kernel.shape[2:]
    jh, jw = -(-kh // sh), -(-kw // sw)
    k = jnp.pad(kernel, ((0, jh * sh - kh), (0, jw * sw - kw), (0, 0), (0, 0)))
    k = k.reshape(jh, sh, jw, sw, c, o)[::-1, :, ::-1]  # [j, r, j', r', C, O], taps flipped: a correlation
    k = k.transpose(0, 2, 4, 1, 3, 5).reshape(jh, jw, c, sh * sw * o)
    z = conv_valid(jnp.pad(x, ((0, 0), (jh - 1, jh - 1), (jw - 1, jw - 1), (0, 0))), k,
                   None if bias is None else jnp.tile(bias, sh * sw))
    return z.reshape(z.shape[:3] + (sh, sw, o))


def from_phases(z: jax.Array, hw: tuple[int, int]) -> jax.Array:
    """f32[N,P,Q,sh,sw,C] phase-major -> f32[N,h,w,C], the first h x w of the interleaved image."""
    n, p, q, sh, sw, c = z.shape
    return z.transpose(0, 1, 3, 2, 4, 5).reshape(n, p * sh, q * sw, c)[:, :hw[0], :hw[1]]


def conv_transpose(x: jax.Array, kernel: jax.Array, strides: tuple[int, int],
                   bias: jax.Array | None = None) -> jax.Array:
    """``nn.ConvTranspose2d`` (padding 0, no output padding): f32[N,H,W,C], kernel f32[kh,kw,C,O]
    (torch's [C,O,kh,kw] weight transposed), ``bias`` f32[O] -> f32[N,(H-1)*sh+kh,(W-1)*sw+kw,O]."""
    (kh, kw), (sh, sw) = kernel.shape[:2], strides
    return from_phases(transpose_phases(x, kernel, strides, bias), ((x.shape[1] - 1) * sh + kh, (x.shape[2] - 1) * sw + kw))


def row_conv_phases(z: jax.Array, kernel: jax.Array) -> jax.Array:
    """A 1 x K stride-1 convolution of an image given in phases: z f32[N,P,Q,sh,sw,C] (see
    :func:`transpose_phases`), kernel f32[1,K,C,O] -> phases f32[N,P,Q',sh,sw,O], Q' = Q - M + 1.

    Why: CMHM's upsampling ends ConvT -> ReLU -> Conv 1 x K; interleaving the ConvT's 32 channels
    into the 200 x 212 image costs a transpose of its largest tensor (and another in the backward).
    In phases, output column sw*q + r' reads input columns sw*q + r' + b = sw*(q + m) + r'':
    M = (sw + K - 2) // sw + 1 taps over q, the phases (r'', C) -> (r', O) mixed by
    K'[m, r'', r'] = k[sw*m + r'' - r'] (zero outside [0, K)); the row phases r ride along.
    """
    _, kw, c, o = kernel.shape
    n, p, q, sh, sw, _ = z.shape
    m_taps = (sw + kw - 2) // sw + 1
    tap = sw * np.arange(m_taps)[:, None, None] + np.arange(sw)[None, :, None] - np.arange(sw)[None, None, :]
    kk = jnp.where(((tap >= 0) & (tap < kw))[..., None, None], kernel[0][np.clip(tap, 0, kw - 1)], 0.0)
    kk = kk.transpose(1, 3, 0, 2, 4).reshape(sw * c, m_taps * sw * o)  # rows (r'', C), columns (m, r', O)
    u = (z.reshape(-1, sw * c) @ kk).reshape(n, p, q, sh, m_taps, sw, o)
    return sum(u[:, :, m:m + q - m_taps + 1, :, m] for m in range(m_taps))


class _LayerParams(nn.Module):
    """The ``kernel`` f32[kh,kw,C,features] and ``bias`` f32[features] of one layer, with PyTorch's
    default init (U(+-1/sqrt(fan_in)); fan_in of a ConvTranspose2d is ``features * kh * kw``, as
    torch computes it from its [C,features,kh,kw] weight). For a transposed layer the kernel is torch's
    weight transposed, so y[o, s*q + a] += x[i, q] * kernel[a, :, i, o] exactly."""

    features: int
    kernel_size: tuple[int, int]
    transposed: bool

    @nn.compact
    def __call__(self, in_channels: int) -> tuple[jax.Array, jax.Array]:
        kh, kw = self.kernel_size
        fan_in = (self.features if self.transposed else in_channels) * kh * kw
        init = torch_default_uniform(fan_in)
        return (self.param("kernel", init, (kh, kw, in_channels, self.features)),
                self.param("bias", init, (self.features,)))


def _divisor_at_most(n: int, cap: int) -> int:
    return max(d for d in range(1, min(n, cap) + 1) if n % d == 0)


class _Stack(nn.Module):
    """A table of ``UPSAMPLING``/``DECODER`` layers, each followed by a ReLU (``relu_first``: one
    before too): f32[N,H,W,C] -> f32[N,H',W',C'], run over chunks of at most ``chunk`` samples
    (a divisor of N), each rematerialised in the backward pass (``UPSAMPLING_CHUNK`` says why)."""

    layers: tuple
    relu_first: bool = False
    chunk: int = UPSAMPLING_CHUNK

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        weights, c = [], x.shape[-1]
        for i, (f, k, s, transposed) in enumerate(self.layers):
            if not transposed and tuple(s) != (1, 1):
                raise ValueError(f"layer {i}: conv_valid is stride 1, the tables' convs are; got {s}")
            weights.append(_LayerParams(f, k, transposed, name=f"layer{i}")(c))
            c = f

        def run(v):
            if self.relu_first:
                v = nn.relu(v)
            i = 0
            while i < len(self.layers):
                (kernel, bias), (_, k, s, transposed) = weights[i], self.layers[i]
                nxt = self.layers[i + 1] if i + 1 < len(self.layers) else None
                if transposed and nxt is not None and not nxt[3] and nxt[1][0] == 1:
                    # ConvT -> ReLU -> Conv 1 x K, kept in phases (row_conv_phases says why)
                    hw = ((v.shape[1] - 1) * s[0] + k[0], (v.shape[2] - 1) * s[1] + k[1] - nxt[1][1] + 1)
                    z = nn.relu(transpose_phases(v, kernel, s, bias))
                    kernel, bias = weights[i + 1]
                    v = nn.relu(from_phases(row_conv_phases(z, kernel), hw) + bias)
                    i += 2
                    continue
                v = nn.relu(conv_transpose(v, kernel, s, bias) if transposed else conv_valid(v, kernel, bias))
                i += 1
            return v

        n = x.shape[0]
        size = _divisor_at_most(n, self.chunk)
        if size == n:
            return run(x)
        y = lax.map(jax.checkpoint(run), x.reshape((n // size, size) + x.shape[1:]))
        return y.reshape((n,) + y.shape[2:])


class AudioAutoEncoder(nn.Module):
    """spectrogram f32[N,65,F,2] -> (features f32[N,hidden], mask f32[N,200,200,2]); ``reconstruct``
    gives the decoder's f32[N,65,F,2] too."""

    audio_shape: tuple[int, int, int]
    hidden_size: int
    conv_impl: str = "auto"

    def setup(self):
        h, w = self.audio_shape[:2]
        kernels, strides = audio_cnn_layers(h, w)
        self.encoder_hw = cnn_output_hw(h, w, kernels, strides)
        self.encoder = [Conv2D(c, k, s, impl=self.conv_impl, name=f"encoder{i}")
                        for i, (k, s, c) in enumerate(zip(kernels, strides, MAP_CHANNELS))]
        self.linear = nn.Dense(self.hidden_size, kernel_init=soundspaces_kaiming, bias_init=nn.initializers.zeros)
        branch = spectrogram_branch(h, w)
        self.upsampling = _Stack(UPSAMPLING[branch])
        self.decoder = _Stack(DECODER[branch], relu_first=True)

    def encode(self, x: jax.Array) -> jax.Array:
        """The encoder's conv output f32[N,h,w,32] (no ReLU after the last conv, as the reference)."""
        for i, conv in enumerate(self.encoder):
            x = conv(x)
            if i < len(self.encoder) - 1:
                x = nn.relu(x)
        return x

    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        z = self.encode(x)
        flat = jnp.moveaxis(z, -1, -3).reshape(z.shape[0], -1)  # PyTorch's channel-major Flatten
        return nn.relu(self.linear(flat)), self.upsampling(x)

    def reconstruct(self, x: jax.Array) -> jax.Array:
        return self.decoder(self.encode(x))


@dataclasses.dataclass(frozen=True)
class CMHMConfig(WaypointNetConfig):
    """Static shapes of the CMHM policy: ``avwan.WaypointNetConfig``'s (``gm_size`` must be 200, the
    upsampled mask's side, as in both of Dav-Nav's datasets, or 100 where the map is pooled 2 x 2
    and the mask with it) and the visual branch's.

    Attributes:
      action_map_size: M (3, Dav-Nav's default): M * M waypoints.
      visual_shape: the depth view (H, W).
      modality: the visual input (depth as Dav-Nav; rgb, rgbd allowed; never blind: the GRU reads 3 x hidden).
    """

    action_map_size: int = 3
    visual_shape: tuple[int, int] = (128, 128)
    modality: str = "depth"

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "visual_shape", tuple(int(v) for v in self.visual_shape))
        if self.modality not in ("depth", "rgb", "rgbd"):
            raise ValueError(f"CMHM's visual branch needs depth, rgb or rgbd, got {self.modality!r}")
        h, w = self.audio_shape[:2]
        up = layer_output_hw((h, w), UPSAMPLING[spectrogram_branch(h, w)])
        if up[0] != up[1] or up[0] % self.gm_size:
            raise ValueError(f"the upsampled {h}x{w} spectrogram is {up[0]}x{up[1]}, not the {self.gm_size}-cell "
                             "geometric map it is stacked with, nor a multiple (CMHM's layers are made for "
                             "65x69 / 65x26 and 200)")
        cnn_output_hw(*self.visual_shape, *avwan_visual_cnn_layers())

    @property
    def mask_pool(self) -> int:
        """How many upsampled cells per ``gm`` cell and side: 1, or 2 on the cpu protocol's map
        pooled 2 x 2 (``MapConfig.gm_pool``), where the mask is pooled as the map is."""
        h, w = self.audio_shape[:2]
        return layer_output_hw((h, w), UPSAMPLING[spectrogram_branch(h, w)])[0] // self.gm_size

    @property
    def name(self) -> str:
        return f"cmhm+{self.modality}+gm{self.gm_size}+{self.audio_shape[0]}x{self.audio_shape[1]}"


class CMHMPolicy(WaypointPolicy):
    """``WaypointPolicy`` with CMHM's encoders and its auxiliary reconstruction.

    obs: ``spectrogram`` f32[65,F,2], ``gm`` f32[200,200,2], ``depth`` f32[H,W,1] (or ``rgb``),
    ``action_map`` f32[M,M,1] (leading [T,B]).
    """

    config: CMHMConfig = CMHMConfig()

    def setup(self):
        c = self.config
        self.audio_autoencoder = AudioAutoEncoder(c.audio_shape, c.hidden_size, c.conv_impl)
        self.audio_visual_encoder = make_cnn((c.gm_size, c.gm_size), gm_cnn_layers(c.gm_size), c.hidden_size,
                                             c.conv_impl)
        self.visual_encoder = make_cnn(c.visual_shape, avwan_visual_cnn_layers(), c.hidden_size, c.conv_impl)
        self.heads(c)

    def embed(self, obs: Any) -> jax.Array:
        """f32[..., 3H]: [audio, audio-visual, visual] features (the reference's order)."""
        lead, flat = leading_axes(obs)
        audio, mask = self.audio_autoencoder(flat(obs["spectrogram"]))
        mask = jax.vmap(mean_pool, in_axes=(0, None))(mask, self.config.mask_pool)  # as the map (gm_pool)
        av = self.audio_visual_encoder(jnp.concatenate([flat(obs["gm"]), mask], axis=-1))
        visual = self.visual_encoder(flat(visual_input(obs, self.config.modality)))
        x = jnp.concatenate([audio, av, visual], axis=-1)
        return x.reshape(lead + x.shape[-1:])

    def reconstruction(self, obs: Any) -> jax.Array:
        """The decoder's spectrogram f32[..., 65, F, 2] (the auxiliary branch)."""
        lead, flat = leading_axes(obs)
        rec = self.audio_autoencoder.reconstruct(flat(obs["spectrogram"]))
        return rec.reshape(lead + rec.shape[1:])

    def reconstruction_loss(self, obs: Any) -> jax.Array:
        """f32[] the reference's auxiliary loss: MSE of the reconstruction against the spectrogram."""
        return jnp.mean((self.reconstruction(obs) - obs["spectrogram"].astype(jnp.float32)) ** 2)

    def _init_all(self, hidden, xs):
        self.reconstruction(xs[0])  # creates the decoder's parameters, which __call__ never uses
        return self(hidden, xs)

    def dummy_obs(self, t: int = 1, b: int = 1) -> dict[str, jax.Array]:
        """Zero observations [t, b, ...] with the keys this policy reads: ``WaypointNetConfig.zero_obs``
        and the views of its modality as the step agents' (``policy.dummy_obs``)."""
        return {**dummy_obs(self.config, t, b), **self.config.zero_obs(t, b)}

    def init_variables(self, key: jax.Array, batch: int = 1):
        """{"params": ...}, the decoder's included (``ppo.make_train``'s init)."""
        obs = self.dummy_obs(1, batch)
        return self.init(key, self.initialize_carry(batch, self.config.hidden_size),
                         (obs, jnp.zeros((1, batch), bool)), method=CMHMPolicy._init_all)
