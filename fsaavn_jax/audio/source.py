"""The audio-source interface: what the environment needs from whatever serves its spectrograms.

``EnvParams.audio`` (``envs/avnav.py``) is an ``AudioSource``. The env calls only ``spectrogram``
(vmapped over its environments, inside the compiled program) and ``num_sounds`` (to draw an
episode's sound uniformly, ``EnvState.sound`` indexing ``sound_names``); ``AVNavEnv.swap_scenes``
calls ``check_matches`` on a source swapped in with new scenes; evaluation and training name the
sounds (``sound_names``) and the source's rate (``sample_rate``).

Implementations (structural typing: they need not inherit from the protocol):

* ``audio.placeholder.PlaceholderAudio``: the level-only placeholder of text maps and the tiny
  preset (what ``EnvParams`` builds when given no source);
* ``audio.tap_bank.TapBank``: procedural scenes, rendered at every step from sparse taps;
* ``audio.spectrogram_table.SpectrogramTable``: dense device tables (SoundSpaces' measured RIRs);
* ``audio.procedural_table.HostSpectrogramTable``: procedural scenes' tables in host memory
  (``--audio table``).

Each is a pytree whose static fields (``sound_names``, ``sample_rate``, ...) are part of its
structure: a source of the same type, shapes and static fields swaps in without recompiling.
Each pads like ``SceneBank.stack``: index ``[scene slot, node]`` as the bank does.

The observation is SoundSpaces' spectrogram of 1 s of binaural sound (``audio/spectrogram.py``,
docs/design.md, "The audio-source interface"), so its shape is a function of the sample rate alone:
``observation_shape`` (65, 69, 2) at 44.1 kHz, (65, 26, 2) at 16 kHz.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import jax

from fsaavn_jax.audio.spectrogram import spectrogram_shape

if TYPE_CHECKING:  # for annotations only
    from fsaavn_jax.scenes.scene import SceneBank

# SoundSpaces convolves the source clip with the RIR and keeps the first second.
CLIP_SECONDS = 1


def observation_shape(sample_rate: int) -> tuple[int, int, int]:
    """(65, F, 2): the shape of the audio observation at ``sample_rate`` Hz (1 s of sound), as
    ``audio.spectrogram.spectrogram_shape`` (the owner of the recipe's shape) gives it."""
    return spectrogram_shape(CLIP_SECONDS * int(sample_rate))


@runtime_checkable
class AudioSource(Protocol):
    """What ``AVNavEnv`` needs from an audio source (see the module docstring for who implements it).

    Attributes:
      sound_names: the M sounds episodes draw from, uniformly (static); ``EnvState.sound`` and
        ``info["sound"]`` index them.
      sample_rate: Hz (static); the bank's rate, so the observation is ``observation_shape(sample_rate)``.
    """

    sound_names: tuple[str, ...]
    sample_rate: int

    @property
    def num_sounds(self) -> int:
        """M, ``len(sound_names)``."""
        ...

    def spectrogram(self, scene_idx: jax.Array, receiver: jax.Array, heading: jax.Array, source: jax.Array,
                    sound: jax.Array) -> jax.Array:
        """f32[65,F,2] what the agent at node ``receiver`` of scene slot ``scene_idx``, facing
        ``heading``, hears of sound ``sound`` played at node ``source``. All arguments are i32[]; the
        env vmaps the call over its environments. Pure and traceable (it runs inside ``jit``)."""
        ...

    def check_matches(self, bank: SceneBank) -> None:
        """Raise ValueError unless this source serves ``bank``: its slots, node padding and sample rate
        (and whatever else the source shares with the bank, e.g. ``rir_mask``)."""
        ...
