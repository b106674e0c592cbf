"""Dense spectrogram tables: the audio source for scenes that come with measured binaural RIRs.

SoundSpaces (and the SoundSpaces loader, ``data/soundspaces.py``) gives one binaural room impulse
response per (receiver node, heading, source node). The observation of a sound is

    binaural_spectrogram(fftconvolve(clip, rir[:, ear])[:T])        (docs/design.md, "The audio-source interface")

with T = 1 s of samples, exactly as SoundSpaces' ``_compute_audiogoal`` convolves in full mode and
keeps the first second, then ``SpectrogramSensor`` turns it into (65, F, 2). Only the first T samples
of the RIR can reach the first T output samples, so RIRs are truncated (or zero padded) to T without
changing anything.

``build_scene_table`` computes that exactly for every (receiver, heading, source) and every chosen
sound (FFT convolution in JAX, batched; the RIR spectrum is computed once and shared by the sounds),
and ``SpectrogramTable`` serves the result to the env as a gather:
``values[scene, sound, receiver, heading, source]``.

Storage (``dtype``):

* ``"uint8"`` (default): ``round(v / scale)`` with one scale per (scene, sound), ``scale = max / 255``.
  The error is at most ``scale / 2`` (``tests/test_spectrogram_table.py`` checks it; on exported
  procedural scenes the largest value was about 3, so about 0.006 absolute on values of 0..3).
* ``"float16"``: relative error at most 2^-11 (about 5e-4), twice the memory.
* ``"float32"``: exact to float32 FFT rounding, four times the memory.

Memory: ``N * 4 * N * 65 * F * 2`` values per scene per sound: 35,880 bytes per (receiver, source)
pair in uint8 at 44.1 kHz (F = 69), 13,520 at 16 kHz (F = 26). That is 359 MB for a 100-node Replica
scene and 5.7 GB for a 400-node one, per sound. Tables therefore serve the *few* sounds a split
needs (telephone: 1); ``docs/soundspaces.md`` gives the measured figures and the many-sound budget.

Cache: ``write_table`` / ``read_table`` store one scene's table for one sound as an uncompressed
``.npz`` written to a temporary file in the same directory and renamed into place (``os.replace``,
atomic, as ``scenes/sets.py`` does), with a key the caller derives from its inputs; a file whose key
or checksum disagrees is reported and rebuilt by the caller. ``read_table`` maps a table's values
from the file instead of reading them (``checked_npz``: processes that read the same table share one
copy of it in the page cache), and ``store_table`` writes a newly built table and maps it back, so
that its builder shares it too.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fsaavn_jax.audio.acoustics import fft_length
from fsaavn_jax.audio.spectrogram import binaural_spectrogram, spectrogram_shape
from fsaavn_jax.checked_npz import read_checked_npz, write_checked_npz
# Also imported from here by procedural_table.py (and its tests).
from fsaavn_jax.conventions import NUM_HEADINGS

DTYPES = ("uint8", "float16", "float32")
TABLE_VERSION = 1  # bump when the table's recipe changes, so stale cache files are rebuilt


class TableCacheError(RuntimeError):
    """A cached table is unreadable, truncated, or was built from other inputs. Names the file."""


# ----------------------------------------------------------------------------------- building
@partial(jax.jit, static_argnames=("fft_len",))
def _rir_spectra(rirs: jax.Array, fft_len: int) -> jax.Array:
    """f32[B,2,T] binaural RIRs -> c64[B,2,fft_len//2+1]."""
    return jnp.fft.rfft(rirs, n=fft_len, axis=-1)


@partial(jax.jit, static_argnames=("num_samples", "fft_len"))
def _spectrograms(rir_spec: jax.Array, clip_spec: jax.Array, num_samples: int, fft_len: int) -> jax.Array:
    """c64[B,2,L'] RIR spectra x c64[L'] clip spectrum -> f32[B,65,F,2].

    ``fft_len >= 2T - 1``, so the product is the linear (not circular) convolution; its first T
    samples are what SoundSpaces keeps (``binaural_convolved[:, :sampling_rate]``).
    """
    y = jnp.fft.irfft(rir_spec * clip_spec, n=fft_len, axis=-1)[..., :num_samples]
    return binaural_spectrogram(y)


def check_dtype(dtype: str) -> None:
    """Refuse a table dtype that is not one of ``DTYPES``."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")


def quantize(values: np.ndarray, dtype: str) -> tuple[np.ndarray, np.float32]:
    """(stored values, scale): ``values`` f[...] >= 0 as ``dtype``; decode as ``stored * scale``."""
    check_dtype(dtype)
    if dtype == "uint8":
        top = float(np.max(values)) if values.size else 0.0
        scale = np.float32(top / 255.0) if top > 0 else np.float32(1.0)
        q = np.empty(values.shape, np.uint8)
        # In slices: a float64 temporary of the whole table would cost 8x its uint8 size.
        flat_in, flat_out = values.reshape(-1), q.reshape(-1)
        step = 1 << 24
        for i in range(0, flat_in.size, step):
            chunk = flat_in[i:i + step].astype(np.float32) / scale
            flat_out[i:i + step] = np.clip(np.rint(chunk), 0, 255).astype(np.uint8)
        return q, scale
    return values.astype(dtype, copy=False), np.float32(1.0)


def accumulator(shape: tuple[int, ...], dtype: str) -> np.ndarray:
    """Zeros f16[shape] (f32 for float32 tables) in which a builder gathers a table before
    ``quantize_per_clip``: the uint8 scale needs the table's maximum, known only at the end, and
    float16 holds the spectrograms to ``max/2048`` at half float32's memory."""
    return np.zeros(shape, np.float32 if dtype == "float32" else np.float16)


def quantize_per_clip(out: np.ndarray, dtype: str) -> tuple[np.ndarray, np.ndarray]:
    """f[M, ...] -> (values [M, ...] of ``dtype``, scale f32[M]): ``quantize`` per clip, one scale
    per sound. A float table is ``out`` itself where the accumulator already has its dtype (no
    second copy of a table of several GB); a uint8 one is filled clip by clip."""
    if dtype == "uint8":
        values = np.empty(out.shape, np.uint8)
        scales = np.empty(out.shape[0], np.float32)
        for j in range(out.shape[0]):
            values[j], scales[j] = quantize(out[j], dtype)
        return values, scales
    check_dtype(dtype)
    return out.astype(dtype, copy=False), np.ones(out.shape[0], np.float32)


def build_scene_table(
    rir_rows: Callable[[int], np.ndarray],
    num_nodes: int,
    clips: np.ndarray,
    sample_rate: int,
    *,
    dtype: str = "uint8",
    batch: int = 32,
    progress: bool = False,
    desc: str = "spectrograms",
) -> tuple[np.ndarray, np.ndarray]:
    """Exact spectrogram tables of one scene for M clips.

    Args:
      rir_rows: ``rir_rows(r)`` returns f32[4, N, 2, T]: the binaural RIR heard at receiver node r
        facing each heading (project indices 0 E, 1 N, 2 W, 3 S) from each source node, (left,
        right) ear, truncated or zero padded to T = ``clips.shape[1]`` samples. Missing pairs are
        zeros (the caller masks them).
      num_nodes: N.
      clips: f32[M, T] mono clips at ``sample_rate`` (T = 1 s in SoundSpaces).
      dtype: storage, one of ``DTYPES`` (see the module docstring for the accuracy of each).
      batch: (heading, source) pairs per JAX call; bounds the working memory to about
        ``batch * 2 * fft_length(T) * 12`` bytes.

    Returns:
      (values [M, N, 4, N, 65, F, 2] of ``dtype``, scale f32[M]); decode as ``values * scale``.
    """
    clips = np.asarray(clips, np.float32)
    if clips.ndim != 2 or clips.shape[0] == 0:
        raise ValueError(f"clips must be f32[M,T] with M >= 1, got shape {clips.shape}")
    m, t = clips.shape
    n = int(num_nodes)
    fft_len = fft_length(t)
    bins, frames, _ = spectrogram_shape(t)
    clip_spec = jnp.fft.rfft(jnp.asarray(clips), n=fft_len, axis=-1)  # c64[M, L']
    out = accumulator((m, n, NUM_HEADINGS, n, bins, frames, 2), dtype)
    rows = range(n)
    if progress:
        from tqdm import tqdm

        rows = tqdm(rows, desc=desc, unit="receiver")
    pairs = NUM_HEADINGS * n
    for r in rows:
        row = np.asarray(rir_rows(r), np.float32)
        if row.shape != (NUM_HEADINGS, n, 2, t):
            raise ValueError(f"rir_rows({r}) must have shape {(NUM_HEADINGS, n, 2, t)}, got {row.shape}")
        flat = row.reshape(pairs, 2, t)
        for i in range(0, pairs, batch):
            chunk = flat[i:i + batch]
            k = chunk.shape[0]
            if k < batch:  # one compiled shape for every call
                chunk = np.concatenate([chunk, np.zeros((batch - k, 2, t), np.float32)])
            spec = _rir_spectra(jnp.asarray(chunk), fft_len)
            for j in range(m):
                s = np.asarray(_spectrograms(spec, clip_spec[j], t, fft_len))[:k]
                h, src = np.divmod(np.arange(i, i + k), n)
                out[j, r, h, src] = s
    return quantize_per_clip(out, dtype)


# --------------------------------------------------------------------------------------- cache
def write_table(path, key: str, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``arrays`` (one scene's table and whatever the caller keeps with it) atomically."""
    payload = dict(arrays)
    payload["meta.key"] = np.asarray(key)
    payload["meta.version"] = np.asarray(TABLE_VERSION)
    return write_checked_npz(path, payload)


def read_table(path, key: str) -> dict[str, np.ndarray]:
    """Read a file written by ``write_table`` for the same ``key``; its ``values`` are a read-only
    memory map of the file (module docstring), the other arrays are read.

    Raises:
      TableCacheError: unreadable or truncated file, failed checksum, another key or table version.
    """
    arrays = read_checked_npz(path, TableCacheError, "table cache file", mmap=("values",))
    if int(arrays.pop("meta.version", -1)) != TABLE_VERSION:
        raise TableCacheError(f"table cache file {path} was written by another table version")
    if str(arrays.pop("meta.key")) != key:
        raise TableCacheError(f"table cache file {path} was built from other inputs (key mismatch)")
    return arrays


def store_table(path, key: str, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``write_table``, then the table as ``read_table`` gives it: the values mapped from the file,
    so the process that built them no longer holds its own copy once the caller drops ``arrays``."""
    write_table(path, key, arrays)
    return read_table(path, key)


# -------------------------------------------------------------------------------------- serving
@dataclasses.dataclass(frozen=True, eq=False)
class SceneTable:
    """One scene's tables on the host: values [M, N, 4, N, 65, F, 2] (``dtype``), scale f32[M]."""

    values: np.ndarray
    scale: np.ndarray

    @property
    def num_nodes(self) -> int:
        return int(self.values.shape[1])

    @classmethod
    def of_sounds(cls, entries: Sequence[dict[str, np.ndarray]]) -> "SceneTable":
        """The table of M per-sound cache entries (``values`` [N, 4, N, 65, F, 2], ``scale`` f32[]),
        in order. One sound's values stay a view (of the mapped cache file, ``read_table``);
        several are stacked, which copies them into the process's memory."""
        values = entries[0]["values"][None] if len(entries) == 1 else np.stack([e["values"] for e in entries])
        return cls(values=values, scale=np.array([e["scale"] for e in entries], np.float32))


@struct.dataclass
class SpectrogramTable:
    """The audio source of scenes with dense tables: S scene slots, M sounds, N = N_max nodes
    (an ``audio.source.AudioSource``).

    Attributes:
      values: [S, M, N, 4, N, 65, F, 2] uint8, float16 or float32; padded nodes and slots are 0.
      scale: f32[S, M] decode factor (1 for float tables).
      rir_mask: bool[S, N, N] the pair's RIRs existed; False pairs are served as zeros, so the env
        must consult this (or ``SceneBank.rir_mask``, which holds the same) to know it.
      sound_names: the M sounds (static); ``EnvState.sound`` indexes them.
      sample_rate: Hz (static).
    """

    values: jax.Array
    scale: jax.Array
    rir_mask: jax.Array
    sound_names: tuple = struct.field(pytree_node=False)
    sample_rate: int = struct.field(pytree_node=False)

    @property
    def num_sounds(self) -> int:
        return len(self.sound_names)

    @property
    def nbytes(self) -> int:
        return sum(x.nbytes for x in jax.tree_util.tree_leaves(self))

    @classmethod
    def stack(cls, tables: Sequence[SceneTable], rir_masks: Sequence[np.ndarray], sound_names: Sequence[str],
              sample_rate: int, max_nodes: int | None = None, num_slots: int | None = None) -> "SpectrogramTable":
        """Pad the scenes' tables like ``SceneBank.stack(scenes, max_nodes, num_slots)`` and stack them."""
        if not tables:
            raise ValueError("a SpectrogramTable needs at least one scene")
        dtypes = {t.values.dtype for t in tables}
        if len(dtypes) != 1:
            raise ValueError(f"scene tables have several dtypes: {sorted(map(str, dtypes))}")
        m = len(sound_names)
        sizes = [t.num_nodes for t in tables]
        if any(t.values.shape[0] != m for t in tables):
            raise ValueError(f"every scene table must hold the {m} sounds {list(sound_names)}")
        n = max(sizes) if max_nodes is None else int(max_nodes)
        s = len(tables) if num_slots is None else int(num_slots)
        if n < max(sizes) or s < len(tables):
            raise ValueError(f"max_nodes={n} / num_slots={s} cannot hold {len(tables)} scenes of up to {max(sizes)} nodes")
        tail = tables[0].values.shape[4:]
        values = np.zeros((s, m, n, NUM_HEADINGS, n) + tail, dtypes.pop())
        scale = np.ones((s, m), np.float32)
        mask = np.zeros((s, n, n), bool)
        for i, (t, rm) in enumerate(zip(tables, rir_masks)):
            k = t.num_nodes
            values[i, :, :k, :, :k] = t.values
            scale[i] = t.scale
            mask[i, :k, :k] = rm
        return cls(values=jnp.asarray(values), scale=jnp.asarray(scale), rir_mask=jnp.asarray(mask),
                   sound_names=tuple(sound_names), sample_rate=int(sample_rate))

    def check_matches(self, bank) -> None:
        """Raise ValueError unless this table has ``bank``'s slots, node padding, rate and mask."""
        s, _, n = self.values.shape[:3]
        if (s, n) != tuple(bank.node_mask.shape):
            raise ValueError(f"SpectrogramTable holds {s} slots x {n} nodes but the SceneBank {tuple(bank.node_mask.shape)}")
        rates = set(map(int, np.asarray(bank.sample_rate)))
        if rates != {self.sample_rate}:
            raise ValueError(f"SpectrogramTable is at {self.sample_rate} Hz, the SceneBank at {sorted(rates)}")
        if not np.array_equal(np.asarray(self.rir_mask), np.asarray(bank.rir_mask)):
            raise ValueError("SpectrogramTable.rir_mask disagrees with SceneBank.rir_mask")

    def spectrogram(self, scene_idx, receiver, heading, source, sound) -> jax.Array:
        """f32[65, F, 2] the observation of ``sound`` at ``source`` heard at (``receiver``, ``heading``).

        All arguments are i32[] (vmap over them for a batch). A masked pair returns zeros.
        """
        v = self.values[scene_idx, sound, receiver, heading, source]
        return v.astype(jnp.float32) * self.scale[scene_idx, sound]

    def valid(self, scene_idx, receiver, source) -> jax.Array:
        """bool[]: the pair's RIRs existed (False: ``spectrogram`` is zeros standing for missing data)."""
        return self.rir_mask[scene_idx, receiver, source]
