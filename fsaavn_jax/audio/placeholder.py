"""The placeholder audio source: a level-only stand-in for the spectrogram, from the bank's gains.

Text maps and the tiny preset have no room acoustics. Their audio observation is a fixed spectral
shape (low-pass, ring cadence) scaled in each ear by the log of the scene's ``binaural_gain`` of
(receiver, heading, source) (``scenes/placeholder.py`` computes the gains from the graph: louder
near the source and in the ear that faces it). It has the shape, dtype and range of the real
observation and enough signal to be learnable, and is not physically based: nothing should rely on
its exact values, and results on it say so ("placeholder audio").

``PlaceholderAudio`` serves it through the audio-source interface (``audio/source.py``), so the
env treats it like any other source; ``EnvParams`` builds one for its bank when given no source.
The numpy twin (``envs/reference.py``) computes the same values from ``placeholder_sound_template``
and ``PLACEHOLDER_LEVEL``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fsaavn_jax.audio.source import observation_shape
from fsaavn_jax.audio.spectrogram import NUM_FREQ_BLOCKS
from fsaavn_jax.scenes.scene import SceneBank

# The one sound of the placeholder (``EnvState.sound`` is always 0 with it).
PLACEHOLDER_SOUNDS = ("placeholder",)
# Scale from linear gain to the placeholder's log level; 20 gives values in the range of real
# SoundSpaces log1p-magnitude spectrograms (about 0-3).
PLACEHOLDER_LEVEL = 20.0


def placeholder_sound_template(frames: int) -> np.ndarray:
    """f32[65,frames] placeholder spectral shape of the source in [0,1]: low-pass, ring cadence.

    numpy, so that inside a jitted step it is a constant: computed with jnp, XLA fuses it into the
    broadcast below and recomputes the exp and cos for every output element.
    """
    f = np.arange(NUM_FREQ_BLOCKS, dtype=np.float32)[:, None]
    t = np.arange(frames, dtype=np.float32)[None, :]
    return (np.exp(-f / 12.0) * (0.6 + 0.4 * np.cos(2 * np.pi * t / 8.0))).astype(np.float32)


def placeholder_spectrogram(gain: jnp.ndarray, frames: int) -> jnp.ndarray:
    """f32[...,65,frames,2] placeholder binaural spectrogram from (left, right) gains f32[...,2].

    The fixed spectral shape scaled by each ear's log level ``log1p(20 * gain)``.
    """
    template = placeholder_sound_template(frames)
    # The barrier keeps the two logarithms per observation from being fused into the broadcast,
    # where XLA would recompute them once per bin (timed in docs/benchmarks.md, "Design
    # measurements behind the code").
    level = jax.lax.optimization_barrier(jnp.log1p(PLACEHOLDER_LEVEL * gain))
    return template[:, :, None] * level[..., None, None, :]


def bank_sample_rate(bank: SceneBank) -> int:
    """The one sample rate of ``bank`` (read on the host: the bank must be concrete, not traced)."""
    rates = set(map(int, np.asarray(jax.device_get(bank.sample_rate))))
    if len(rates) != 1:
        raise ValueError(f"a bank serves one sample rate, got {sorted(rates)}")
    return rates.pop()


@struct.dataclass
class PlaceholderAudio:
    """The placeholder audio of a ``SceneBank``'s S slots (N = N_max nodes).

    Attributes:
      binaural_gain: f32[S,N,4,N,2] the bank's ``binaural_gain`` (the same array, not a copy).
      sample_rate: Hz (static), the bank's; fixes the observation's F.
      sound_names: ``PLACEHOLDER_SOUNDS`` (static): one sound, so ``EnvState.sound`` is 0.
    """

    binaural_gain: jax.Array
    sample_rate: int = struct.field(pytree_node=False)
    sound_names: tuple = struct.field(pytree_node=False, default=PLACEHOLDER_SOUNDS)

    @classmethod
    def for_bank(cls, bank: SceneBank) -> "PlaceholderAudio":
        return cls(binaural_gain=bank.binaural_gain, sample_rate=bank_sample_rate(bank))

    @property
    def num_sounds(self) -> int:
        return len(self.sound_names)

    @property
    def frames(self) -> int:
        return observation_shape(self.sample_rate)[1]

    def check_matches(self, bank: SceneBank) -> None:
        """Raise ValueError unless these are ``bank``'s gains (shape and values) at its sample rate."""
        if tuple(self.binaural_gain.shape) != tuple(bank.binaural_gain.shape):
            raise ValueError(f"PlaceholderAudio holds gains of shape {tuple(self.binaural_gain.shape)}, the SceneBank "
                             f"{tuple(bank.binaural_gain.shape)}")
        rate = bank_sample_rate(bank)
        if rate != self.sample_rate:
            raise ValueError(f"PlaceholderAudio is at {self.sample_rate} Hz, the SceneBank at {rate}")
        if self.binaural_gain is not bank.binaural_gain and not np.array_equal(
                np.asarray(self.binaural_gain), np.asarray(bank.binaural_gain)):
            raise ValueError("PlaceholderAudio's gains are not the SceneBank's binaural_gain (another bank's?)")

    def spectrogram(self, scene_idx, receiver, heading, source, sound) -> jax.Array:
        """f32[65,F,2] the placeholder observation of (``receiver``, ``heading``) hearing ``source``
        (all i32[]; ``sound`` is always 0 and ignored)."""
        del sound
        gain = self.binaural_gain[scene_idx, receiver, heading, source]
        return placeholder_spectrogram(gain, self.frames)
