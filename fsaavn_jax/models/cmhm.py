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
from jax import lax

from .avwan import (
    MAP_CHANNELS,
    WaypointNetConfig,
    action_mask,
    audio_cnn_layers,
    avwan_visual_cnn_layers,
    gm_cnn_layers,
    make_cnn,
    masked_logits,
)
from fsaavn_jax.envs.maps import mean_pool  # the map's pooling (MapConfig.gm_pool), applied to the mask

from .encoders import Conv2D, cnn_output_hw, visual_input
from .gru import ScannedGRU
from .initializers import orthogonal, soundspaces_kaiming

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


class ConvTranspose2D(nn.Module):
    """PyTorch ``ConvTranspose2d`` (padding 0, no output padding): f32[N,H,W,C] ->
    f32[N,(H-1)*sh+kh,(W-1)*sw+kw,features]. ``kernel`` f32[kh,kw,C,features] is torch's weight
    [C,features,kh,kw] transposed, so y[o, s*q + a] += x[i, q] * kernel[a, :, i, o] exactly (the
    dilated-input convolution with the flipped kernel)."""

    features: int
    kernel_size: tuple[int, int]
    strides: tuple[int, int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kh, kw = self.kernel_size
        fan_in = self.features * kh * kw  # torch: weight.size(1) * receptive field for ConvTranspose
        kernel = self.param("kernel", torch_default_uniform(fan_in), (kh, kw, x.shape[-1], self.features))
        bias = self.param("bias", torch_default_uniform(fan_in), (self.features,))
        y = lax.conv_general_dilated(x, jnp.flip(kernel, (0, 1)), (1, 1), ((kh - 1, kh - 1), (kw - 1, kw - 1)),
                                     lhs_dilation=self.strides, dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return y + bias


class _TorchConv(nn.Module):
    """VALID ``nn.Conv2d`` with a non-square kernel and PyTorch's default init (weights and bias)."""

    features: int
    kernel_size: tuple[int, int]
    strides: tuple[int, int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kh, kw = self.kernel_size
        fan_in = x.shape[-1] * kh * kw
        kernel = self.param("kernel", torch_default_uniform(fan_in), (kh, kw, x.shape[-1], self.features))
        bias = self.param("bias", torch_default_uniform(fan_in), (self.features,))
        y = lax.conv_general_dilated(x, kernel, self.strides, "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return y + bias


class _Stack(nn.Module):
    """A table of ``UPSAMPLING``/``DECODER`` layers, each followed by a ReLU (``relu_first``: one before too)."""

    layers: tuple
    relu_first: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.relu_first:
            x = nn.relu(x)
        for i, (f, k, s, transposed) in enumerate(self.layers):
            layer = ConvTranspose2D if transposed else _TorchConv
            x = nn.relu(layer(f, k, s, name=f"layer{i}")(x))
        return x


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


class CMHMPolicy(nn.Module):
    """(hidden f32[B,H], (obs [T,B,...], done bool[T,B])) -> (hidden, masked logits f32[T,B,M*M], value f32[T,B]).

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
        self.gru = ScannedGRU(c.hidden_size)
        self.actor = nn.Dense(c.num_actions, kernel_init=orthogonal(0.01), bias_init=nn.initializers.zeros)
        self.critic = nn.Dense(1, kernel_init=orthogonal(1.0), bias_init=nn.initializers.zeros)

    def _flat(self, obs: Any):
        spec = obs["spectrogram"].astype(jnp.float32)
        lead = spec.shape[:-3]
        return lead, (lambda x: x.astype(jnp.float32).reshape((-1,) + x.shape[len(lead):]))

    def embed(self, obs: Any) -> jax.Array:
        """f32[..., 3H]: [audio, audio-visual, visual] features (the reference's order)."""
        lead, flat = self._flat(obs)
        audio, mask = self.audio_autoencoder(flat(obs["spectrogram"]))
        mask = jax.vmap(mean_pool, in_axes=(0, None))(mask, self.config.mask_pool)  # as the map (gm_pool)
        av = self.audio_visual_encoder(jnp.concatenate([flat(obs["gm"]), mask], axis=-1))
        visual = self.visual_encoder(flat(visual_input(obs, self.config.modality)))
        x = jnp.concatenate([audio, av, visual], axis=-1)
        return x.reshape(lead + x.shape[-1:])

    def __call__(self, hidden: jax.Array, xs: tuple[Any, jax.Array]):
        obs, done = xs
        hidden, states = self.gru(hidden, (self.embed(obs), done))
        logits = masked_logits(self.actor(states), action_mask(obs))
        return hidden, logits, self.critic(states)[..., 0]

    def reconstruction(self, obs: Any) -> jax.Array:
        """The decoder's spectrogram f32[..., 65, F, 2] (the auxiliary branch)."""
        lead, flat = self._flat(obs)
        rec = self.audio_autoencoder.reconstruct(flat(obs["spectrogram"]))
        return rec.reshape(lead + rec.shape[1:])

    def reconstruction_loss(self, obs: Any) -> jax.Array:
        """f32[] the reference's auxiliary loss: MSE of the reconstruction against the spectrogram."""
        return jnp.mean((self.reconstruction(obs) - obs["spectrogram"].astype(jnp.float32)) ** 2)

    def _init_all(self, hidden, xs):
        self.reconstruction(xs[0])  # creates the decoder's parameters, which __call__ never uses
        return self(hidden, xs)

    @staticmethod
    def initialize_carry(batch: int, hidden_size: int = 512) -> jax.Array:
        return ScannedGRU.initialize_carry(batch, hidden_size)

    def dummy_obs(self, t: int = 1, b: int = 1) -> dict[str, jax.Array]:
        """Zero observations [t, b, ...] with the keys this policy reads (the centre cell selectable)."""
        c = self.config
        m = c.action_map_size
        obs = {
            "spectrogram": jnp.zeros((t, b) + c.audio_shape, jnp.float32),
            "gm": jnp.zeros((t, b, c.gm_size, c.gm_size, 2), jnp.float32),
            "action_map": jnp.ones((t, b, m, m, 1), jnp.float32),
        }
        if c.modality in ("depth", "rgbd"):
            obs["depth"] = jnp.zeros((t, b) + c.visual_shape + (1,), jnp.float32)
        if c.modality in ("rgb", "rgbd"):
            obs["rgb"] = jnp.zeros((t, b) + c.visual_shape + (3,), jnp.uint8)
        return obs

    def init_variables(self, key: jax.Array, batch: int = 1):
        """{"params": ...}, the decoder's included (``ppo.make_train``'s init)."""
        obs = self.dummy_obs(1, batch)
        return self.init(key, self.initialize_carry(batch, self.config.hidden_size),
                         (obs, jnp.zeros((1, batch), bool)), method=CMHMPolicy._init_all)
