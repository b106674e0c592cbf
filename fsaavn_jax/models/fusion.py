"""Audio-visual fusions compared in the paper (section 4, Fig. 2, Table 1): Concat, EMul, EM, FSA.

Every fusion module is called as ``fusion(audio, visual)`` with ``audio`` f32[B,Da] and ``visual``
f32[B,Dv] or ``None`` (blind agent), and returns f32[B,out_dim(...)].

* ``Concat``: the SoundSpaces baseline. SoundSpaces' ``AudioNavBaselineNet.forward`` appends the
  audio encoding *before* the visual one (``x = [audio_encoder(obs), visual_encoder(obs)]``), so
  the GRU input is ``[audio, visual]`` f32[B,1024]; blind: ``[audio]`` f32[B,512].
* ``EMul``: element-wise product ``audio * visual`` f32[B,512]; blind: ``audio``.
* ``EM``: element-wise mean ``(audio + visual) / 2`` f32[B,512]; blind: ``audio``.
* ``FSA``: feature self-attention, paper Eq. 1 (below); f32[B,1024]; blind f32[B,512].
* ``FSATwoToken`` (``fsa2``): the alternative reading of Eq. 1 with two tokens; f32[B,1024].
* ``FSA(combine="concat")`` (``fsa-cat``): the literal reading with ``(+)`` read as concatenation,
  ``[A e, e]`` f32[B,2048]; blind f32[B,1024].
* ``FSATokens`` (``fsa4``, ``fsa8``): Eq. 1 over T tokens of the 1024 vector (T consecutive
  slices of D/T features) with d = 256 query/key projections; f32[B,1024].
* ``FusionSwitch``: several of the above behind one *traced* index, so that a sweep over the fusion
  (paper Table 1) trains all of them in one compiled program (``fsaavn_jax.sweep``).

FSA, paper Eq. 1::

    e_o = softmax( sigmoid(W1 Q) sigmoid(W2 K)^T / sqrt(d) ) V  (+)  V,   Q = K = V = e_i,  d = 256

No code was released, so this is our reading. ``e_i = [f_I, f_B]`` f32[B,N], N = 1024, in the
paper's order (visual first; the order is immaterial up to a permutation of W1/W2/GRU weights).
Each of the N latent features is a scalar token: ``a = sigmoid(W1 e)`` and ``b = sigmoid(W2 e)``
are N-vectors (W1, W2 f32[N,N] dense "weight matrices", no bias), the attention matrix is the
rank-1 N x N matrix ``A = softmax_j(a_i b_j / sqrt(d))`` (1024 x 1024, as the paper's figure),
``(+)`` is addition, and ``e_o = A e + e``. With scalar tokens there is no key dimension, so
``d = 256`` enters only as the temperature 1/sqrt(d) = 1/16 (in the token readings, fsa2, fsa4,
fsa8, it is the query/key width).

W1, W2 use Flax's default lecun-normal init (the paper gives none).

A consequence of this reading: the logits lie in [0, 1/16], so within a row the attention weights
differ by at most a factor e^(1/16) ~ 1.065 and, for any weights,
``|A e - mean(e)| <= (e^(1/16) - 1) * mean|e - mean(e)|``: ``A e`` stays within 6.5 % of the
features' spread from ``mean(e)``; FSA is then close to ``e + mean(e)`` plus a learned, small
re-weighting. That is what Eq. 1 gives with scalar tokens; in the token readings the logits span
(0, 16) instead. docs/fusion.md compares the readings (equations, shapes, parameter counts) and
their measured distance from uniform attention (``fsaavn_jax.analysis.attention``).

Because a_i, b_j lie in (0, 1) the logits lie in [0, 1/16]. The direct form costs N^2 = 1M exp per
sample. The moment form (default, ``impl="taylor"``) is exact to float32 precision in O(N K):
with ``s_i = a_i / sqrt(d)`` and ``c_j = b_j - 1/2`` (|s_i c_j| <= 1/32; the constant factor
``exp(s_i / 2)`` cancels between numerator and normaliser),

    sum_j exp(s_i c_j) e_j = sum_k s_i^k / k! * M_k,   M_k = sum_j c_j^k e_j,
    sum_j exp(s_i c_j)     = sum_k s_i^k / k! * Z_k,   Z_k = sum_j c_j^k,

truncated after K = 5 terms (0..4): the remainder is below (1/32)^5/5! ~ 2.5e-10, relative.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import flax.linen as nn

# The one list of fusion names: the CLI choices (train.py), --sweep values (sweep.py) and
# PolicyConfig's validation all derive from it. ``make_fusion`` builds each.
FUSIONS = ("concat", "emul", "em", "fsa", "fsa2", "fsa-cat", "fsa4", "fsa8")
# The fusions that compute an attention matrix (``with_attention=True``; analysis.attention).
ATTENTION_FUSIONS = ("fsa", "fsa2", "fsa-cat", "fsa4", "fsa8")
# Token count of the multi-token readings (FSATokens).
TOKEN_FUSIONS = {"fsa4": 4, "fsa8": 8}


class Attention(NamedTuple):
    """What an attention fusion attends over, for analysis (``with_attention=True``).

    tokens: f32[B,N,w], the N tokens of width w (Q = K = V in Eq. 1); logits: f32[B,N,N], the
    pre-softmax scores ``sigmoid(W1 Q) sigmoid(W2 K)^T / sqrt(d)``, so A = softmax(logits, -1)
    and the attended value is ``A @ tokens``.
    """

    tokens: jax.Array
    logits: jax.Array


def fsa_attend_direct(e: jax.Array, a: jax.Array, b: jax.Array, scale: float) -> jax.Array:
    """Reference O(N^2): ``softmax(scale * a b^T) @ e``. e, a, b f32[B,N] -> f32[B,N]."""
    logits = scale * a[..., :, None] * b[..., None, :]  # f32[B,N,N]
    return jnp.einsum("...ij,...j->...i", jax.nn.softmax(logits, axis=-1), e)


def fsa_attend_taylor(
    e: jax.Array, a: jax.Array, b: jax.Array, scale: float, order: int = 5, center: float = 0.5
) -> jax.Array:
    """O(N*order) moment form of :func:`fsa_attend_direct`, valid when |scale*a*(b-center)| << 1.

    e, a, b f32[B,N] -> f32[B,N]. ``order`` Taylor terms (k = 0..order-1) of exp.
    """
    s = scale * a  # f32[B,N]
    c = b - center
    # Moments M_k = sum_j c_j^k e_j and Z_k = sum_j c_j^k, each scaled by 1/k! up front.
    pw = jnp.ones_like(c)
    num_coef, den_coef = [], []
    for k in range(order):
        if k:
            pw = pw * c
        inv_fact = 1.0 / math.factorial(k)
        num_coef.append(jnp.sum(pw * e, axis=-1, keepdims=True) * inv_fact)
        den_coef.append(jnp.sum(pw, axis=-1, keepdims=True) * inv_fact)
    # Horner in s_i.
    num = jnp.broadcast_to(num_coef[-1], s.shape)
    den = jnp.broadcast_to(den_coef[-1], s.shape)
    for k in range(order - 2, -1, -1):
        num = num * s + num_coef[k]
        den = den * s + den_coef[k]
    return num / den


class Concat(nn.Module):
    """SoundSpaces order ``[audio, visual]``. f32[B,Da], f32[B,Dv] -> f32[B,Da+Dv]."""

    @nn.compact
    def __call__(self, audio, visual=None):
        return audio if visual is None else jnp.concatenate([audio, visual], axis=-1)


class EMul(nn.Module):
    """Element-wise product. f32[B,D] x f32[B,D] -> f32[B,D]; blind: the audio feature."""

    @nn.compact
    def __call__(self, audio, visual=None):
        return audio if visual is None else audio * visual


class EM(nn.Module):
    """Element-wise mean. f32[B,D] x f32[B,D] -> f32[B,D]; blind: the audio feature."""

    @nn.compact
    def __call__(self, audio, visual=None):
        return audio if visual is None else 0.5 * (audio + visual)


class FSA(nn.Module):
    """Feature self-attention over the N = Dv + Da latent features (paper Eq. 1, module docstring).

    ``[visual, audio]`` f32[B,N] -> f32[B,N] (``combine="add"``, the ``fsa`` reading: ``A e + e``)
    or f32[B,2N] (``combine="concat"``, the ``fsa-cat`` reading: ``[A e, e]``, Eq. 1's ``(+)``
    read as concatenation). Params ``W1``, ``W2`` (Dense N -> N, no bias) in both.
    ``impl``: ``"taylor"`` (O(N), default) or ``"direct"`` (O(N^2) reference).
    ``with_attention=True`` also returns the :class:`Attention` (tokens f32[B,N,1], logits
    f32[B,N,N], materialised: 4 MB a sample).
    """

    d: int = 256
    impl: str = "taylor"
    order: int = 5
    use_bias: bool = False
    combine: str = "add"

    @nn.compact
    def __call__(self, audio, visual=None, *, with_attention: bool = False):
        if self.combine not in ("add", "concat"):
            raise ValueError(f"FSA combine must be 'add' or 'concat', got {self.combine!r}")
        e = audio if visual is None else jnp.concatenate([visual, audio], axis=-1)
        n = e.shape[-1]
        a = jax.nn.sigmoid(nn.Dense(n, use_bias=self.use_bias, name="W1")(e))
        b = jax.nn.sigmoid(nn.Dense(n, use_bias=self.use_bias, name="W2")(e))
        scale = 1.0 / math.sqrt(self.d)
        if self.impl == "taylor":
            att = fsa_attend_taylor(e, a, b, scale, self.order)
        elif self.impl == "direct":
            att = fsa_attend_direct(e, a, b, scale)
        else:
            raise ValueError(f"FSA impl must be 'taylor' or 'direct', got {self.impl!r}")
        out = att + e if self.combine == "add" else jnp.concatenate([att, e], axis=-1)
        if not with_attention:
            return out
        # Scalar tokens: the rank-1 logits scale * a_i b_j of Eq. 1 (see the module docstring).
        return out, Attention(e[..., None], scale * a[..., :, None] * b[..., None, :])


def _token_attention(x, d: int, use_bias: bool):
    """Eq. 1 over tokens x f32[B,N,w] with W1, W2: w -> d shared by the tokens (standard
    self-attention projections). -> (A @ x f32[B,N,w], logits f32[B,N,N]). Call it inside a
    compact method: it creates the parent's ``W1`` and ``W2``."""
    q = jax.nn.sigmoid(nn.Dense(d, use_bias=use_bias, name="W1")(x))  # f32[B,N,d], in (0,1)
    k = jax.nn.sigmoid(nn.Dense(d, use_bias=use_bias, name="W2")(x))
    # q . k lies in (0, d), so the logits lie in (0, sqrt(d)) = (0, 16): far wider than the
    # literal reading's [0, 1/16].
    logits = jnp.einsum("...id,...jd->...ij", q, k) / math.sqrt(d)
    return jnp.einsum("...ij,...jd->...id", jax.nn.softmax(logits, axis=-1), x), logits


class FSATwoToken(nn.Module):
    """Two-token reading of Eq. 1: tokens [visual, audio] f32[B,2,D]; W1, W2: D -> d = 256.

    ``A = softmax(sigmoid(X W1) sigmoid(X W2)^T / sqrt(d))`` is 2 x 2; ``e_o = A X + X``,
    flattened to f32[B,2D] (visual token first). Blind: a single audio token, so A = 1 and
    ``e_o = 2 * audio``. ``with_attention=True`` also returns the :class:`Attention`.
    """

    d: int = 256
    use_bias: bool = False

    @nn.compact
    def __call__(self, audio, visual=None, *, with_attention: bool = False):
        x = audio[..., None, :] if visual is None else jnp.stack([visual, audio], axis=-2)
        att, logits = _token_attention(x, self.d, self.use_bias)
        out = att + x
        out = out.reshape(out.shape[:-2] + (-1,))
        return (out, Attention(x, logits)) if with_attention else out


class FSATokens(nn.Module):
    """Eq. 1 over ``num_tokens`` = T tokens of the fused vector: the multi-token reading.

    ``e = [visual, audio]`` f32[B,N] (N = 1024; blind: the audio, N = 512) is cut into T
    consecutive tokens of w = N/T features, X f32[B,T,w]; W1, W2: w -> d = 256 (no bias), shared
    by the tokens; ``A = softmax(sigmoid(X W1) sigmoid(X W2)^T / sqrt(d))`` f32[B,T,T];
    ``e_o = A X + X`` flattened back to f32[B,N]. Params 2 w d: 131,072 for T = 4, 65,536 for T = 8.

    Special cases (tests/test_fusion.py): T = 1 gives ``e_o = 2 e``; T = 2 with visual is exactly
    ``FSATwoToken`` (tokens [visual, audio], the same W1/W2 shapes), but blind it cuts the audio
    into two tokens where ``FSATwoToken`` has one; W2 = 0 makes every key 1/2, so A is uniform
    (``e_o = mean_t X + X``).
    ``with_attention=True`` also returns the :class:`Attention`.
    """

    num_tokens: int = 4
    d: int = 256
    use_bias: bool = False

    @nn.compact
    def __call__(self, audio, visual=None, *, with_attention: bool = False):
        e = audio if visual is None else jnp.concatenate([visual, audio], axis=-1)
        n, t = e.shape[-1], self.num_tokens
        if t < 1 or n % t:
            raise ValueError(f"FSATokens: {t} tokens do not divide the {n} fused features")
        x = e.reshape(e.shape[:-1] + (t, n // t))
        att, logits = _token_attention(x, self.d, self.use_bias)
        out = (att + x).reshape(e.shape)
        return (out, Attention(x, logits)) if with_attention else out


def make_fusion(name: str, fsa_impl: str = "taylor", module_name: str | None = None) -> nn.Module:
    """Fusion module by name, one of ``FUSIONS``: concat | emul | em | fsa (literal Eq. 1) |
    fsa2 (two tokens) | fsa-cat (literal, (+) as concatenation) | fsa4 | fsa8 (4 or 8 tokens).

    ``module_name``: the Flax name of the module (a submodule of ``FusionSwitch`` is named after
    its fusion); None lets the parent name it. ``fsa_impl`` applies to fsa and fsa-cat.
    """
    if name == "concat":
        return Concat(name=module_name)
    if name == "emul":
        return EMul(name=module_name)
    if name == "em":
        return EM(name=module_name)
    if name == "fsa":
        return FSA(impl=fsa_impl, name=module_name)
    if name == "fsa-cat":
        return FSA(impl=fsa_impl, combine="concat", name=module_name)
    if name == "fsa2":
        return FSATwoToken(name=module_name)
    if name in TOKEN_FUSIONS:
        return FSATokens(num_tokens=TOKEN_FUSIONS[name], name=module_name)
    raise ValueError(f"fusion must be one of {FUSIONS}, got {name!r}")


class FusionSwitch(nn.Module):
    """The fusions ``fusions`` behind one traced index: the parameter superset of a fusion sweep.

    ``(audio f32[B,Da], visual f32[B,Dv] | None, index i32[]) -> f32[B,W]``, W = the widest of the
    fusions' outputs (``switch_dim``): the output of fusion ``fusions[index]``, zero-padded on the
    right to W. The index must lie in ``range(len(fusions))``.

    Each fusion with parameters is a submodule named after it (params ``fsa/W1``, ``fsa/W2``,
    ``fsa2/W1``, ...), so a standalone fusion's parameters embed one to one
    (``models.policy.embed_in_switch``). The index is data, not a constant of the program, so
    ``jax.vmap`` over it trains the variants of a sweep together.

    Cost: every branch is computed and the index selects one (``lax.select_n``). A ``lax.switch``
    would run one branch, but under ``vmap`` with a batched index, the case of a sweep, it becomes
    the same select of all branches anyway. Concat, EMul and EM are element-wise and cost nothing
    next to the encoders; FSA costs two N x N matrix products (N = 1024: 2.1M multiply-adds per
    sample against about 15M for the paper network's two CNN encoders at 128x128), FSA2 two
    512 x 256 ones per token, FSA4/FSA8 two (1024/T) x 256 ones per token. A switch with
    ``fsa-cat`` is 2048 wide, so every other variant pays for a 2048-wide GRU input. The
    GRU after the switch reads W inputs for every variant, so an EMul/EM variant pays for a
    1024-wide GRU input where standalone it has 512 (the padding rows of its GRU weights are zero
    and stay zero). The unselected branches get exactly zero gradients: the select sends them
    zero cotangents.
    """

    fusions: tuple[str, ...]
    fsa_impl: str = "taylor"

    @nn.compact
    def __call__(self, audio, visual=None, index=None):
        if index is None:
            raise ValueError("FusionSwitch needs the index of the fusion to use (an i32 scalar)")
        outs = [make_fusion(f, self.fsa_impl, module_name=f)(audio, visual) for f in self.fusions]
        width = max(o.shape[-1] for o in outs)
        padded = [jnp.pad(o, [(0, 0)] * (o.ndim - 1) + [(0, width - o.shape[-1])]) for o in outs]
        if len(padded) == 1:
            return padded[0]
        return jax.lax.select_n(jnp.asarray(index, jnp.int32), *padded)


def fused_dim(name: str, audio_dim: int = 512, visual_dim: int | None = 512) -> int:
    """Output width of a fusion (the GRU input size); ``visual_dim=None`` for blind."""
    if name not in FUSIONS:
        raise ValueError(f"fusion must be one of {FUSIONS}, got {name!r}")
    n = audio_dim + (visual_dim or 0)
    if name == "fsa-cat":
        return 2 * n  # [A e, e]
    if name in ("emul", "em"):
        return audio_dim  # element-wise; blind: the audio
    return n  # concat, fsa, fsa2, fsa4, fsa8: as wide as [visual, audio]


def switch_dim(fusions, audio_dim: int = 512, visual_dim: int | None = 512) -> int:
    """Output width of a ``FusionSwitch`` over ``fusions``: the widest of their outputs."""
    return max(fused_dim(f, audio_dim, visual_dim) for f in fusions)
