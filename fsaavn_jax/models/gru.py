"""GRU state encoder with episode resets, scanned over time (PureJaxRL ``ScannedRNN`` style).

SoundSpaces ``RNNStateEncoder`` wraps one ``torch.nn.GRU`` (512 hidden units) and multiplies the
hidden state by ``masks`` (0 at the first step of an episode) before each step. We keep the same
maths and parameter layout:

* params ``w_ih`` f32[D,3H], ``w_hh`` f32[H,3H], ``b_ih`` f32[3H], ``b_hh`` f32[3H], gates ordered
  (r, z, n) as in PyTorch (``weight_ih_l0`` is ``w_ih.T``), so the count is PyTorch's
  3H(D+H) + 6H. (``flax.linen.GRUCell`` has only 4H biases; the two extra H-vectors of PyTorch
  are redundant but kept for an exact parameter count and state-dict compatibility);
* r = s(x W_ir + b_ir + h W_hr + b_hr), z = s(x W_iz + b_iz + h W_hz + b_hz),
  n = tanh(x W_in + b_in + r * (h W_hn + b_hn)), h' = (1 - z) * n + z * h;
* init as SoundSpaces: orthogonal weights (the whole stacked 3H matrix, as ``orthogonal_`` on
  ``weight_ih_l0``), zero biases.

Reset convention: ``done[t] == True`` means that ``x[t]`` is the *first* observation of a new
episode, so the carry is reset to zeros *before* step t is processed (SoundSpaces' ``masks[t] =
1 - done[t]`` multiplied onto the hidden state; PureJaxRL's ``ScannedRNN``). The input projection
``x @ w_ih`` is one matmul over all T*B steps, outside the sequential scan, and so, in the
hand-written backward pass (:func:`gru_recurrence`), is the gradient of ``w_hh``.

The paper calls its GRU "bidirectional". A backward pass over time would read future
observations, which an online policy acting at step t does not have, and SoundSpaces' GRU is
unidirectional; we use the unidirectional GRU.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from .initializers import orthogonal
from .precision import matmul


def _gates(gi_t, gh_t, h):
    """One GRU step from its two projections: (h', (r, z, n)). gi_t, gh_t f32[B,3H], h f32[B,H]."""
    i_r, i_z, i_n = jnp.split(gi_t, 3, axis=-1)
    h_r, h_z, h_n = jnp.split(gh_t, 3, axis=-1)
    r = jax.nn.sigmoid(i_r + h_r)
    z = jax.nn.sigmoid(i_z + h_z)
    n = jnp.tanh(i_n + r * h_n)
    return (1.0 - z) * n + z * h, (r, z, n, h_n)


def _scan(gi, done, h0, w_hh, b_hh):
    """The forward recurrence -> (h_T, (hs, h_prev, gates)): every step's output, its input state
    after the episode reset, and its gates (r, z, n, h_n), each f32[T,B,H]."""

    def step(h, inp):
        gi_t, done_t = inp
        h = jnp.where(done_t[:, None], jnp.zeros_like(h), h)  # reset BEFORE step t
        h_new, gates = _gates(gi_t, h @ w_hh + b_hh, h)
        return h_new, (h_new, h, gates)

    return jax.lax.scan(step, h0, (gi, done))


def gru_recurrence_scan(gi, done, h0, w_hh, b_hh):
    """The recurrence, differentiated by JAX through ``lax.scan`` (the reference for the VJP below).

    gi f32[T,B,3H] (input projections x @ w_ih + b_ih), done bool[T,B], h0 f32[B,H],
    w_hh f32[H,3H], b_hh f32[3H] -> (h_T f32[B,H], hs f32[T,B,H]).
    """
    h_last, (hs, _, _) = _scan(gi, done, h0, w_hh, b_hh)
    return h_last, hs


@jax.custom_vjp
def gru_recurrence(gi, done, h0, w_hh, b_hh):
    """:func:`gru_recurrence_scan` with a hand-written backward pass; same values and gradients.

    Why: differentiated through ``lax.scan``, the weight gradient ``dw_hh += h_t^T @ dgh_t`` is
    accumulated inside the reverse scan, so every one of the T steps reads and writes the whole
    f32[H,3H] accumulator (3 MB at H=512: 0.9 GB of memory traffic per 150-step pass; the CPU's
    stream rate: docs/benchmarks.md, "The roofline of this machine"). Here the reverse scan
    carries only dh f32[B,H] and emits each step's dgh_t; the weight gradient is then one matmul
    over all T*B steps.
    """
    return gru_recurrence_scan(gi, done, h0, w_hh, b_hh)


def _gru_fwd(gi, done, h0, w_hh, b_hh):
    h_last, (hs, h_prev, gates) = _scan(gi, done, h0, w_hh, b_hh)
    return (h_last, hs), (done, h_prev, gates, w_hh)


def _gru_bwd(res, cts):
    done, h_prev, (r, z, n, h_n), w_hh = res
    d_last, d_hs = cts

    def back(dh, inp):
        d_out, done_t, h_t, r_t, z_t, n_t, hn_t = inp
        dh = dh + d_out  # dL/dh_t: from the step after and from the output at t
        dz = dh * (h_t - n_t) * z_t * (1.0 - z_t)
        dn = dh * (1.0 - z_t) * (1.0 - n_t * n_t)
        dr = dn * hn_t * r_t * (1.0 - r_t)
        dgi = jnp.concatenate([dr, dz, dn], axis=-1)  # f32[B,3H]
        dgh = jnp.concatenate([dr, dz, dn * r_t], axis=-1)
        dh_prev = dh * z_t + dgh @ w_hh.T
        # The carry was zeroed before a first step, so no gradient flows past it.
        dh_prev = jnp.where(done_t[:, None], jnp.zeros_like(dh_prev), dh_prev)
        return dh_prev, (dgi, dgh)

    dh0, (dgi, dgh) = jax.lax.scan(back, d_last, (d_hs, done, h_prev, r, z, n, h_n), reverse=True)
    hp = h_prev.reshape(-1, h_prev.shape[-1])
    dgh_flat = dgh.reshape(-1, dgh.shape[-1])
    return dgi, None, dh0, hp.T @ dgh_flat, dgh_flat.sum(0)


gru_recurrence.defvjp(_gru_fwd, _gru_bwd)


class ScannedGRU(nn.Module):
    """(carry f32[B,H], (x f32[T,B,D], done bool[T,B])) -> (carry f32[B,H], ys f32[T,B,H]).

    ``precision`` ``"bf16"`` runs the input projection ``x @ w_ih`` (all T*B steps in one product)
    with bf16 operands and f32 accumulation (:mod:`fsaavn_jax.models.precision`); the recurrence
    stays f32, as its rounding would compound over the steps.
    """

    hidden_size: int = 512
    custom_vjp: bool = True  # False: let JAX differentiate the scan (the reference)
    precision: str = "f32"

    @nn.compact
    def __call__(self, carry: jax.Array, xs: tuple[jax.Array, jax.Array]):
        x, done = xs
        h_dim = self.hidden_size
        d = x.shape[-1]
        orth = orthogonal()  # Haar, like torch orthogonal_; LAPACK-free (see initializers.py)
        w_ih = self.param("w_ih", orth, (d, 3 * h_dim))
        w_hh = self.param("w_hh", orth, (h_dim, 3 * h_dim))
        b_ih = self.param("b_ih", nn.initializers.zeros, (3 * h_dim,))
        b_hh = self.param("b_hh", nn.initializers.zeros, (3 * h_dim,))

        gi = matmul(x, w_ih, self.precision) + b_ih  # f32[T,B,3H], all steps at once
        done = jnp.asarray(done).astype(bool)
        recurrence = gru_recurrence if self.custom_vjp else gru_recurrence_scan
        return recurrence(gi, done, carry.astype(gi.dtype), w_hh, b_hh)

    @staticmethod
    def initialize_carry(batch: int, hidden_size: int = 512) -> jax.Array:
        """Zeros f32[batch, hidden_size] (SoundSpaces starts from zero hidden states)."""
        return jnp.zeros((batch, hidden_size), jnp.float32)
