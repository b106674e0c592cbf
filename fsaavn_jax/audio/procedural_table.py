"""Precomputed spectrogram tables of procedural scenes: the opt-in ``--audio table`` (issue 14).

The env renders the binaural spectrogram of a procedural scene at every step (``tap_bank.TapBank``:
2 rfft + 2 irfft of 92,160 points and the STFT; docs/benchmarks.md, "The rendered audio per observation"), while
SoundSpaces serves precomputed spectrograms. This module gives procedural scenes the same: for
every (receiver, heading, source) and every sound of the split's subset, the spectrogram the env
would render, built once by ``render_scene_table`` (the TapBank's own render, batched over a
receiver's (heading, source) pairs) and cached on disk with the SoundSpaces tables' format
(``write_table`` / ``read_table``).

Exactness: the table holds what the TapBank renders up to the storage's quantisation (uint8:
``scale/2 + max/2048``, the table is accumulated in float16; float16: ``max/2048``; float32: none);
``tests/test_procedural_table.py`` checks every entry against the TapBank's render, and against a
table built the independent way (``spectrogram_table.build_scene_table`` over the numpy + scipy
RIRs of ``soundspaces._procedural_rir_fn``, the TapBank's 1e-4 reference).

Memory: ``N^2 * 4 * 65 * F * 2`` values per scene per sound (F = 69 at 44.1 kHz, 26 at 16 kHz):
35,880 bytes per (receiver, source) pair in uint8 at 44.1 kHz. ``estimate`` gives the figure before
anything is built and ``check_memory`` refuses a table that does not fit in the memory available.

Building side by side: ``scene_tables`` claims each scene's build (``process_claim``, a
``<file>.building`` claim beside the cache file), so processes started together on a machine
without the cache (``paper_tables.py --workers 2``, one per core) build different scenes and read
each other's from the cache once written, instead of each building every scene; a claim whose
process died is taken over.

Serving: ``HostSpectrogramTable`` keeps each scene's table as a numpy array in host memory, unpadded,
and the env reads one observation per environment and step through ``jax.pure_callback``. Why not
a ``SpectrogramTable`` (device arrays) in ``env_params``: ``ppo.make_train`` closes over
``env_params``, and jax 0.10.2 embeds a closed-over array in the compiled program as a literal
constant, slow to lower and compile even at 0.5 GB, with extra peak memory (docs/benchmarks.md,
"Design measurements behind the code"); the 9 Replica-like training scenes' tables (3.6 GB) would not compile. A host
callback hands the program only the indices and gets back 16 x 9 KB per step. On a GPU that is a
small device-host round trip per step; ``procedural_spectrogram_table`` builds the device
``SpectrogramTable`` (padded like the bank) for code that passes ``env_params`` as an argument.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fsaavn_jax import process_claim
from fsaavn_jax.audio import acoustics, head, spectrogram
from fsaavn_jax.audio.acoustics import DEFAULT_TAPS, scene_acoustics
from fsaavn_jax.audio.spectrogram import spectrogram_shape
from fsaavn_jax.audio.spectrogram_table import (
    NUM_HEADINGS,
    TABLE_VERSION,
    SceneTable,
    SpectrogramTable,
    TableCacheError,
    accumulator,
    check_dtype,
    quantize_per_clip,
    read_table,
    store_table,
)
from fsaavn_jax.audio.tap_bank import TapBank, split_clips
from fsaavn_jax.cli_errors import UsageError
from fsaavn_jax.scenes.sets import default_cache_dir

CACHE_SUBDIR = f"procedural-spectrograms-v{TABLE_VERSION}"
FLAG = "--audio table"


# ------------------------------------------------------------------------------------ estimate
def table_bytes(num_nodes: int, num_sounds: int, sample_rate: int, dtype: str = "uint8") -> int:
    """Bytes of one scene's table: ``num_sounds * N * 4 * N * 65 * F * 2`` values of ``dtype``."""
    bins, frames, ears = spectrogram_shape(int(sample_rate))
    return int(num_sounds) * int(num_nodes) ** 2 * NUM_HEADINGS * bins * frames * ears * np.dtype(dtype).itemsize


@dataclasses.dataclass(frozen=True)
class TableEstimate:
    """What the tables of a list of scenes cost, in bytes."""

    resident: int  # every scene's table, unpadded (what ``HostSpectrogramTable`` holds)
    padded: int  # the same padded to the largest scene (what ``SpectrogramTable.stack`` allocates)
    build: int  # working memory while the largest scene is built (float16/32 buffer + results)
    scenes: int
    sounds: int
    dtype: str

    def describe(self) -> str:
        return (f"{self.scenes} scene(s) x {self.sounds} sound(s), {self.dtype}: {self.resident / 1e9:.2f} GB "
                f"resident ({self.padded / 1e9:.2f} GB if padded to the largest scene), up to "
                f"{self.build / 1e9:.2f} GB more while a scene is built")


def estimate(num_nodes: Sequence[int], num_sounds: int, sample_rate: int, dtype: str = "uint8") -> TableEstimate:
    """The cost of the tables of scenes of ``num_nodes`` nodes for ``num_sounds`` sounds."""
    check_dtype(dtype)
    sizes = [int(n) for n in num_nodes]
    big = max(sizes)
    one = table_bytes(big, num_sounds, sample_rate, dtype)
    # render_scene_table accumulates in float16 (float32 for float32 tables); a uint8 table is
    # quantised into a second array beside it, a float table is the work buffer itself.
    work = table_bytes(big, num_sounds, sample_rate, "float32" if dtype == "float32" else "float16")
    return TableEstimate(resident=sum(table_bytes(n, num_sounds, sample_rate, dtype) for n in sizes),
                         padded=len(sizes) * one, build=work + (one if dtype == "uint8" else 0),
                         scenes=len(sizes), sounds=int(num_sounds),
                         dtype=dtype)


def available_memory() -> int | None:
    """Bytes of host memory available now (MemAvailable, as ``memory.device_memory`` reads it on a
    CPU). The tables live in host memory whatever the accelerator, so the host is what counts."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_memory(est: TableEstimate, need_build: bool, log=print) -> None:
    """Print the estimate; raise ``UsageError`` (one line, naming the flag) when it exceeds the
    memory available now."""
    need = est.resident + (est.build if need_build else 0)
    avail = available_memory()
    log(f"{FLAG}: spectrogram tables of {est.describe()}"
        + ("" if avail is None else f"; {avail / 1e9:.1f} GB available"))
    if avail is not None and need > avail:
        raise UsageError(f"{FLAG}: the spectrogram tables need {need / 1e9:.1f} GB ({est.describe()}) but only "
                         f"{avail / 1e9:.1f} GB of memory is available; use fewer scenes (--num-scenes) or "
                         f"--audio render")


# ---------------------------------------------------------------------------------------- cache
def _code_digest() -> str:
    """SHA-256 of the source the values are computed by: the acoustic model, the head, the
    spectrogram, the TapBank class (its render) and the builder. The acoustic model has no version
    number, so any edit to them rebuilds the tables rather than serving stale values (a comment edit
    costs a rebuild too); edits elsewhere in ``tap_bank`` or in this module do not."""
    h = hashlib.sha256()
    for module in (acoustics, head, spectrogram):
        h.update(Path(module.__file__).read_bytes())
    for obj in (TapBank, _BUILDER):
        h.update(inspect.getsource(obj).encode())
    return h.hexdigest()


def scene_table_key(ps, clip: np.ndarray, dtype: str, code: str | None = None) -> str:
    """The cache key of one procedural scene's table for one clip: the table version, the code
    digest, the storage type, the sample rate, the taps kept, the clip's samples, and the scene's
    content (its node positions, their rooms and every array of its floor plan: the RIRs depend on
    nothing else)."""
    h = hashlib.sha256()
    h.update(f"{TABLE_VERSION}|{code or _code_digest()}|{dtype}|{ps.scene.sample_rate}|{DEFAULT_TAPS}|".encode())
    clip = np.ascontiguousarray(clip, np.float32)
    h.update(f"{clip.shape}|".encode() + clip.tobytes())
    for name, a in [("positions", ps.scene.positions), ("node_room", ps.node_room),
                    *sorted(ps.plan.to_arrays().items())]:
        a = np.ascontiguousarray(a)
        h.update(f"|{name}|{a.dtype.str}|{a.shape}|".encode() + a.tobytes())
    return h.hexdigest()


def cache_path(root: Path, ps, sound: str, dtype: str, key: str) -> Path:
    scene = re.sub(r"[^A-Za-z0-9_.-]+", "_", ps.scene.name)
    return Path(root) / CACHE_SUBDIR / scene / f"{ps.scene.num_nodes}nodes-{sound}-{dtype}-{key[:16]}.npz"


@dataclasses.dataclass
class BuildReport:
    cache_hits: int = 0
    built: int = 0  # (scene, sound) tables built
    spectrograms: int = 0  # spectrograms computed
    build_seconds: float = 0.0


def render_scene_table(taps, num_nodes: int, *, scene_idx: int = 0, dtype: str = "uint8", batch: int = 64,
                       progress: bool = False, desc: str = "spectrograms") -> tuple[np.ndarray, np.ndarray]:
    """Every spectrogram of one scene slot of a ``TapBank``, rendered by the TapBank itself.

    Returns (values [M, N, 4, N, 65, F, 2] of ``dtype``, scale f32[M]); decode as ``values * scale``.
    The entries are the env's own render (``TapBank.spectrogram``, the exact one), so a table run
    sees the observations of a render run up to the storage's quantisation. Why the TapBank and not
    a numpy RIR per entry: the RIR was the larger part of the build, and the batched render is far
    cheaper per spectrogram (docs/benchmarks.md, "audio/procedural_table.py"). ``batch``
    (heading, source) pairs are rendered per compiled call, one shape for every call.
    """
    m, n = taps.num_sounds, int(num_nodes)
    bins, frames, ears = spectrogram_shape(taps.num_samples)
    pairs = NUM_HEADINGS * n
    heading, source = (a.astype(np.int32) for a in np.divmod(np.arange(pairs), n))
    # Padded to a multiple of ``batch`` with pair 0 (rendered and dropped).
    pad = -pairs % batch
    heading, source = np.pad(heading, (0, pad)), np.pad(source, (0, pad))
    render = jax.jit(jax.vmap(lambda bank, r, h, s, snd: bank.spectrogram(scene_idx, r, h, s, snd),
                              in_axes=(None, None, 0, 0, None)))
    out = accumulator((m, n, NUM_HEADINGS, n, bins, frames, ears), dtype)  # as build_scene_table
    rows = range(n)
    if progress:
        from tqdm import tqdm

        rows = tqdm(rows, desc=desc, unit="receiver")
    for r in rows:
        for j in range(m):
            row = np.concatenate([np.asarray(render(taps, np.int32(r), jnp.asarray(heading[i:i + batch]),
                                                    jnp.asarray(source[i:i + batch]), np.int32(j)))
                                  for i in range(0, pairs + pad, batch)])[:pairs]
            out[j, r] = row.reshape(NUM_HEADINGS, n, bins, frames, ears)
    return quantize_per_clip(out, dtype)


def even_batch(pairs: int, most: int = 64) -> int:
    """The batch for ``render_scene_table`` that splits ``pairs`` into as few calls of at most
    ``most`` pairs as possible, all of about one size: the padding is then under one pair a call
    instead of up to ``most - 1`` in all (the 8-node test scenes' 32 pairs rendered 32 of padding at
    batch 64; a 50-node scene's 200, 56). Chosen by the caller, not inside the builder, whose source
    is part of the tables' cache key: a cached table stays valid whatever batch built it."""
    calls = -(-pairs // most)
    return -(-pairs // calls)


_BUILDER = render_scene_table  # what the cache key hashes (tests replace the module attribute)


def _cache_entries(ps, clips: np.ndarray, sound_names: Sequence[str], dtype: str, cache_dir=None):
    """([key], [path]) of one procedural scene's cached table, one per sound."""
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    code = _code_digest()
    keys = [scene_table_key(ps, np.asarray(clips[j], np.float32), dtype, code) for j in range(len(sound_names))]
    return keys, [cache_path(root, ps, name, dtype, k) for name, k in zip(sound_names, keys)]


def scene_table(ps, clips: np.ndarray, sound_names: Sequence[str], *, dtype: str = "uint8", cache_dir=None,
                use_cache: bool = True, progress: bool = False, report: BuildReport | None = None) -> SceneTable:
    """One procedural scene's table (values [M, N, 4, N, 65, F, 2] of ``dtype``, scale f32[M]) for
    the clips f32[M, T] named ``sound_names``: read from the cache, or built and written to it."""
    report = BuildReport() if report is None else report
    clips = np.asarray(clips, np.float32)
    keys, paths = _cache_entries(ps, clips, sound_names, dtype, cache_dir)
    cached = {}
    for j, (path, key) in enumerate(zip(paths, keys)):
        if use_cache and path.exists():
            try:
                cached[j] = read_table(path, key)
                report.cache_hits += 1
            except TableCacheError as err:
                warnings.warn(f"{err}; rebuilding it", stacklevel=2)
    todo = [j for j in range(len(sound_names)) if j not in cached]
    if todo:
        n = ps.scene.num_nodes
        t0 = time.perf_counter()
        taps = TapBank.stack([scene_acoustics(ps.plan, ps.scene)], clips[todo],
                             [sound_names[j] for j in todo])
        values, scales = render_scene_table(taps, n, dtype=dtype, batch=even_batch(NUM_HEADINGS * n),
                                            progress=progress, desc=f"{ps.scene.name} spectrograms")
        report.build_seconds += time.perf_counter() - t0
        report.built += len(todo)
        report.spectrograms += len(todo) * n * NUM_HEADINGS * n
        for i, j in enumerate(todo):
            entry = dict(values=values[i], scale=np.asarray(scales[i]))
            cached[j] = store_table(paths[j], keys[j], entry) if use_cache else entry
        del values
    return SceneTable.of_sounds([cached[j] for j in range(len(sound_names))])


def scene_tables(scenes, sound_split: str, sound_subset: str, *, dtype: str = "uint8", cache_dir=None,
                 use_cache: bool = True, progress: bool = False, memory_check: bool = True,
                 log=None) -> tuple[list[SceneTable], tuple[str, ...], BuildReport]:
    """The tables of procedural scenes (``sets.ProceduralScene``, in slot order) for the sounds of
    (``sound_split``, ``sound_subset``), the sounds ``tap_bank.procedural_tap_bank`` serves, in the
    same order. Prints the size estimate first and refuses (``UsageError``) tables that do not fit."""
    log = log or (lambda msg: print(msg, file=sys.stderr))
    if not scenes:
        raise ValueError("spectrogram tables need at least one scene")
    rates = {p.scene.sample_rate for p in scenes}
    if len(rates) != 1:
        raise ValueError(f"the scenes have several sample rates: {sorted(rates)}")
    rate = rates.pop()
    names, clips = split_clips(sound_split, sound_subset, rate)
    paths = [_cache_entries(p, clips, names, dtype, cache_dir)[1] for p in scenes]  # per scene, per sound
    if memory_check:
        est = estimate([p.scene.num_nodes for p in scenes], len(names), rate, dtype)
        # A build's working memory is needed only where a table is not in the cache (a second
        # training process beside a first one reads them all from it).
        need_build = not use_cache or not all(path.exists() for scene_paths in paths for path in scene_paths)
        check_memory(est, need_build=need_build, log=log)
    report = BuildReport()
    tables: dict[int, SceneTable] = {}
    pending, waiting = list(range(len(scenes))), set()
    while pending:
        deferred = []
        for i in pending:
            claim = _build_claim(paths[i]) if use_cache else None
            if claim is False:  # another live process builds this table: read it once it is written
                if i not in waiting:
                    log(f"{FLAG}: {scenes[i].scene.name}'s table is being built by another process; "
                        "building the others meanwhile")
                    waiting.add(i)
                deferred.append(i)
                continue
            try:
                tables[i] = scene_table(scenes[i], clips, names, dtype=dtype, cache_dir=cache_dir,
                                        use_cache=use_cache, progress=progress, report=report)
            finally:
                if claim:
                    process_claim.release(claim)
        if deferred and deferred == pending:  # nothing left to build here: wait for the other builders
            _wait(BUILD_POLL_S)
        pending = deferred
    if report.built:
        per = report.build_seconds / max(report.spectrograms, 1)
        log(f"{FLAG}: built {report.built} table(s), {report.spectrograms} spectrograms in "
            f"{report.build_seconds:.0f} s ({per * 1e3:.2f} ms each); {report.cache_hits} read from the cache")
    return [tables[i] for i in range(len(scenes))], tuple(names), report


BUILD_POLL_S = 5.0  # how often a process waiting for another's table looks for it


def _wait(seconds: float) -> None:
    time.sleep(seconds)  # a module function, so tests can stand in for the other process


def _build_claim(paths: Sequence[Path]) -> str | bool | None:
    """Before one scene's table is built, given its cache files (one per sound, ``_cache_entries``):
    None when every one is in the cache (nothing to build), the path of this process's build claim,
    or False when another live process holds it. Two training processes started together (one per
    core) on a machine without the cache then build different scenes, each reading the other's from
    the cache, instead of both building all."""
    if all(path.exists() for path in paths):
        return None
    claim = process_claim.claim(str(paths[0]) + ".building")
    return False if claim is None else claim


# -------------------------------------------------------------------------------------- serving
class _HostStore:
    """Each scene's table values [M, N_s, 4, N_s, 65, F, 2] in host memory. Hashed and compared by
    identity: it is a static field of ``HostSpectrogramTable`` (part of the pytree's structure, so
    jit's cache key), and two stores are the same audio only if they are the same object."""

    def __init__(self, values: Sequence[np.ndarray]):
        self.values = [np.asarray(v) for v in values]
        self.dtype = self.values[0].dtype
        self.nodes = np.array([v.shape[1] for v in self.values], np.int64)
        self.sounds = int(self.values[0].shape[0])

    @property
    def nbytes(self) -> int:
        return int(sum(v.nbytes for v in self.values))

    def gather(self, scene, receiver, heading, source, sound) -> np.ndarray:
        """[..., 65, F, 2] of the stored dtype for index arrays of one broadcast shape (the batch
        of a vmapped call). Indices outside a scene (padded slots or nodes, which the env never
        samples) give zeros, as the padded entries of a ``SpectrogramTable`` do."""
        idx = np.broadcast_arrays(*(np.asarray(a, np.int64) for a in (scene, receiver, heading, source, sound)))
        shape = idx[0].shape
        s, r, h, t, m = (a.reshape(-1) for a in idx)
        out = np.zeros((s.size,) + self.values[0].shape[4:], self.dtype)
        real = (s >= 0) & (s < len(self.values)) & (m >= 0) & (m < self.sounds) & (h >= 0) & (h < NUM_HEADINGS)
        nodes = np.where(real, self.nodes[np.clip(s, 0, len(self.values) - 1)], 0)
        real &= (r >= 0) & (r < nodes) & (t >= 0) & (t < nodes)
        for k in np.unique(s[real]):
            sel = np.flatnonzero(real & (s == k))
            out[sel] = self.values[k][m[sel], r[sel], h[sel], t[sel]]
        return out.reshape(shape + out.shape[1:])


@struct.dataclass
class HostSpectrogramTable:
    """The audio source of ``--audio table``: precomputed spectrograms served from host memory.

    Attributes:
      scale: f32[S, M] decode factor per (scene slot, sound) (1 for float tables; padded slots 1).
      num_nodes: i32[S] real nodes per slot (0 for padded slots).
      store: (static) the tables, unpadded, on the host.
      sound_names: the M sounds (static); ``EnvState.sound`` indexes them.
      sample_rate: Hz (static).
    """

    scale: jax.Array
    num_nodes: jax.Array
    store: _HostStore = struct.field(pytree_node=False)
    sound_names: tuple = struct.field(pytree_node=False)
    sample_rate: int = struct.field(pytree_node=False)

    @classmethod
    def from_tables(cls, tables: Sequence[SceneTable], sound_names: Sequence[str], sample_rate: int,
                    num_slots: int | None = None) -> "HostSpectrogramTable":
        if not tables:
            raise ValueError("a HostSpectrogramTable needs at least one scene")
        s = len(tables) if num_slots is None else int(num_slots)
        if s < len(tables):
            raise ValueError(f"num_slots={s} cannot hold {len(tables)} scenes")
        if any(t.values.shape[0] != len(sound_names) for t in tables):
            raise ValueError(f"every scene table must hold the {len(sound_names)} sounds {list(sound_names)}")
        scale = np.ones((s, len(sound_names)), np.float32)
        nodes = np.zeros(s, np.int32)
        for i, t in enumerate(tables):
            scale[i] = t.scale
            nodes[i] = t.num_nodes
        return cls(scale=jnp.asarray(scale), num_nodes=jnp.asarray(nodes), store=_HostStore([t.values for t in tables]),
                   sound_names=tuple(sound_names), sample_rate=int(sample_rate))

    @property
    def num_sounds(self) -> int:
        return len(self.sound_names)

    @property
    def nbytes(self) -> int:
        return self.store.nbytes + sum(x.nbytes for x in jax.tree_util.tree_leaves(self))

    def check_matches(self, bank) -> None:
        """Raise ValueError unless this table has ``bank``'s slots, real nodes and sample rate."""
        if self.num_nodes.shape[0] != bank.num_slots:
            raise ValueError(f"HostSpectrogramTable holds {self.num_nodes.shape[0]} slots, the SceneBank {bank.num_slots}")
        real = np.asarray(bank.node_mask).sum(axis=1)
        if not np.array_equal(real, np.asarray(self.num_nodes)):
            raise ValueError(f"HostSpectrogramTable's scenes have {np.asarray(self.num_nodes).tolist()} nodes, "
                             f"the SceneBank's {real.tolist()}")
        rates = set(map(int, np.asarray(bank.sample_rate)))
        if rates != {self.sample_rate}:
            raise ValueError(f"HostSpectrogramTable is at {self.sample_rate} Hz, the SceneBank at {sorted(rates)}")

    def spectrogram(self, scene_idx, receiver, heading, source, sound) -> jax.Array:
        """f32[65, F, 2] the observation of ``sound`` at ``source`` heard at (``receiver``, ``heading``);
        the audio-source interface of ``envs.AVNavEnv`` (all arguments i32[], vmapped for a batch).

        The host returns the stored values (a quarter of the bytes in uint8) and the decode is the
        same arithmetic as ``SpectrogramTable.spectrogram``, so both serve identical values."""
        tail = self.store.values[0].shape[4:]
        shape = jax.ShapeDtypeStruct(tail, self.store.dtype)
        # expand_dims: under vmap the callback receives the whole batch in one call (unbatched
        # arguments with size-1 axes, which the gather broadcasts).
        v = jax.pure_callback(self.store.gather, shape, scene_idx, receiver, heading, source, sound,
                              vmap_method="expand_dims")
        return v.astype(jnp.float32) * self.scale[scene_idx, sound]


def procedural_host_table(scenes, bank, sound_split: str, sound_subset: str, *, dtype: str = "uint8",
                          cache_dir=None, use_cache: bool = True, progress: bool = False,
                          log=None) -> HostSpectrogramTable:
    """``--audio table``: the ``HostSpectrogramTable`` of loaded procedural scenes (slot order) and
    the sounds of (``sound_split``, ``sound_subset``), for ``bank``, their ``SceneBank`` (checked)."""
    tables, names, _ = scene_tables(scenes, sound_split, sound_subset, dtype=dtype, cache_dir=cache_dir,
                                    use_cache=use_cache, progress=progress, log=log)
    table = HostSpectrogramTable.from_tables(tables, names, scenes[0].scene.sample_rate, num_slots=bank.num_slots)
    table.check_matches(bank)
    return table


def procedural_spectrogram_table(scenes, bank, sound_split: str, sound_subset: str, *, dtype: str = "uint8",
                                 cache_dir=None, use_cache: bool = True, progress: bool = False,
                                 log=None) -> SpectrogramTable:
    """The device ``SpectrogramTable`` of the same tables, padded like ``bank`` (``SpectrogramTable.stack``
    allocates S slots of ``bank.max_nodes`` nodes: ``TableEstimate.padded``, plus the device copy).
    Not for ``ppo.make_train``, which would embed it as a constant (module docstring)."""
    tables, names, _ = scene_tables(scenes, sound_split, sound_subset, dtype=dtype, cache_dir=cache_dir,
                                    use_cache=use_cache, progress=progress, log=log)
    masks = [np.asarray(p.scene.rir_mask, bool) for p in scenes]
    table = SpectrogramTable.stack(tables, masks, names, scenes[0].scene.sample_rate, max_nodes=bank.max_nodes,
                                   num_slots=bank.num_slots)
    table.check_matches(bank)
    return table
