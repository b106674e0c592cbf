"""The FSAAVN actor-critic (paper section 4, Fig. 2) and every variant of the paper's tables.

obs --> visual encoder (unless blind) --+
    --> audio encoder ------------------+--> fusion --> GRU 512 --> actor Linear 4 (logits)
                                                               \\-> critic Linear 1 (value)

Configuration (:class:`PolicyConfig`, frozen and hashable so it can be a Flax module field):

* ``fusion``: ``"fsa"`` (default, the literal reading of Eq. 1) | ``"concat"`` (SoundSpaces) |
  ``"emul"`` | ``"em"`` | the other FSA readings ``"fsa2"`` (two tokens), ``"fsa-cat"`` ((+) as
  concatenation, a 2048-wide GRU input), ``"fsa4"`` / ``"fsa8"`` (4 / 8 tokens); see
  :mod:`fsaavn_jax.models.fusion` and docs/fusion.md. ``"switch"`` with
  ``fusions=(...)``: a ``FusionSwitch`` over those fusions whose branch is chosen by the traced
  ``fusion_index`` argument of ``apply``, the parameter superset of a fusion sweep
  (:func:`embed_in_switch`, :func:`extract_from_switch`).
* ``encoder``: ``"cnn"`` (default, SoundSpaces CNNs) | ``"vit-v"`` / ``"capsule-v"`` (that encoder
  for vision, CNN for audio: the paper's "-V" rows) | ``"vit"`` / ``"capsule"`` (for both).
  ``vit_weights``: a local ViT-Ti/16 ``.npz`` loaded into every ViT of the policy: the visual one
  of "vit-v" (the paper's pretrained "ViT-V"), both of "vit" (its "ViT" row: both encoders
  pretrained); none: trained from scratch ("ViTScratch").
* ``modality``: ``"depth"`` (default) | ``"rgb"`` | ``"rgbd"`` | ``"blind"`` (no visual encoder).
* ``audio_shape``: (65, 69, 2) Replica or (65, 26, 2) MP3D (``env="replica"|"mp3d"`` in
  :func:`make_policy`).
* ``precision``: ``"f32"`` (default) | ``"bf16"``: the CNN encoders' and the GRU input's products
  with bf16 operands and f32 accumulation (:mod:`fsaavn_jax.models.precision`; CNN encoders only).

Call convention (time-major, PureJaxRL style)::

    new_hidden, logits, value = policy.apply(params, hidden, (obs, done))
    hidden f32[B,512];  obs: {"depth": f32[T,B,128,128,1], "rgb": u8[T,B,128,128,3],
    "spectrogram": f32[T,B,65,W,2]} (only the keys the modality needs; a NamedTuple works too);
    done bool[T,B]: done[t] marks obs[t] as the first observation of an episode, so the hidden
    state is zeroed *before* step t;  logits f32[T,B,4] (STOP, FORWARD, LEFT, RIGHT);  value f32[T,B].
    A switch policy takes ``fusion_index=i32[]`` too: ``policy.apply(params, hidden, (obs, done),
    fusion_index=k)`` is fusion ``config.fusions[k]``.

Heads as SoundSpaces (``CategoricalNet``, ``CriticHead``): actor orthogonal(gain 0.01), critic
orthogonal(gain 1), zero biases.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn
from flax.traverse_util import flatten_dict

from .capsule import CapsuleEncoder, min_capsule_size
from .encoders import (
    CONV_IMPLS,
    MODALITIES,
    audio_input,
    make_audio_cnn,
    make_visual_cnn,
    visual_channels,
    visual_input,
)
from .fusion import FUSIONS, FusionSwitch, fused_dim, make_fusion, switch_dim
from .gru import ScannedGRU
from .initializers import orthogonal
from .precision import PRECISIONS
from .vit import PRETRAINED_VIT_SIZE, VIT_PATCH, ViTEncoder, check_vit_weights_file, load_vit_npz

ENCODERS = ("cnn", "vit-v", "vit", "capsule-v", "capsule")
ENV_AUDIO_SHAPES = {"replica": (65, 69, 2), "mp3d": (65, 26, 2)}
ACTIONS = ("STOP", "FORWARD", "LEFT", "RIGHT")


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    fusion: str = "fsa"
    encoder: str = "cnn"
    modality: str = "depth"
    audio_shape: tuple[int, int, int] = ENV_AUDIO_SHAPES["replica"]
    visual_shape: tuple[int, int] = (128, 128)
    hidden_size: int = 512
    num_actions: int = len(ACTIONS)
    conv_impl: str = "auto"  # "auto" (im2col on CPU, native elsewhere) | "native" | "im2col"
    fsa_impl: str = "taylor"  # "taylor" (O(N), exact to f32) | "direct" (O(N^2) reference)
    vit_weights: str | None = None  # local ViT-Ti/16 .npz for every ViT encoder; never downloaded
    fusions: tuple[str, ...] = ()  # the branches of fusion "switch" (empty otherwise)
    precision: str = "f32"  # "bf16": bf16 operands, f32 accumulation in the CNNs' and GRU input's products
    capsule_size: int = 128  # the side every capsule encoder resizes its input to (paper appendix A: 128)
    vit_size: int = 224  # the side every ViT encoder resizes its input to: (vit_size/16)^2 patches (paper: 224)

    def __post_init__(self):
        object.__setattr__(self, "audio_shape", tuple(int(v) for v in self.audio_shape))
        object.__setattr__(self, "visual_shape", tuple(int(v) for v in self.visual_shape))
        object.__setattr__(self, "fusions", tuple(self.fusions))
        if self.fusion == "switch":
            bad = [f for f in self.fusions if f not in FUSIONS]
            if not self.fusions or bad or len(set(self.fusions)) != len(self.fusions):
                raise ValueError(f"fusion 'switch' needs fusions: distinct names from {FUSIONS}, got {self.fusions}")
        elif self.fusions:
            raise ValueError(f"fusions={self.fusions} is only for fusion 'switch' (got fusion {self.fusion!r})")
        for name, value, allowed in (
            ("fusion", self.fusion, FUSIONS + ("switch",)),
            ("encoder", self.encoder, ENCODERS),
            ("modality", self.modality, MODALITIES),
            ("conv_impl", self.conv_impl, CONV_IMPLS),
            ("fsa_impl", self.fsa_impl, ("taylor", "direct")),
            ("precision", self.precision, PRECISIONS),
        ):
            if value not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
        if self.precision != "f32" and self.encoder != "cnn":
            raise ValueError(f"precision {self.precision!r} covers the CNN encoders only (the ViT and capsule "
                             f"encoders run in f32), got encoder {self.encoder!r}")
        if self.capsule_size < min_capsule_size():
            raise ValueError(f"capsule_size must be at least {min_capsule_size()}, got {self.capsule_size}")
        if self.vit_size < VIT_PATCH or self.vit_size % VIT_PATCH:
            raise ValueError(f"vit_size must be a positive multiple of the {VIT_PATCH}-px patch, got {self.vit_size}")
        if self.vit_weights is not None and self.vit_size != PRETRAINED_VIT_SIZE:
            raise ValueError(f"vit_weights are {PRETRAINED_VIT_SIZE}-px weights (their position embeddings hold "
                             f"{(PRETRAINED_VIT_SIZE // VIT_PATCH) ** 2} patches): vit_size must be "
                             f"{PRETRAINED_VIT_SIZE}, got {self.vit_size}")
        if self.vit_weights is not None and not self.vit_encoders:
            raise ValueError("vit_weights needs a ViT encoder (encoder 'vit-v' or 'vit'), got encoder "
                             f"{self.encoder!r} with modality {self.modality!r}")

    @property
    def blind(self) -> bool:
        return self.modality == "blind"

    @property
    def visual_kind(self) -> str | None:
        """Visual encoder type (cnn | vit | capsule), None when blind."""
        return None if self.blind else self.encoder.split("-")[0]

    @property
    def audio_kind(self) -> str:
        return self.encoder if self.encoder in ("vit", "capsule") else "cnn"

    def encoders_of(self, kind: str) -> tuple[str, ...]:
        """Names of the policy's encoders ("visual_encoder", "audio_encoder") of ``kind`` (cnn, vit, capsule)."""
        kinds = (("visual_encoder", self.visual_kind), ("audio_encoder", self.audio_kind))
        return tuple(name for name, k in kinds if k == kind)

    @property
    def vit_encoders(self) -> tuple[str, ...]:
        """Names of the policy's ViT encoders, those that ``vit_weights`` initialises."""
        return self.encoders_of("vit")

    @property
    def switch(self) -> bool:
        """The fusion is a ``FusionSwitch`` chosen by a traced index."""
        return self.fusion == "switch"

    @property
    def gru_input(self) -> int:
        """Width of the fused features the GRU reads."""
        visual = None if self.blind else self.hidden_size
        if self.switch:
            return switch_dim(self.fusions, self.hidden_size, visual)
        return fused_dim(self.fusion, self.hidden_size, visual)

    @property
    def name(self) -> str:
        fusion = f"switch({'|'.join(self.fusions)})" if self.switch else self.fusion
        bf16 = "" if self.precision == "f32" else f"+{self.precision}"
        # An encoder's input side when it is not the paper's, so that two runs differing only there differ in name.
        kind = self.encoder.split("-")[0]
        side, paper = {"vit": (self.vit_size, PRETRAINED_VIT_SIZE), "capsule": (self.capsule_size, 128)}.get(kind, (0, 0))
        encoder = f"{self.encoder}@{side}px" if side != paper and self.encoders_of(kind) else self.encoder
        return f"{fusion}+{encoder}+{self.modality}+{self.audio_shape[0]}x{self.audio_shape[1]}{bf16}"


def _make_encoder(kind: str, hw: tuple[int, int], audio: bool, cfg: PolicyConfig, normalize=False):
    if kind == "cnn":
        maker = make_audio_cnn if audio else make_visual_cnn
        return maker(hw[0], hw[1], impl=cfg.conv_impl, out_features=cfg.hidden_size, precision=cfg.precision)
    if kind == "vit":
        return ViTEncoder(out_features=cfg.hidden_size, image_size=cfg.vit_size, impl=cfg.conv_impl, normalize=normalize)
    if kind == "capsule":
        return CapsuleEncoder(out_features=cfg.hidden_size, image_size=cfg.capsule_size, impl=cfg.conv_impl)
    raise ValueError(kind)


class ActorCritic(nn.Module):
    """(hidden f32[B,512], (obs [T,B,...], done bool[T,B])) -> (hidden, logits f32[T,B,4], value f32[T,B])."""

    config: PolicyConfig = PolicyConfig()

    def setup(self):
        cfg = self.config
        if not cfg.blind:
            self.visual_encoder = _make_encoder(
                cfg.visual_kind, cfg.visual_shape, False, cfg, normalize=cfg.vit_weights is not None
            )
        self.audio_encoder = _make_encoder(cfg.audio_kind, cfg.audio_shape[:2], True, cfg)
        if cfg.switch:
            self.fusion = FusionSwitch(cfg.fusions, cfg.fsa_impl)
        else:
            self.fusion = make_fusion(cfg.fusion, cfg.fsa_impl)
        self.gru = ScannedGRU(cfg.hidden_size, precision=cfg.precision)
        self.actor = nn.Dense(
            cfg.num_actions, kernel_init=orthogonal(0.01),
            bias_init=nn.initializers.zeros,
        )
        self.critic = nn.Dense(
            1, kernel_init=orthogonal(1.0), bias_init=nn.initializers.zeros
        )

    def features(self, obs: Any) -> tuple[jax.Array, jax.Array | None]:
        """The encoders alone, what the fusion reads: obs [L..., H, W, C] (any leading dims L) ->
        (audio f32[prod(L), hidden], visual f32[prod(L), hidden] or None when blind), flattened
        over the leading dims (``policy.apply(v, obs, method=ActorCritic.features)``)."""
        spec = audio_input(obs)
        lead = spec.shape[:-3]
        flat = lambda x: x.reshape((-1,) + x.shape[len(lead):])  # noqa: E731
        audio = self.audio_encoder(flat(spec))
        visual = None
        if not self.config.blind:
            visual = self.visual_encoder(flat(visual_input(obs, self.config.modality)))
        return audio, visual

    def embed(self, obs: Any, fusion_index: jax.Array | None = None) -> jax.Array:
        """Encoders + fusion on any leading dims: obs [..., H, W, C] -> f32[..., gru_input].

        ``fusion_index`` i32[]: the branch of a switch policy (required for one, refused otherwise).
        """
        cfg = self.config
        if cfg.switch != (fusion_index is not None):
            raise ValueError("a switch policy needs fusion_index, and only a switch policy takes one "
                             f"(fusion {cfg.fusion!r}, fusion_index {fusion_index!r})")
        lead = audio_input(obs).shape[:-3]
        audio, visual = self.features(obs)
        fused = self.fusion(audio, visual, fusion_index) if cfg.switch else self.fusion(audio, visual)
        return fused.reshape(lead + fused.shape[-1:])

    def __call__(self, hidden: jax.Array, xs: tuple[Any, jax.Array], fusion_index: jax.Array | None = None):
        obs, done = xs
        return self.recurrent(hidden, self.embed(obs, fusion_index), done)

    def recurrent(self, hidden: jax.Array, emb: jax.Array, done: jax.Array):
        """GRU and heads on fused features: (hidden f32[B,H], emb f32[T,B,F], done bool[T,B]) ->
        (hidden f32[B,H], logits f32[T,B,A], value f32[T,B])."""
        hidden, states = self.gru(hidden, (emb, done))  # f32[B,H], f32[T,B,H]
        logits = self.actor(states)
        value = self.critic(states)[..., 0]
        return hidden, logits, value

    @staticmethod
    def initialize_carry(batch: int, hidden_size: int = 512) -> jax.Array:
        """Zero hidden state f32[batch, hidden_size]."""
        return ScannedGRU.initialize_carry(batch, hidden_size)


def make_policy(
    fusion: str = "fsa",
    encoder: str = "cnn",
    modality: str = "depth",
    env: str | tuple[int, int, int] = "replica",
    **kwargs,
) -> ActorCritic:
    """Build the policy. ``env``: "replica" | "mp3d" or an explicit spectrogram shape (H, W, 2).

    Extra keyword arguments go to :class:`PolicyConfig` (conv_impl, fsa_impl, vit_weights, ...).
    """
    if isinstance(env, str):
        if env not in ENV_AUDIO_SHAPES:
            raise ValueError(f"env must be one of {tuple(ENV_AUDIO_SHAPES)} or a shape, got {env!r}")
        audio_shape = ENV_AUDIO_SHAPES[env]
    else:
        audio_shape = tuple(env)
    return ActorCritic(PolicyConfig(fusion, encoder, modality, audio_shape, **kwargs))


def apply_in_chunks(policy: ActorCritic, variables, hidden: jax.Array, xs: tuple[Any, jax.Array],
                    chunk: int, **index):
    """``policy.apply(variables, hidden, xs, **index)`` with the encoders and fusion run over
    chunks of ``chunk`` samples in a loop, each chunk's activations recomputed in the backward
    pass (``jax.checkpoint``) instead of stored. Same values and gradients (up to float rounding).

    xs: (obs [T,B,...], done bool[T,B]); ``chunk`` must divide T*B. Why: it bounds the memory
    of a backward pass to one chunk's activations (the encoders' activations and im2col patches
    are about 7 MB per sample at the paper's sizes, 5 GB for a 150 x 5 minibatch, and far more
    with the ViT, whose backward pass at 640 samples did not fit in 24 GB), at the price of a
    second forward pass of the encoders (its cost: docs/benchmarks.md, ``--encoder-chunk``).
    """
    obs, done = xs
    t, b = done.shape
    if (t * b) % chunk:
        raise ValueError(f"the encoder chunk ({chunk}) must divide the {t} x {b} samples")
    chunks = jax.tree_util.tree_map(lambda x: x.reshape((-1, chunk) + x.shape[2:]), obs)
    embed = jax.checkpoint(lambda o: policy.apply(variables, o, method=ActorCritic.embed, **index))
    emb = jax.lax.map(embed, chunks)  # f32[T*B/chunk, chunk, F]
    return policy.apply(variables, hidden, emb.reshape(t, b, -1), done, method=ActorCritic.recurrent)


def dummy_obs(config: PolicyConfig, t: int = 1, b: int = 1) -> dict[str, jax.Array]:
    """Zero observations [t, b, ...] with exactly the keys the modality reads."""
    h, w = config.visual_shape
    obs = {"spectrogram": jnp.zeros((t, b) + config.audio_shape, jnp.float32)}
    if config.modality in ("depth", "rgbd"):
        obs["depth"] = jnp.zeros((t, b, h, w, 1), jnp.float32)
    if config.modality in ("rgb", "rgbd"):
        obs["rgb"] = jnp.zeros((t, b, h, w, 3), jnp.uint8)
    return obs


def init_policy(policy: ActorCritic, key: jax.Array, batch: int = 1):
    """Initialise the variables ({"params": ...}); loads ``vit_weights`` into every ViT encoder.

    The audio ViT gets the same weights, its RGB patch kernel adapted to the two ears
    (``vit.adapt_patch_kernel``). Only the visual ViT maps its input from [0, 1] to [-1, 1], the
    range the weights were trained on: a log-magnitude spectrogram has no such range to map.
    """
    cfg = policy.config
    if cfg.vit_weights is not None:
        check_vit_weights_file(cfg.vit_weights)  # fail before the (slow) init
    obs = dummy_obs(cfg, 1, batch)
    done = jnp.zeros((1, batch), bool)
    # A switch computes every branch, so any index creates every parameter.
    index = {"fusion_index": jnp.zeros((), jnp.int32)} if cfg.switch else {}
    variables = policy.init(key, policy.initialize_carry(batch, cfg.hidden_size), (obs, done), **index)
    if cfg.vit_weights is not None:
        params = dict(variables["params"])
        for name in cfg.vit_encoders:
            params[name] = load_vit_npz(cfg.vit_weights, params[name])
        variables = {**variables, "params": params}
    return variables


def count_params(tree: Any) -> int:
    """Total number of scalars in a pytree of arrays (or ShapeDtypeStructs)."""
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


def count_layers(tree: Any) -> int:
    """Number of parameterised leaf modules (Conv, Dense, LayerNorm, GRU, ...) in a param tree.

    A module counts once if it holds at least one array directly (e.g. a Conv's kernel+bias, or
    the ViT's class token).
    """
    flat = flatten_dict(tree)
    return len({path[:-1] for path in flat})


def summarize(config: PolicyConfig) -> dict[str, Any]:
    """Parameter and layer counts per part, without running the network (``jax.eval_shape``)."""
    policy = ActorCritic(config)
    index = {"fusion_index": jnp.zeros((), jnp.int32)} if config.switch else {}
    shapes = jax.eval_shape(
        lambda k: policy.init(
            k, policy.initialize_carry(1, config.hidden_size),
            (dummy_obs(config), jnp.zeros((1, 1), bool)), **index,
        ),
        jax.random.key(0),
    )["params"]
    parts = {name: (count_params(sub), count_layers(sub)) for name, sub in shapes.items()}
    return {
        "name": config.name,
        "params": count_params(shapes),
        "layers": count_layers(shapes),
        "parts": parts,
        "gru_input": config.gru_input,
        "visual_channels": visual_channels(config.modality),
    }


# --- the parameter superset of a fusion switch -----------------------------------------------
#
# A switch policy over fusions (f_0, ..., f_K-1) has every part of the standalone policies: the
# same encoders, GRU and heads (the GRU's input weights ``w_ih`` with W = ``gru_input`` rows, the
# widest fusion's), and under ``fusion`` the parameters of each fusion that has any. Fusion k's
# standalone parameters embed in it with everything that fusion does not use set to zero: the
# ``w_ih`` rows past its own width (the switch pads its output with zeros there) and the other
# fusions' weights (their branches are not selected). Those zeros receive exactly zero gradients,
# so Adam's moments and updates stay exactly zero, and the switch trains as the standalone policy
# does, up to float rounding; ``extract_from_switch`` then drops only zeros. These functions work
# on any tree laid out like the parameters (Adam's ``mu`` and ``nu`` too), with or without
# leading (seed) axes.


def embed_in_switch(params: dict, fusion: str, like: dict) -> dict:
    """Fusion ``fusion``'s standalone parameter tree in the layout of the switch tree ``like``.

    ``like``: the switch policy's parameters or their shapes (``jax.eval_shape``), without leading
    axes; ``params`` may have leading axes (e.g. [S] seeds), which the result keeps.

    Raises:
      ValueError: ``params`` and ``like`` are not the same network up to the fusion.
    """
    if set(params) - {"fusion"} != set(like) - {"fusion"}:
        raise ValueError(f"{sorted(params)} and {sorted(like)} are not the same network up to the fusion")
    w = params["gru"]["w_ih"]  # f32[..., D_k, 3H]
    lead = w.shape[:-2]
    zeros = lambda tree: jax.tree_util.tree_map(lambda x: jnp.zeros(lead + x.shape, x.dtype), tree)  # noqa: E731
    out = {name: sub for name, sub in params.items() if name != "fusion"}
    pad = like["gru"]["w_ih"].shape[0] - w.shape[-2]
    if pad < 0 or like["gru"]["w_ih"].shape[1] != w.shape[-1]:
        raise ValueError(f"GRU input weights {w.shape[-2:]} do not fit in the switch's {like['gru']['w_ih'].shape}")
    out["gru"] = {**params["gru"], "w_ih": jnp.concatenate([w, jnp.zeros(lead + (pad, w.shape[-1]), w.dtype)], -2)}
    if "fusion" in like:
        out["fusion"] = {f: params["fusion"] if f == fusion else zeros(sub) for f, sub in like["fusion"].items()}
    return out


def extract_from_switch(params: dict, fusion: str, gru_input: int) -> dict:
    """Fusion ``fusion``'s standalone tree (GRU input width ``gru_input``) out of a switch tree.

    The inverse of :func:`embed_in_switch` when what it drops is zero (``switch_residue``).
    """
    out = {name: sub for name, sub in params.items() if name != "fusion"}
    out["gru"] = {**params["gru"], "w_ih": params["gru"]["w_ih"][..., :gru_input, :]}
    if fusion in params.get("fusion", {}):
        out["fusion"] = params["fusion"][fusion]
    return out


def switch_residue(params: dict, fusion: str, gru_input: int) -> list[jax.Array]:
    """The parts of a switch tree that fusion ``fusion`` does not use (zero in a faithful embedding)."""
    rest = [params["gru"]["w_ih"][..., gru_input:, :]]
    rest += [leaf for f, sub in params.get("fusion", {}).items() if f != fusion
             for leaf in jax.tree_util.tree_leaves(sub)]
    return rest
