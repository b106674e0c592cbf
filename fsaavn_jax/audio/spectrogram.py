"""The SoundSpaces audio observation, in JAX.

SoundSpaces' ``SpectrogramSensor.compute_spectrogram`` turns the binaural waveform the agent hears
into its audio observation with, for each ear,

    np.log1p(block_reduce(np.abs(librosa.stft(x, n_fft=512, hop_length=160, win_length=400)),
                          block_size=(4, 4), func=np.mean))

and stacks the two ears on the last axis. This module reproduces that recipe exactly, as one
jit-able function that also broadcasts over any leading batch axes:

- librosa builds the window as a *periodic* Hann window of ``win_length=400`` samples
  (``scipy.signal.get_window('hann', 400, fftbins=True)``) and zero pads it, centred, to
  ``n_fft=512`` (56 zeros on each side).
- ``center=True`` pads the signal by ``n_fft // 2`` on both sides so that frame ``t`` is centred on
  sample ``t * hop``; frames = ``1 + T // hop``. The SoundSpaces-era librosa (< 0.10) padded with
  ``'reflect'``; librosa 0.10 changed its default to ``'constant'`` (zeros). We follow the version
  SoundSpaces ran with (docs/design.md, "The audio-source interface"), and expose ``pad_mode`` for anyone comparing against a newer
  librosa.
- ``skimage.measure.block_reduce`` pads each axis at its *end* with zeros (``cval=0``) to a
  multiple of the block and takes the plain mean, zeros included. So the last frequency block
  (bins 256..259 of a 257-bin spectrum) holds one real bin and three zero rows: its value is a
  quarter of bin 256's mean over the block's frames.

Shapes: 1 s at 44.1 kHz (Replica) gives 276 STFT frames -> (65, 69, 2); 1 s at 16 kHz (MP3D) gives
101 frames -> (65, 26, 2).

Cost: the work is memory-bound (framing, the rfft and the block mean cost about the same), so a
direct DFT as a matmul is slower, and large batches are best rendered in chunks with ``jax.lax.map``
(the chunks stay in cache); the measurements are in docs/benchmarks.md, "The STFT alone".

Checked against librosa 0.11 ``stft`` + scikit-image 0.26 ``block_reduce`` in a side environment:
largest absolute difference 2.4e-7 at both sample rates and both pad modes.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

N_FFT = 512
HOP_LENGTH = 160
WIN_LENGTH = 400
BLOCK = 4  # block_reduce block size along both frequency and time

NUM_BINS = N_FFT // 2 + 1  # 257 rfft bins
NUM_FREQ_BLOCKS = -(-NUM_BINS // BLOCK)  # 65


def num_stft_frames(num_samples: int) -> int:
    """Frames of a centred STFT (librosa ``center=True``): ``1 + T // hop``."""
    return 1 + int(num_samples) // HOP_LENGTH


def spectrogram_shape(num_samples: int) -> tuple[int, int, int]:
    """Shape of ``binaural_spectrogram`` for a waveform of ``num_samples`` samples per ear.

    44100 -> (65, 69, 2); 16000 -> (65, 26, 2).
    """
    frames = num_stft_frames(num_samples)
    return (NUM_FREQ_BLOCKS, -(-frames // BLOCK), 2)


def periodic_hann(length: int = WIN_LENGTH) -> np.ndarray:
    """f64[length] periodic ("DFT-even") Hann window, as librosa's ``get_window('hann', n)``."""
    n = np.arange(length)
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * n / length)


def _frames(x: jax.Array, pad_mode: str) -> jax.Array:
    """f32[..., T] -> f32[..., frames, WIN_LENGTH]: the samples under the window of each frame.

    librosa's 512-sample frame has its 400-sample window in positions 56..455 and zeros elsewhere,
    so only those 400 samples matter. Dropping the 56 leading zeros multiplies each DFT bin by a
    unit-modulus phase, so the magnitude is unchanged. Frames are cut with reshapes and slices (no
    gather), which vmaps and compiles well on every backend.
    """
    num_samples = x.shape[-1]
    half = N_FFT // 2
    if pad_mode == "reflect" and num_samples <= half:
        raise ValueError(
            f"reflect padding by n_fft//2={half} needs more than {half} samples, got {num_samples}"
        )
    frames = num_stft_frames(num_samples)
    lead = [(0, 0)] * (x.ndim - 1)
    xp = jnp.pad(x, lead + [(half, half)], mode=pad_mode)  # centre=True padding
    offset = (N_FFT - WIN_LENGTH) // 2  # 56: where the window starts inside the 512 frame
    hops_per_window = -(-WIN_LENGTH // HOP_LENGTH)  # 3 hops cover 400 samples
    num_chunks = frames + hops_per_window - 1
    needed = offset + num_chunks * HOP_LENGTH
    if needed > xp.shape[-1]:
        # These trailing zeros only ever land after the 400th sample of a frame and are dropped.
        xp = jnp.pad(xp, lead + [(0, needed - xp.shape[-1])])
    chunks = xp[..., offset:needed].reshape(*x.shape[:-1], num_chunks, HOP_LENGTH)
    window_span = jnp.concatenate(
        [chunks[..., j : j + frames, :] for j in range(hops_per_window)], axis=-1
    )
    return window_span[..., :WIN_LENGTH]


def _block_mean(mag: jax.Array) -> jax.Array:
    """f32[..., frames, 257] -> f32[..., 65, ceil(frames/4)]: skimage ``block_reduce`` mean.

    Pads time and frequency at their ends with zeros to multiples of 4 and averages each 4x4 block,
    zeros included, as ``block_reduce(..., block_size=(4, 4), func=np.mean)`` does (cval=0).
    """
    frames = mag.shape[-2]
    time_blocks = -(-frames // BLOCK)
    lead = [(0, 0)] * (mag.ndim - 2)
    mag = jnp.pad(
        mag, lead + [(0, time_blocks * BLOCK - frames), (0, NUM_FREQ_BLOCKS * BLOCK - NUM_BINS)]
    )
    blocks = mag.reshape(*mag.shape[:-2], time_blocks, BLOCK, NUM_FREQ_BLOCKS, BLOCK)
    reduced = blocks.mean(axis=(-3, -1))  # [..., time_blocks, 65]
    return jnp.swapaxes(reduced, -1, -2)


@partial(jax.jit, static_argnames=("pad_mode",))
def log_spectrogram(signal: jax.Array, pad_mode: str = "reflect") -> jax.Array:
    """One ear: f32[..., T] -> f32[..., 65, ceil((1 + T // 160) / 4)].

    ``log1p(block_mean_4x4(|STFT_512/160/400(signal)|))``, the per-channel part of SoundSpaces'
    ``compute_spectrogram``.
    """
    x = jnp.asarray(signal, jnp.float32)
    window = jnp.asarray(periodic_hann(WIN_LENGTH), jnp.float32)
    spectrum = jnp.fft.rfft(_frames(x, pad_mode) * window, n=N_FFT, axis=-1)
    return jnp.log1p(_block_mean(jnp.abs(spectrum)))


@partial(jax.jit, static_argnames=("pad_mode",))
def binaural_spectrogram(waveform: jax.Array, pad_mode: str = "reflect") -> jax.Array:
    """The SoundSpaces audio observation: f32[..., 2, T] -> f32[..., 65, frames, 2].

    Channel 0 is the left ear and channel 1 the right ear, in the order of the binaural RIR's
    channels, exactly as SoundSpaces stacks ``audio_data[0]`` then ``audio_data[1]``. Any leading
    axes are batch axes. ``frames = ceil((1 + T // 160) / 4)``: 69 at 44.1 kHz, 26 at 16 kHz.
    """
    if waveform.ndim < 2 or waveform.shape[-2] != 2:
        raise ValueError(f"expected a binaural waveform f32[..., 2, T], got shape {waveform.shape}")
    per_ear = log_spectrogram(waveform, pad_mode=pad_mode)  # [..., 2, 65, frames]
    return jnp.moveaxis(per_ear, -3, -1)
