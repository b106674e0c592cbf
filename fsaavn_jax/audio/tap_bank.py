"""The audio the environment serves for procedural scenes: sparse taps, rendered at every step.

``TapBank`` stacks the sparse acoustics (``acoustics.Acoustics``) of the scenes of a ``SceneBank``
and holds the rfft of every clip of the episode's sound split. The observation of (scene,
receiver node, heading, source node, sound) is rendered when the agent hears it:

    spectrogram = binaural_spectrogram(irfft(clip_spectrum[sound] * H(scene, receiver, heading, source)))

with H the binaural transfer function of the pair's K taps and room tail
(``acoustics.binaural_transfer``). That is the exact waveform of ``acoustics.render_binaural_np``
(clip convolved with the binaural RIR, truncated to 1 s; docs/design.md, "The audio-source interface") and the SoundSpaces
spectrogram of it, for any of the 102 sounds, and it follows the target as it moves.

Why render instead of tabulating (docs/audio.md, "Rendering at every step, and why"): exact spectrogram tables
cost N * 4 * N * 65 * 69 * 2 values per scene and per sound: 1.4 GB in float16 for the 140-node
Replica-like scene, 12.7 GB for the 9 training scenes padded to 140 nodes, for *one* sound. The
taps cost about N^2 * (13 K + 16) bytes: 8.7 MB per slot of that bank at K = 32, and the clip
spectra 8 * 46081 bytes per sound (0.37 MB at 44.1 kHz; 37.6 MB for all 102). The price is compute: 2 rfft and 2 irfft of
``fft_length(T)`` points plus the STFT per step, which bound its cost (measured in ``experiments/bench_audio.py``;
docs/audio.md, "Rendering in chunks"). Vmapped, as the env runs it, a batch is rendered ``render_chunk``
observations at a time.

Padding follows ``SceneBank.stack``: scene slots and nodes past a scene's end have zero gains
(silence, never served: the env only samples real nodes), padded rooms a T60 of 1 s and no tail.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.custom_batching import custom_vmap

from fsaavn_jax.audio import sounds
from fsaavn_jax.audio.acoustics import DEFAULT_TAPS, Acoustics, binaural_transfer, fft_length, scene_acoustics
from fsaavn_jax.audio.spectrogram import binaural_spectrogram
from fsaavn_jax.scenes.scene import SceneBank

ROOM_SLOTS = 32  # room entries per scene slot (the 103 procedural scenes have at most 30 rooms)
RENDER_CHUNK = 4  # observations rendered together when vmapped (docs/audio.md, "Rendering in chunks")


def resolve_render_chunk(chunk: int | None, backend: str | None = None) -> int:
    """The observations rendered together under vmap: ``chunk`` when given, else (``None``, the
    default) RENDER_CHUNK on the CPU backend and the whole batch (0) on any other.

    Why by backend: chunks keep a CPU core's working set in its cache (docs/audio.md, "Rendering
    in chunks"); on a GPU, ``lax.map`` over chunks of 4 would run a batch of 256 as 64 sequential
    rounds of small FFTs, where one batched FFT fills the device.
    """
    if chunk is not None:
        return int(chunk)
    return RENDER_CHUNK if (backend or jax.default_backend()) == "cpu" else 0


@struct.dataclass
class TapBank:
    """Sparse binaural acoustics of S scene slots (N nodes, K taps, R rooms) and M sound clips.

    Attributes:
      delays, gains, azimuths: f32[S,N,N,K] taps of (receiver, source) pairs (``Acoustics``).
      transmitted: bool[S,N,N,K] the tap crossed a wall.
      tail_onset, tail_gain: f32[S,N,N] the pair's room-tail onset (s) and coupling factor.
      node_room: i32[S,N] each node's room.
      room_rt60, room_tail_amp: f32[S,R] the rooms' T60 (s) and tail amplitude.
      tail_noise: f32[S,2,2T] each scene's fixed tail noise, twice over (a pair's realisation is the
        window of T samples starting at its ``tail_shift``: a contiguous slice).
      tail_shift: i32[S,N,N,2] each pair's start in it, per ear.
      clip_spectra: c64[M, L//2+1] rfft of each clip at ``fft_length(T)`` = L.
      sample_rate: Hz (static).
      sound_names: the M clips' names (static); ``EnvState.sound`` indexes them.
      render_chunk: (static) when ``spectrogram`` is vmapped, the batch is rendered this many
        observations at a time (``lax.map``); 0 or 1 renders the whole batch as one vmapped program,
        the path before chunking (kept for the A/B in ``experiments/bench_audio.py``). Same values.
        None (default): RENDER_CHUNK on the CPU, the whole batch elsewhere (``resolve_render_chunk``).
      fft_len: (static) 0: the exact render, FFTs of ``fft_length(T)`` = L points. Otherwise an
        *approximation* measured in docs/audio.md: FFTs of ``fft_len`` points with the RIR cut to its
        first ``fft_len - T + 1`` samples (so the linear convolution still does not wrap around);
        it drops the late tail and does not meet the 1e-4 of ``tests/test_tap_bank.py`` in
        long-T60 rooms. ``clip_spectra`` are then at ``fft_len``.
    """

    delays: jax.Array
    gains: jax.Array
    azimuths: jax.Array
    transmitted: jax.Array
    tail_onset: jax.Array
    tail_gain: jax.Array
    node_room: jax.Array
    room_rt60: jax.Array
    room_tail_amp: jax.Array
    tail_noise: jax.Array
    tail_shift: jax.Array
    clip_spectra: jax.Array
    sample_rate: int = struct.field(pytree_node=False)
    sound_names: tuple = struct.field(pytree_node=False)
    render_chunk: int | None = struct.field(pytree_node=False, default=None)
    fft_len: int = struct.field(pytree_node=False, default=0)

    # ------------------------------------------------------------------------------ building
    @classmethod
    def stack(cls, acoustics: Sequence[Acoustics], clips: np.ndarray, sound_names: Sequence[str],
              max_nodes: int | None = None, num_slots: int | None = None, fft_len: int = 0) -> "TapBank":
        """Stack the scenes' acoustics, padded as ``SceneBank.stack(scenes, max_nodes, num_slots)``.

        Args:
          acoustics: one per scene, in the bank's slot order.
          clips: f32[M,T] the sounds episodes draw from (1 s at the scenes' sample rate).
          sound_names: their M names.
          fft_len: 0 (exact) or the length of the truncated-RIR approximation (``TapBank.fft_len``).
        """
        if not acoustics:
            raise ValueError("a TapBank needs at least one scene's acoustics")
        rates = {a.sample_rate for a in acoustics}
        if len(rates) != 1:
            raise ValueError(f"the scenes' acoustics have several sample rates: {sorted(rates)}")
        rate = rates.pop()
        clips = np.asarray(clips, np.float32)
        if clips.ndim != 2 or clips.shape[0] != len(sound_names) or clips.shape[0] == 0:
            raise ValueError(f"clips must be f32[M,T] with M = {len(sound_names)} names, got shape {clips.shape}")
        T = clips.shape[1]
        sizes = [a.node_room.shape[0] for a in acoustics]
        n = max(sizes) if max_nodes is None else int(max_nodes)
        s = len(acoustics) if num_slots is None else int(num_slots)
        if n < max(sizes) or s < len(acoustics):
            raise ValueError(f"max_nodes={n} / num_slots={s} cannot hold {len(acoustics)} scenes of up to "
                             f"{max(sizes)} nodes")
        k = acoustics[0].delays.shape[-1]
        # Rooms are padded to a fixed count (more when a scene has more), so that banks of other scenes
        # with the same slots and nodes have the same shapes and swap in without recompiling.
        r = max(ROOM_SLOTS, *(a.room_rt60.shape[0] for a in acoustics))
        out = dict(
            delays=np.zeros((s, n, n, k), np.float32), gains=np.zeros((s, n, n, k), np.float32),
            azimuths=np.zeros((s, n, n, k), np.float32), transmitted=np.zeros((s, n, n, k), bool),
            tail_onset=np.zeros((s, n, n), np.float32), tail_gain=np.zeros((s, n, n), np.float32),
            node_room=np.zeros((s, n), np.int32), room_rt60=np.ones((s, r), np.float32),
            room_tail_amp=np.zeros((s, r), np.float32), tail_noise=np.zeros((s, 2, 2 * T), np.float32),
            tail_shift=np.zeros((s, n, n, 2), np.int32),
        )
        for i, a in enumerate(acoustics):
            m, rooms = a.node_room.shape[0], a.room_rt60.shape[0]
            if a.delays.shape[-1] != k:
                raise ValueError(f"scene {i} keeps {a.delays.shape[-1]} taps per pair, scene 0 keeps {k}")
            for name in ("delays", "gains", "azimuths", "transmitted"):
                out[name][i, :m, :m] = getattr(a, name)
            out["tail_onset"][i, :m, :m] = a.tail_onset
            out["tail_gain"][i, :m, :m] = a.tail_gain
            out["node_room"][i, :m] = a.node_room
            out["room_rt60"][i, :rooms] = a.room_rt60
            out["room_tail_amp"][i, :rooms] = a.room_tail_amp
            if a.tail_noise.shape[-1] != T:
                raise ValueError(f"scene {i}'s tail noise has {a.tail_noise.shape[-1]} samples, the clips {T}")
            out["tail_noise"][i] = np.tile(a.tail_noise, 2)
            out["tail_shift"][i, :m, :m] = a.tail_shift
        fft_len = int(fft_len)
        if fft_len and not T + 1 <= fft_len <= fft_length(T):
            raise ValueError(f"fft_len must be 0 or in [T + 1, fft_length(T)] = [{T + 1}, {fft_length(T)}], got {fft_len}")
        spectra = np.fft.rfft(clips.astype(np.float64), n=fft_len or fft_length(T)).astype(np.complex64)
        return cls(**{key: jnp.asarray(v) for key, v in out.items()}, clip_spectra=jnp.asarray(spectra),
                   sample_rate=int(rate), sound_names=tuple(sound_names), fft_len=fft_len)

    def check_matches(self, bank: SceneBank) -> None:
        """Raise ValueError unless this TapBank has ``bank``'s slots, node padding and sample rate."""
        s, n = self.node_room.shape
        if (s, n) != tuple(bank.node_mask.shape):
            raise ValueError(f"TapBank holds {s} slots x {n} nodes but the SceneBank {tuple(bank.node_mask.shape)}")
        rates = set(map(int, np.asarray(bank.sample_rate)))
        if rates != {self.sample_rate}:
            raise ValueError(f"TapBank is at {self.sample_rate} Hz, the SceneBank at {sorted(rates)}")

    # ------------------------------------------------------------------------------ serving
    @property
    def num_sounds(self) -> int:
        return len(self.sound_names)

    @property
    def num_samples(self) -> int:
        return self.tail_noise.shape[-1] // 2

    @property
    def fft_size(self) -> int:
        """L, the length of the render's FFTs: ``fft_length(T)`` (exact) or ``fft_len``."""
        return self.fft_len or fft_length(self.num_samples)

    @property
    def ir_samples(self) -> int:
        """Samples of the RIR the render keeps: T (exact) or ``fft_len - T + 1``."""
        return min(self.num_samples, self.fft_size - self.num_samples + 1)

    @property
    def chunk_size(self) -> int:
        """Observations rendered together under vmap on this backend (``resolve_render_chunk``)."""
        return resolve_render_chunk(self.render_chunk)

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes for x in jax.tree_util.tree_leaves(self))

    def transfer(self, scene_idx, receiver, heading, source) -> jax.Array:
        """c64[2, L//2+1] the binaural transfer function of (scene, receiver, heading, source)."""
        s, r, t = scene_idx, receiver, source
        room = self.node_room[s, r]
        # The RIR is as long as the noise window it is given (taps past its end are dropped):
        # T samples for the exact render, ``ir_samples`` for the truncated approximation.
        n = self.ir_samples
        noise = jnp.stack([jax.lax.dynamic_slice(self.tail_noise[s, e], (self.tail_shift[s, r, t, e],), (n,))
                           for e in range(2)])
        return binaural_transfer(
            self.delays[s, r, t], self.gains[s, r, t], self.azimuths[s, r, t], self.transmitted[s, r, t],
            heading, self.room_rt60[s, room], self.room_tail_amp[s, room] * self.tail_gain[s, r, t],
            self.tail_onset[s, r, t], noise, self.sample_rate, self.fft_size)

    def waveform(self, scene_idx, receiver, heading, source, sound) -> jax.Array:
        """f32[2,T] what the agent at ``receiver`` facing ``heading`` hears of ``sound`` at ``source``."""
        L = self.fft_size
        y = jnp.fft.irfft(self.clip_spectra[sound] * self.transfer(scene_idx, receiver, heading, source), n=L)
        return y[:, : self.num_samples]

    def render_spectrogram(self, scene_idx, receiver, heading, source, sound) -> jax.Array:
        """f32[65,F,2] the SoundSpaces audio observation of ``waveform`` (F = 69 at 44.1 kHz, 26 at 16 kHz).

        Under ``jax.vmap`` this batches every step over the whole batch (the path before chunking).
        """
        return binaural_spectrogram(self.waveform(scene_idx, receiver, heading, source, sound))

    def spectrogram(self, scene_idx, receiver, heading, source, sound) -> jax.Array:
        """f32[65,F,2] ``render_spectrogram``; vmapped (as the env does), rendered ``render_chunk``
        observations at a time. The audio source interface of ``envs.AVNavEnv``."""
        chunk = self.chunk_size
        if chunk <= 1:
            return self.render_spectrogram(scene_idx, receiver, heading, source, sound)
        return _chunked_render(chunk)(self, scene_idx, receiver, heading, source, sound)


@functools.lru_cache(maxsize=None)
def _chunked_render(chunk: int):
    """``TapBank.render_spectrogram`` whose batching rule renders ``chunk`` observations at a time.

    Why: vmapped over a batch of B, every step of the render (the 92,160-point FFTs, the STFT
    frames) materialises B observations' worth of arrays, about 10 MB each, far past the 2 MB L2
    cache of this machine's cores, and the render is bound by memory traffic (docs/audio.md).
    ``lax.map`` over chunks keeps a chunk's intermediates small; the arithmetic is the same.
    A custom batching rule (``jax.custom_batching.custom_vmap``) does this without changing the
    env's audio-source interface: the env still vmaps ``spectrogram`` over its environments.
    """

    @custom_vmap
    def render(bank, *index):
        return bank.render_spectrogram(*index)

    @render.def_vmap
    def _batched(axis_size, in_batched, bank, *index):
        bank_batched, index_batched = in_batched[0], in_batched[1:]
        if any(jax.tree_util.tree_leaves(bank_batched)):
            # A batch of banks (not what the env does): no chunking, plain vmap.
            axes = jax.tree_util.tree_map(lambda b: 0 if b else None, bank_batched)
            return jax.vmap(TapBank.render_spectrogram, in_axes=(axes, *(0 if b else None for b in index_batched)))(
                bank, *index), True
        index = tuple(i if b else jnp.broadcast_to(i, (axis_size, *jnp.shape(i))) for i, b in zip(index, index_batched))
        return jax.lax.map(lambda i: bank.render_spectrogram(*i), index, batch_size=min(chunk, axis_size)), True

    return render


def split_clips(sound_split: str, subset: str, sample_rate: int) -> tuple[list[str], np.ndarray]:
    """(names, f32[M, sample_rate]): the built-in clips of one sound split's subset."""
    names = sounds.split_sounds(sound_split, subset)
    return names, sounds.sound_library(sample_rate)[sounds.split_indices(sound_split, subset)]


def procedural_tap_bank(scenes, bank: SceneBank, sound_split: str, sound_subset: str, *,
                        max_taps: int = DEFAULT_TAPS, fft_len: int = 0) -> TapBank:
    """The TapBank of loaded procedural scenes (``sets.load_procedural``'s ProceduralScenes, in slot
    order) and the sounds of (``sound_split``, ``sound_subset``), padded like ``bank``, their
    ``SceneBank`` (checked).

    The acoustics are cheap to compute per scene (docs/benchmarks.md, "Design measurements
    behind the code"), so they are computed at load time rather than cached.
    """
    acoustics = [scene_acoustics(p.plan, p.scene, max_taps=max_taps) for p in scenes]
    names, clips = split_clips(sound_split, sound_subset, acoustics[0].sample_rate)
    taps = TapBank.stack(acoustics, clips, names, max_nodes=bank.max_nodes, num_slots=bank.num_slots, fft_len=fft_len)
    taps.check_matches(bank)
    return taps
