"""How far an FSA fusion's attention is from uniform (paper Eq. 1, the readings of docs/fusion.md).

Eq. 1 attends over N tokens ``X`` f32[N,w] (Q = K = V = e; the tokens depend on the reading:
N = 1024 scalar features for ``fsa``/``fsa-cat``, 2 modality tokens for ``fsa2``, 4 or 8 slices
for ``fsa4``/``fsa8``) with ``A = softmax(L)``, ``L = sigmoid(W1 Q) sigmoid(W2 K)^T / sqrt(d)``
f32[N,N]. A uniform A (every row 1/N) averages the tokens, ``A X = 1 mean_j(X_j)``, whatever the
input: the fusion then adds no context. Per sample, :func:`uniformity_from_attention` returns

* ``entropy``: the mean over rows i of H(A_i) / log N, in [0, 1]; 1 is uniform, 0 one-hot.
  ``entropy_min``: the least-uniform row's.
* ``ratio``: the largest over rows of max_j A_ij / min_j A_ij, computed as
  exp(max_j L_ij - min_j L_ij) (softmax cancels the normaliser; no 0/0 when a weight
  underflows); 1 is uniform. ``log_ratio`` is its log (finite where ``ratio`` overflows).
* ``dev``: max over tokens i and features c of |(A X)_ic - mean_j X_jc|: how far the attended
  value is from the plain average (for ``fsa``, |A e - mean(e)|, max over the 1024 features).
  ``dev_rel``: ``dev / max_ic |X_ic - mean_j X_jc|``, in [0, 1] because each row of A X is a
  convex combination of the tokens; 0 is uniform (or constant tokens), 1 is as far as any
  attention can move it (e.g. A = I).

With one token (``fsa2`` blind) the attention is trivially uniform: entropy 1, ratio 1, dev 0.

:func:`policy_uniformity` runs a policy's fusion on encoder features (``ActorCritic.features``)
in chunks (the literal readings materialise N x N = 1M logits, 4 MB, per sample);
``experiments/attention_uniformity.py`` applies it to rollout observations of a trained run or of
freshly initialised policies.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsaavn_jax.models.fusion import ATTENTION_FUSIONS, Attention, make_fusion
from fsaavn_jax.models.policy import ActorCritic

STATS = ("entropy", "entropy_min", "ratio", "log_ratio", "dev", "dev_rel")


class Uniformity(NamedTuple):
    """Per-sample distance from uniform attention, each f32[B] (see the module docstring)."""

    entropy: jax.Array
    entropy_min: jax.Array
    ratio: jax.Array
    log_ratio: jax.Array
    dev: jax.Array
    dev_rel: jax.Array


def uniformity_from_attention(att: Attention) -> Uniformity:
    """Attention(tokens f32[B,N,w], logits f32[B,N,N]) -> Uniformity of f32[B]. Pure, jit-able."""
    tokens, logits = att.tokens, att.logits
    n = logits.shape[-1]
    logp = jax.nn.log_softmax(logits, axis=-1)  # f32[B,N,N]
    p = jnp.exp(logp)
    row_h = -jnp.sum(p * logp, axis=-1)  # f32[B,N], nats
    if n == 1:  # log 1 = 0: a single token's attention is 1, uniform by definition
        entropy = entropy_min = jnp.ones(logits.shape[:-2], logits.dtype)
    else:
        entropy = jnp.mean(row_h, axis=-1) / math.log(n)
        entropy_min = jnp.min(row_h, axis=-1) / math.log(n)
    log_ratio = jnp.max(jnp.max(logits, -1) - jnp.min(logits, -1), axis=-1)
    mean = jnp.mean(tokens, axis=-2, keepdims=True)  # f32[B,1,w]
    attended = jnp.einsum("...ij,...jc->...ic", p, tokens)
    dev = jnp.max(jnp.abs(attended - mean), axis=(-2, -1))
    spread = jnp.max(jnp.abs(tokens - mean), axis=(-2, -1))
    dev_rel = jnp.where(spread > 0, dev / jnp.where(spread > 0, spread, 1.0), 0.0)
    return Uniformity(entropy, entropy_min, jnp.exp(log_ratio), log_ratio, dev, dev_rel)


def fusion_uniformity(fusion: str, fusion_params: Any, audio: jax.Array, visual: jax.Array | None,
                      batch_size: int = 16) -> Uniformity:
    """The uniformity of fusion ``fusion`` (one of ``ATTENTION_FUSIONS``) with parameters
    ``fusion_params`` (the policy's ``params["fusion"]``) on encoder features audio f32[B,Da] and
    visual f32[B,Dv] (None: blind) -> Uniformity of f32[B].

    Evaluated ``batch_size`` samples at a time (``lax.map``), which bounds the memory of the
    literal readings' N x N logits to ``batch_size`` x 4 MB.

    Raises:
      ValueError: ``fusion`` has no attention (concat, emul, em) or is unknown.
    """
    if fusion not in ATTENTION_FUSIONS:
        raise ValueError(f"fusion {fusion!r} has no attention to measure; the attention fusions are "
                         f"{ATTENTION_FUSIONS}")
    module = make_fusion(fusion)

    def one(xs):  # one sample: audio f32[Da], visual f32[Dv] -> Uniformity of f32[]
        a, v = xs
        _, att = module.apply({"params": fusion_params}, a[None], None if v is None else v[None],
                              with_attention=True)
        return jax.tree_util.tree_map(lambda x: x[0], uniformity_from_attention(att))

    return jax.lax.map(one, (audio, visual), batch_size=min(batch_size, audio.shape[0]))


def policy_uniformity(policy: ActorCritic, params: Any, audio: jax.Array, visual: jax.Array | None,
                      fusion: str | None = None, batch_size: int = 16) -> Uniformity:
    """The uniformity of ``policy``'s fusion with network parameters ``params`` (``run.params(i)``,
    the tree with ``fusion``) on its encoder features audio f32[B,Da], visual f32[B,Dv] | None
    (``policy.apply({"params": params}, obs, method=ActorCritic.features)``) -> f32[B] each.

    ``fusion``: for a switch policy, which of its fusions (its own parameters under
    ``params["fusion"][fusion]``); for any other policy None or its own fusion.
    """
    cfg = policy.config
    if cfg.switch:
        if fusion not in cfg.fusions:
            raise ValueError(f"a switch policy over {cfg.fusions} needs fusion= one of them, got {fusion!r}")
        fusion_params = params["fusion"][fusion]
    else:
        if fusion not in (None, cfg.fusion):
            raise ValueError(f"the policy's fusion is {cfg.fusion!r}, not {fusion!r}")
        fusion = cfg.fusion
        fusion_params = params.get("fusion", {})
    return fusion_uniformity(fusion, fusion_params, audio, visual, batch_size)


def token_count(fusion: str, audio_dim: int = 512, visual_dim: int | None = 512) -> int:
    """N, the number of tokens fusion ``fusion`` attends over for these feature widths (from the
    module itself, ``jax.eval_shape``; nothing is computed)."""
    if fusion not in ATTENTION_FUSIONS:
        raise ValueError(f"fusion {fusion!r} has no attention; the attention fusions are {ATTENTION_FUSIONS}")
    audio = jax.ShapeDtypeStruct((1, audio_dim), jnp.float32)
    visual = None if visual_dim is None else jax.ShapeDtypeStruct((1, visual_dim), jnp.float32)
    module = make_fusion(fusion)
    (_, att), _ = jax.eval_shape(
        lambda a, v: module.init_with_output(jax.random.PRNGKey(0), a, v, with_attention=True), audio, visual)
    return int(att.logits.shape[-1])


def summary(u: Uniformity) -> dict[str, dict[str, float]]:
    """{stat: {mean, min, median, max}} over the samples, as Python floats (for printing/JSON)."""
    out = {}
    for name in STATS:
        x = np.asarray(getattr(u, name), np.float64)
        out[name] = dict(mean=float(x.mean()), min=float(x.min()), median=float(np.median(x)),
                         max=float(x.max()))
    return out
