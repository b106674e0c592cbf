"""The AV-WaN policy (Chen et al., ICLR 2021) as a Flax module, with the masked waypoint head.

Layer specs from facebookresearch/sound-spaces ``ss_baselines/av_wan``: ``models/audio_cnn.py``
(``AudioCNN``), ``models/map_cnn.py`` (``MapCNN``), ``models/visual_cnn.py`` (``VisualCNN``),
``ppo/policy.py`` (``AudioNavBaselineNet``, ``Policy``) and ``ss_baselines/common/utils.py``
(``CategoricalNetWithMask``). Every CNN is three VALID convs with 32, 64, 32 channels (ReLU between
them, none after the third), PyTorch's channel-major Flatten, Linear ``hidden`` and ReLU:

* audio (``spectrogram`` f32[65,F,2]): 8x8/4, 4x4/2, 3x3/1; 5x5/2, 3x3/2, 3x3/1 when a side is
  below 30 (the 65 x 26 MP3D spectrogram). Replica 65x69 -> 15x16 -> 6x7 -> 4x5.
* geometric map (``gm`` f32[G,G,2]): 8x8/4, 4x4/2, 3x3/1 for G = 200 (-> 49 -> 23 -> 21);
  8x8/5, 4x4/4, 3x3/2 for G = 400 (-> 79 -> 19 -> 9); the reference asserts one of the two. The
  cpu protocol's pooled map (``MapConfig.gm_pool`` 2, G = 100) keeps the 200 map's layers
  (-> 24 -> 11 -> 9), not the reference's.
* acoustic map (``am`` f32[20,20,1]): 5x5/2, 3x3/1, 3x3/1 (-> 8 -> 6 -> 4).
* visual (``depth``/``rgb``): 8x8/4, 4x4/2, 3x3/1 (AV-WaN's own ``VisualCNN``, whose third stride
  is 1 and third width 32, unlike AV-Nav's 2 and 64). AV-WaN's train configs have
  ``SENSORS: ["DEPTH_SENSOR"]`` and ``ENCODE_DEPTH: False``, so the reference policy is blind
  (``is_blind``) and this module has no visual encoder either; CMHM (``cmhm.py``) uses this one.

The GRU (``RNNStateEncoder``, one layer, ``hidden`` units) reads the concatenation
[audio, gm, am] (3 x hidden; the visual part comes last when present, as ``forward``'s order).
The actor is ``CategoricalNetWithMask``: Linear(hidden, 81), orthogonal(0.01), zero bias; the
reference multiplies the softmax probabilities by the flattened ``action_map`` and lets
``Categorical(probs=...)`` renormalise, which is the softmax of the logits restricted to the
selectable cells. :func:`masked_logits` gives exactly that distribution as logits (masked cells
get ``MASKED_LOGIT``), so PPO's ``categorical`` / ``log_softmax`` sample from and score the masked
distribution with no other change. The critic is Linear(hidden, 1), orthogonal(1), zero bias.

Call convention (``ppo.py``'s, the same as ``policy.ActorCritic``'s)::

    new_hidden, logits, value = policy.apply(variables, hidden, (obs, done))
    hidden f32[B,H]; obs {"spectrogram" f32[T,B,65,F,2], "gm" f32[T,B,G,G,2], "am" f32[T,B,20,20,1],
    "action_map" f32[T,B,9,9,1], ...}; done bool[T,B] (done[t]: obs[t] starts an episode, the hidden
    state is zeroed before step t); logits f32[T,B,81] (masked), value f32[T,B].
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

from .encoders import CONV_IMPLS, CNNEncoder, audio_cnn_layers, cnn_output_hw
from .gru import ScannedGRU
from .initializers import orthogonal

# A masked cell's logit. Finite on purpose: with -inf, ``logits - max`` stays -inf and PPO's entropy
# term ``p * log p`` becomes 0 * -inf = NaN; with -1e9 the probability exp(-1e9 - lse) is exactly 0
# in float32, p * log p is exactly 0, and the gradient through ``where`` is 0 for masked cells.
MASKED_LOGIT = -1e9
MAP_CHANNELS = (32, 64, 32)  # AV-WaN's CNNs all use 32, 64, 32 (AV-Nav's third is 64)


def gm_cnn_layers(size: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(kernels, strides) of ``MapCNN(map_type='gm')`` for a G x G map (200 or 400), and of the
    200 map's layers for the cpu protocol's 100 (the 0.2 m cells of ``MapConfig.gm_pool`` 2)."""
    if size in (100, 200):
        return (8, 4, 3), (4, 2, 1)
    if size == 400:
        return (8, 4, 3), (5, 4, 2)
    raise ValueError(f"AV-WaN's geometric-map CNN is defined for 200 or 400 cells (MapCNN asserts; 100 for a "
                     f"map pooled 2 x 2), got {size}")


def am_cnn_layers() -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(kernels, strides) of ``MapCNN(map_type='am')``."""
    return (5, 3, 3), (2, 1, 1)


def avwan_visual_cnn_layers() -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(kernels, strides) of AV-WaN's ``VisualCNN`` (third stride 1, not AV-Nav's 2)."""
    return (8, 4, 3), (4, 2, 1)


def make_cnn(hw: tuple[int, int], layers, out_features: int, impl: str = "auto") -> CNNEncoder:
    """A 32-64-32 CNN + Linear(out_features) + ReLU for an H x W input, checked to fit."""
    kernels, strides = layers
    cnn_output_hw(hw[0], hw[1], kernels, strides)
    return CNNEncoder(kernels=kernels, strides=strides, channels=MAP_CHANNELS, out_features=out_features, impl=impl)


def action_mask(obs: Any) -> jax.Array:
    """bool[..., A] the selectable waypoints: the flattened ``action_map`` f32[..., M, M, 1] > 0
    (row-major, so index i * M + j is cell (i, j); ``WaypointEnv.action_mask``'s order)."""
    am = obs["action_map"]
    return am.reshape(am.shape[:-3] + (-1,)) > 0


def masked_logits(logits: jax.Array, mask: jax.Array) -> jax.Array:
    """f32[..., A] logits whose softmax is ``softmax(logits) * mask`` renormalised (the reference's
    ``CategoricalNetWithMask``); masked cells get ``MASKED_LOGIT``. ``mask`` bool[..., A] must keep
    at least one cell (the action map's centre, STOP, always is)."""
    return jnp.where(mask, logits, jnp.asarray(MASKED_LOGIT, logits.dtype))


@dataclasses.dataclass(frozen=True)
class WaypointNetConfig:
    """What the waypoint policies' configs share (AV-WaN here, CMHM in ``cmhm.py``), one owner per
    field; frozen and hashable (a Flax module field).

    Attributes:
      audio_shape: the spectrogram (65, 69, 2) Replica or (65, 26, 2) MP3D.
      gm_size: the side G of the ``gm`` observation (200; 400 for AV-WaN on MP3D; 100 pooled).
      action_map_size: the action map's side M; the masked head has M * M outputs.
      hidden_size: the encoders' output width and the GRU's (512).
      conv_impl: "auto" | "native" | "im2col" (``encoders.Conv2D``).
    """

    audio_shape: tuple[int, int, int] = (65, 69, 2)
    gm_size: int = 200
    action_map_size: int = 9
    hidden_size: int = 512
    conv_impl: str = "auto"

    def __post_init__(self):
        object.__setattr__(self, "audio_shape", tuple(int(v) for v in self.audio_shape))
        if self.conv_impl not in CONV_IMPLS:
            raise ValueError(f"conv_impl must be one of {CONV_IMPLS}, got {self.conv_impl!r}")
        gm_cnn_layers(self.gm_size)  # refuses a size MapCNN does not define

    switch = False  # no fusion switch: ppo.py passes no fusion_index

    @property
    def num_actions(self) -> int:
        return self.action_map_size ** 2

    @property
    def gru_input(self) -> int:
        """The GRU's input width: three branches of ``hidden_size`` in both policies."""
        return 3 * self.hidden_size

    def zero_obs(self, t: int, b: int) -> dict[str, jax.Array]:
        """Zero observations [t, b, ...] of the keys both policies read: ``spectrogram`` f32[t,b,65,F,2],
        ``gm`` f32[t,b,G,G,2] and ``action_map`` f32[t,b,M,M,1], all ones (every cell selectable)."""
        m = self.action_map_size
        return {
            "spectrogram": jnp.zeros((t, b) + self.audio_shape, jnp.float32),
            "gm": jnp.zeros((t, b, self.gm_size, self.gm_size, 2), jnp.float32),
            "action_map": jnp.ones((t, b, m, m, 1), jnp.float32),
        }


@dataclasses.dataclass(frozen=True)
class AVWaNConfig(WaypointNetConfig):
    """Static shapes of the AV-WaN policy: ``WaypointNetConfig``'s (9 x 9 action map by default)
    and the acoustic map.

    Attributes:
      am_size: the acoustic-map crop side (20).
    """

    am_size: int = 20

    @property
    def name(self) -> str:
        return f"avwan+gm{self.gm_size}+am{self.am_size}+{self.audio_shape[0]}x{self.audio_shape[1]}"


def leading_axes(obs: Any):
    """(the observations' leading axes ([T, B] or [B]), a function f32[*lead, ...] -> f32[prod(lead), ...])."""
    lead = obs["spectrogram"].shape[:-3]
    return lead, (lambda x: x.astype(jnp.float32).reshape((-1,) + x.shape[len(lead):]))


class WaypointPolicy(nn.Module):
    """What AV-WaN and CMHM share after their encoders: ``embed(obs)`` f32[T,B,3H] (the subclass's)
    -> GRU -> the actor's logits over the action map, masked to the waypoints it allows, and the
    critic. (hidden f32[B,H], (obs [T,B,...], done bool[T,B])) -> (hidden, masked logits
    f32[T,B,M*M], value f32[T,B]). A subclass's ``setup`` builds its encoders and calls ``heads``."""

    def heads(self, c: WaypointNetConfig) -> None:
        self.gru = ScannedGRU(c.hidden_size)
        self.actor = nn.Dense(c.num_actions, kernel_init=orthogonal(0.01), bias_init=nn.initializers.zeros)
        self.critic = nn.Dense(1, kernel_init=orthogonal(1.0), bias_init=nn.initializers.zeros)

    def __call__(self, hidden: jax.Array, xs: tuple[Any, jax.Array]):
        obs, done = xs
        hidden, states = self.gru(hidden, (self.embed(obs), done))
        logits = masked_logits(self.actor(states), action_mask(obs))
        return hidden, logits, self.critic(states)[..., 0]

    @staticmethod
    def initialize_carry(batch: int, hidden_size: int = 512) -> jax.Array:
        """Zero hidden state f32[batch, hidden_size]."""
        return ScannedGRU.initialize_carry(batch, hidden_size)


class AVWaNPolicy(WaypointPolicy):
    """``WaypointPolicy`` with AV-WaN's encoders: spectrogram, geometric map ``gm`` and acoustic map ``am``."""

    config: AVWaNConfig = AVWaNConfig()

    def setup(self):
        c = self.config
        self.audio_encoder = make_cnn(c.audio_shape[:2], audio_cnn_layers(*c.audio_shape[:2]), c.hidden_size,
                                      c.conv_impl)
        self.gm_encoder = make_cnn((c.gm_size, c.gm_size), gm_cnn_layers(c.gm_size), c.hidden_size, c.conv_impl)
        self.am_encoder = make_cnn((c.am_size, c.am_size), am_cnn_layers(), c.hidden_size, c.conv_impl)
        self.heads(c)

    def embed(self, obs: Any) -> jax.Array:
        """f32[..., 3H]: [audio, gm, am] features (``AudioNavBaselineNet.forward``'s order)."""
        lead, flat = leading_axes(obs)
        x = jnp.concatenate([self.audio_encoder(flat(obs["spectrogram"])), self.gm_encoder(flat(obs["gm"])),
                             self.am_encoder(flat(obs["am"]))], axis=-1)
        return x.reshape(lead + x.shape[-1:])

    def dummy_obs(self, t: int = 1, b: int = 1) -> dict[str, jax.Array]:
        """Zero observations [t, b, ...] with the keys this policy reads: ``WaypointNetConfig.zero_obs``
        and the acoustic map ``am`` f32[t,b,A,A,1]."""
        c = self.config
        return {**c.zero_obs(t, b), "am": jnp.zeros((t, b, c.am_size, c.am_size, 1), jnp.float32)}

    def init_variables(self, key: jax.Array, batch: int = 1):
        """{"params": ...} from zero observations (``ppo.make_train``'s init)."""
        obs = self.dummy_obs(1, batch)
        return self.init(key, self.initialize_carry(batch, self.config.hidden_size),
                         (obs, jnp.zeros((1, batch), bool)))
