"""Real SoundSpaces (v1) data without habitat-sim: a loader and an exporter for its on-disk layout.

Layout (under ``data_dir``, as SoundSpaces' ``soundspaces/README.md`` describes it)::

    metadata/<dataset>/<scene>/points.txt      index, x, y, z (mesh frame), tab separated
    metadata/<dataset>/<scene>/graph.pkl       pickled networkx Graph, node attribute 'point' (habitat frame)
    binaural_rirs/<dataset>/<scene>/<azimuth>/<receiver>_<source>.wav   float32 stereo RIR
    scene_observations/<dataset>/<scene>.pkl   {(node, rotation angle): {'rgb', 'depth', ...}}
    sounds/1s_all/<sound>.wav                  the 102 one-second mono clips
    datasets/audionav/<dataset>/v1/<split>/<split>.json.gz  (+ content/<scene>.json.gz) episodes

``load_soundspaces`` reads it into a ``SceneBank`` plus a ``SpectrogramTable`` audio source;
``export_soundspaces`` writes any ``Scene`` (procedural ones with their physically based RIRs) into it.
It belongs to the data layer (``fsaavn_jax/data``), not to ``scenes/``, because it builds both the
scenes and their audio; ``data.load(env, split, "soundspaces", ...)`` is how runs call it.

Conventions (facts from facebookresearch/sound-spaces; the tests check each mapping on a hand-made
graph, ``tests/test_soundspaces.py``):

* Frames. ``soundspaces/utils.py::load_metadata`` turns a points.txt row (i, x, y, z) in the mesh
  frame into the habitat point ``(x, z - h0, -y)`` (h0 = 1.5528907 for Replica, 1.5 for MP3D);
  graph nodes carry that point as ``'point'``. Habitat is +X right, +Y up, -Z forward. This project's
  plane is ``(x, y) = (X, -Z)``, which is the mesh frame's (x, y): east = +X, north = -Z.
* Rotation. The agent's rotation angle θ is about +Y from facing -Z, counter-clockwise seen from
  above (``simulator.py``: "the agent rotates about +Y starting from -Z counterclockwise"); TurnLeft
  adds 90, TurnRight subtracts 90. Facing -Z is north, so θ = 0, 90, 180, 270 face N, W, S, E:
  heading ``h = (θ / 90 + 1) mod 4`` and TurnLeft = h + 1, as in ``scene.py``.
* MoveForward. ``SoundSpacesSim.step`` moves to the graph neighbour whose direction
  ``round(deg(atan2(dz, dx))) mod 360`` equals ``get_orientation() = (270 - θ) mod 360``. With
  dy = -dz that is the neighbour one grid step along heading h, i.e. ``Scene.neighbors[n, h]``.
  Edges whose direction is no multiple of 90 degrees can never be walked by that rule; they are
  dropped (and counted in the report) rather than kept for distances only.
* RIR azimuth. ``azimuth_angle = -θ mod 360`` names the RIR folder (mesh frame, clockwise from +y):
  h = 0 E, 1 N, 2 W, 3 S read folders 90, 0, 270, 180.
* Observations are keyed by (node, θ) (``scripts/cache_observations.py`` renders θ in 0, 90, 180,
  270); depth is habitat's normalised depth, metres / 10 clipped to [0, 1] (MIN 0, MAX 10 m).
* Positions to nodes: ``position_encoding`` formats a habitat point as ``'{:.2f}_{:.2f}_{:.2f}'``;
  an episode position with no such node is SoundSpaces' "Position misalignment" error.

Missing data. The public RIR download lacks some (receiver, source) pairs. A pair is *masked*
(``Scene.rir_mask[r, s] = False``) when any of its four azimuth files is absent or empty (SoundSpaces
itself serves silence for an empty file); the audio source then serves zeros *and* the mask says so
(``info["audio_valid"]`` in the env). Each scene's count is printed and returned in the report.
Errors that mean the data are wrong rather than incomplete (an unreadable WAV, a wrong sample rate, a
truncated pickle, a node with no position, a position misalignment) raise ``SoundSpacesError``
naming the file.
"""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import io
import json
import os
import pickle
import struct as _struct
import sys
import time
import warnings
import zlib
from collections import deque
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import numpy as np
import scipy.io.wavfile
import scipy.signal
import scipy.sparse
import scipy.sparse.csgraph

from fsaavn_jax.audio import acoustics, head
from fsaavn_jax.audio import sounds as sound_lib
from fsaavn_jax.audio.spectrogram import binaural_spectrogram
from fsaavn_jax.audio.spectrogram_table import (
    DTYPES,
    TABLE_VERSION,
    SceneTable,
    SpectrogramTable,
    TableCacheError,
    build_scene_table,
    check_dtype,
    read_table,
    store_table,
)
from fsaavn_jax.conventions import NUM_HEADINGS
from fsaavn_jax.scenes.episodes import EpisodeTable
from fsaavn_jax.scenes.scene import Scene, SceneBank, SceneError
from fsaavn_jax.scenes.sets import ProceduralScene, default_cache_dir, load_procedural


class SoundSpacesError(SceneError):
    """SoundSpaces data are missing or malformed. The message names the file and the problem."""


class UnreadableRirError(SoundSpacesError):
    """A RIR WAV cannot be parsed (``load_soundspaces(on_bad_rir="mask")`` masks such pairs instead)."""


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
    grid_size: float
    sample_rate: int
    mesh_height: float  # subtracted from the mesh z to give habitat's Y (soundspaces/utils.py)
    scene_id: str  # how episode files name a scene's mesh


DATASETS = {
    "replica": DatasetInfo(0.5, 44100, 1.5528907, "replica/{scene}/habitat/mesh_semantic.ply"),
    "mp3d": DatasetInfo(1.0, 16000, 1.5, "mp3d/{scene}/{scene}.glb"),
}
ROTATIONS = (0, 90, 180, 270)
MAX_DEPTH = 10.0
VERSION = "v1"
# Split folders of datasets/audionav/<dataset>/v1, tried in order. ``<split>_telephone`` and
# ``test_multiple_unheard`` are the names SoundSpaces' configs and READMEs use; the others are the
# plausible names of the remaining heard/unheard folders (pass ``episodes_split`` to name one).
SPLIT_DIRS = {
    "telephone": {s: [f"{s}_telephone"] for s in ("train", "val", "test")},
    "heard": {"train": ["train_multiple", "train_multiple_heard", "train_heard"],
              "val": ["val_multiple_heard", "val_heard", "val_multiple"],
              "test": ["test_multiple_heard", "test_heard", "test_multiple"]},
    "unheard": {"train": ["train_multiple", "train_multiple_unheard", "train_unheard"],
                "val": ["val_multiple_unheard", "val_unheard"],
                "test": ["test_multiple_unheard", "test_unheard"]},
}
CACHE_SUBDIR = f"soundspaces-spectrograms-v{TABLE_VERSION}"


# ------------------------------------------------------------------------------- conventions
def heading_of_rotation(angle) -> int:
    """Project heading (0 E, 1 N, 2 W, 3 S) of SoundSpaces' rotation angle θ in degrees (0 faces -Z)."""
    a = int(round(float(angle))) % 360
    if a % 90:
        raise ValueError(f"SoundSpaces rotations are multiples of 90 degrees, got {angle}")
    return (a // 90 + 1) % NUM_HEADINGS


def rotation_of_heading(h: int) -> int:
    """SoundSpaces rotation angle θ (degrees) that faces project heading ``h``."""
    return ((int(h) - 1) % NUM_HEADINGS) * 90


def azimuth_of_rotation(angle) -> int:
    """The RIR folder name for rotation θ: SoundSpaces' ``azimuth_angle = -θ mod 360``."""
    return (-int(round(float(angle)))) % 360


def azimuth_of_heading(h: int) -> int:
    """RIR folder of project heading ``h``: 0 E -> 90, 1 N -> 0, 2 W -> 270, 3 S -> 180."""
    return azimuth_of_rotation(rotation_of_heading(h))


def plane_from_habitat(points) -> np.ndarray:
    """f64[...,2] project (x, y) = (X, -Z) of habitat points f[...,3]."""
    p = np.asarray(points, np.float64)
    return np.stack([p[..., 0], -p[..., 2]], axis=-1)


def habitat_from_plane(xy, height: float = 0.0) -> np.ndarray:
    """f64[...,3] habitat (X, Y, Z) = (x, height, -y) of project points f[...,2]."""
    p = np.asarray(xy, np.float64)
    return np.stack([p[..., 0], np.full(p.shape[:-1], float(height)), -p[..., 1]], axis=-1)


def habitat_from_mesh(rows: np.ndarray, dataset: str) -> np.ndarray:
    """f64[P,3] habitat points of points.txt rows f[P,4] (index, x, y, z): ``load_metadata``'s
    ``(x, z - h0, -y)``."""
    h0 = DATASETS[dataset].mesh_height
    return np.stack([rows[:, 1], rows[:, 3] - h0, -rows[:, 2]], axis=1)


def position_key(point) -> str:
    """SoundSpaces' ``position_encoding``: a habitat point as ``'{:.2f}_{:.2f}_{:.2f}'``."""
    return "{:.2f}_{:.2f}_{:.2f}".format(*(float(v) for v in point))


def rotation_of_quaternion(q) -> int:
    """Rotation angle θ (degrees, int mod 360) of a habitat quaternion ``[x, y, z, w]`` about +Y,
    as ``int(round(deg(quat_to_angle_axis(quat_from_coeffs(q))[0]))) % 360`` with axis +Y."""
    x, y, z, w = (float(v) for v in q)
    if abs(x) > 1e-4 or abs(z) > 1e-4:
        raise ValueError(f"rotation {list(q)} is not about the vertical axis")
    return int(round(np.rad2deg(2.0 * np.arctan2(y, w)))) % 360


def quaternion_of_rotation(angle) -> list[float]:
    """Habitat quaternion coefficients ``[x, y, z, w]`` of rotation θ degrees about +Y."""
    half = np.deg2rad(float(angle)) / 2.0
    return [0.0, float(np.sin(half)), 0.0, float(np.cos(half))]


def soundspaces_direction(p1, p2) -> int:
    """``int(np.around(np.rad2deg(np.arctan2(dz, dx)))) % 360``: SoundSpaces' MoveForward angle of
    the step from habitat point p1 to p2."""
    return int(np.around(np.rad2deg(np.arctan2(p2[2] - p1[2], p2[0] - p1[0])))) % 360


# ------------------------------------------------------------------------ pickles without deps
class _PickledObject:
    """Stands for a class this module does not import (a networkx graph): keeps its pickled state."""

    def __setstate__(self, state):
        self.__dict__["_state"] = state


class _PickledDict(dict):
    """Stands for a dict subclass (habitat's ``Observations``)."""

    def __setstate__(self, state):
        if isinstance(state, dict):
            self.__dict__.update(state)


_SAFE_BUILTINS = {"set", "frozenset", "tuple", "list", "dict", "complex", "bytearray", "bytes", "slice",
                  "range", "object", "bool", "int", "float", "str"}
_NUMPY_NAMES = {"_reconstruct", "scalar", "ndarray", "dtype", "_frombuffer"}


class _Unpickler(pickle.Unpickler):
    """Reads SoundSpaces pickles without networkx or habitat, and refuses to run arbitrary code.

    networkx classes become ``_PickledObject`` and habitat classes ``_PickledDict``; numpy arrays and
    scalars are rebuilt (numpy 1.x pickles name ``numpy.core``, which numpy 2 calls ``numpy._core``).
    Any other global is refused, so a pickle cannot call into other modules.
    """

    def find_class(self, module, name):
        top = module.split(".")[0]
        if (module == "builtins" and name in _SAFE_BUILTINS) or (module, name) in {
            ("collections", "OrderedDict"), ("collections", "defaultdict"), ("copyreg", "_reconstructor"),
            ("copy_reg", "_reconstructor"), ("__builtin__", "object"),
            ("_codecs", "encode"),  # protocol 2 writes bytes as _codecs.encode(str, 'latin1')
        }:
            return super().find_class("builtins" if module == "__builtin__" else module, name)
        if top == "numpy" and (name in _NUMPY_NAMES or module == "numpy.dtypes"):
            if module.startswith("numpy.core") and int(np.__version__.split(".")[0]) >= 2:
                module = "numpy._core" + module[len("numpy.core"):]
            return super().find_class(module, name)
        if top == "networkx":
            return _PickledObject
        if top == "habitat":
            return _PickledDict
        raise pickle.UnpicklingError(f"refusing to load {module}.{name} (not plain data)")


def read_pickle(path, what: str):
    """Unpickle ``path``; raises SoundSpacesError naming it when missing, truncated or foreign."""
    path = Path(path)
    if not path.is_file():
        raise SoundSpacesError(f"{path}: {what} is missing")
    try:
        with open(path, "rb") as f:
            return _Unpickler(f).load()
    except (EOFError, pickle.UnpicklingError, ValueError, TypeError, AttributeError, ImportError, IndexError,
            KeyError, _struct.error, MemoryError) as e:
        raise SoundSpacesError(f"{path}: {what} is truncated or corrupt ({type(e).__name__}: {e})") from e


class _PortablePickler(pickle.Pickler):
    """Pickles numpy arrays as ``numpy.ndarray(shape, dtype, buffer)``: the same global in numpy 1.x
    and 2.x, so SoundSpaces' numpy 1.x tools can read what numpy 2 writes (its own reduction names
    ``numpy._core``, absent from numpy 1.x)."""

    dispatch_table = {np.ndarray: lambda a: (np.ndarray, (a.shape, a.dtype.str, np.ascontiguousarray(a).tobytes()))}


def write_pickle(path, obj) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        _PortablePickler(f, protocol=4).dump(obj)  # Python >= 3.4 reads protocol 4


# ------------------------------------------------------------------------------------ metadata
@dataclasses.dataclass(frozen=True)
class SceneGraph:
    """A scene's navigability graph as read from metadata/ (before Scene.from_graph).

    Attributes (N nodes): ids i64[N] SoundSpaces node ids (sorted); points f64[N,3] habitat points;
    edges i64[E,2] indices into ids; dropped_edges: edges SoundSpaces' MoveForward can never walk.
    """

    ids: np.ndarray
    points: np.ndarray
    edges: np.ndarray
    dropped_edges: int
    graph_file: Path


def _graph_state(obj, path: Path):
    state = obj.__dict__.get("_state", obj.__dict__) if isinstance(obj, _PickledObject) else None
    if isinstance(state, tuple):  # (dict, slots) form
        state = state[0]
    if not isinstance(state, dict):
        raise SoundSpacesError(f"{path}: does not hold a networkx graph (got {type(obj).__name__})")
    nodes = state.get("_node", state.get("node"))  # networkx >= 2 names it _node, 1.x node
    adj = state.get("_adj", state.get("adj"))
    if not isinstance(nodes, dict) or not isinstance(adj, dict):
        raise SoundSpacesError(f"{path}: does not hold a networkx graph (no node/adjacency tables)")
    return nodes, adj


def read_metadata(data_dir, dataset: str, scene: str) -> SceneGraph:
    """Read ``metadata/<dataset>/<scene>/{points.txt, graph.pkl}``.

    Raises SoundSpacesError naming the file for: a missing directory or file, an unparsable
    points.txt, a truncated or foreign graph.pkl, a graph node with no position (no 'point' attribute
    or no points.txt row), and a position misalignment (a node's point is not its points.txt row).
    """
    folder = Path(data_dir) / "metadata" / dataset / scene
    if not folder.is_dir():
        raise SoundSpacesError(f"{folder}: metadata directory of scene {scene!r} is missing")
    points_file, graph_file = folder / "points.txt", folder / "graph.pkl"
    if not points_file.is_file():
        raise SoundSpacesError(f"{points_file}: points.txt is missing")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty file warns; we raise below instead
            rows = np.loadtxt(points_file, delimiter="\t", ndmin=2)
    except ValueError as e:
        raise SoundSpacesError(f"{points_file}: cannot parse as tab-separated numbers ({e})") from e
    if rows.ndim != 2 or rows.shape[1] != 4 or rows.shape[0] == 0:
        raise SoundSpacesError(f"{points_file}: expected rows of (index, x, y, z), got shape {rows.shape}")
    mesh_points = habitat_from_mesh(rows, dataset)
    nodes, adj = _graph_state(read_pickle(graph_file, "graph.pkl"), graph_file)
    ids = np.array(sorted(int(k) for k in nodes), dtype=np.int64)
    if ids.size < 2:
        raise SoundSpacesError(f"{graph_file}: the graph has {ids.size} node(s); a scene needs two or more")
    points = np.zeros((ids.size, 3))
    for i, k in enumerate(ids):
        attrs = nodes[k] if k in nodes else nodes[int(k)]
        if not isinstance(attrs, dict) or "point" not in attrs or attrs["point"] is None:
            raise SoundSpacesError(f"{graph_file}: graph node {k} has no position (no 'point' attribute)")
        p = np.asarray(attrs["point"], np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise SoundSpacesError(f"{graph_file}: graph node {k} has an invalid position {attrs['point']!r}")
        if k >= rows.shape[0] or k < 0:
            raise SoundSpacesError(f"{graph_file}: graph node {k} has no position: {points_file} has only "
                                   f"{rows.shape[0]} rows")
        # points.txt's first column is the row's index; SoundSpaces indexes rows by position.
        if abs(mesh_points[k] - p).max() > 0.005:
            raise SoundSpacesError(
                f"{graph_file}: position misalignment: node {k} is at {p.round(4).tolist()} but row {k} of "
                f"{points_file} gives {mesh_points[k].round(4).tolist()}")
        points[i] = p
    index = {int(k): i for i, k in enumerate(ids)}
    edges, dropped = [], 0
    for u, nbrs in adj.items():
        for v in nbrs:
            u, v = int(u), int(v)
            if u >= v:
                continue  # undirected: each edge once
            if u not in index or v not in index:
                raise SoundSpacesError(f"{graph_file}: edge ({u}, {v}) names a node that is not in the graph")
            a, b = index[u], index[v]
            if soundspaces_direction(points[a], points[b]) % 90:
                dropped += 1
                continue
            edges.append((a, b))
    return SceneGraph(ids, points, np.asarray(edges, np.int64).reshape(-1, 2), dropped, graph_file)


def _largest_component(n: int, edges: np.ndarray) -> np.ndarray:
    adj = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, labels = scipy.sparse.csgraph.connected_components(adj, directed=False)
    return np.flatnonzero(labels == np.argmax(np.bincount(labels)))


# -------------------------------------------------------------------------------- observations
def _resize(img: np.ndarray, size: int, what: str, path: Path) -> np.ndarray:
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    if h != w or h % size:
        raise SoundSpacesError(f"{path}: {what} views are {h}x{w}; cannot reduce them to {size}x{size} "
                               f"(needs a square view whose side is a multiple of {size})")
    f = h // size
    return img.reshape(size, f, size, f, img.shape[2]).astype(np.float64).mean(axis=(1, 3))


def read_observations(data_dir, dataset: str, scene: str, ids: np.ndarray, image_size: int):
    """(depth f32[N,4,S,S,1] in [0,1], rgb u8[N,4,S,S,3]) of nodes ``ids`` from the scene's cached
    observations, heading h read from rotation ``rotation_of_heading(h)``; views larger than
    ``image_size`` by an integer factor are block averaged."""
    path = Path(data_dir) / "scene_observations" / dataset / f"{scene}.pkl"
    frames = read_pickle(path, "scene observations")
    if not isinstance(frames, dict):
        raise SoundSpacesError(f"{path}: expected a dict {{(node, angle): observations}}, got {type(frames).__name__}")
    n = ids.size
    depth = np.zeros((n, NUM_HEADINGS, image_size, image_size, 1), np.float32)
    rgb = np.zeros((n, NUM_HEADINGS, image_size, image_size, 3), np.uint8)
    for i, k in enumerate(ids):
        for h in range(NUM_HEADINGS):
            key = (int(k), rotation_of_heading(h))
            obs = frames.get(key)
            if obs is None:
                raise SoundSpacesError(f"{path}: no observation for (node, angle) = {key}")
            if "depth" not in obs or "rgb" not in obs:
                raise SoundSpacesError(f"{path}: observation {key} lacks 'depth' or 'rgb' (has {sorted(obs)})")
            d = np.asarray(obs["depth"], np.float32)
            d = d[..., None] if d.ndim == 2 else d
            c = np.asarray(obs["rgb"])
            if d.ndim != 3 or d.shape[2] != 1 or c.ndim != 3 or c.shape[2] not in (3, 4) or c.shape[:2] != d.shape[:2]:
                raise SoundSpacesError(f"{path}: observation {key} has depth {d.shape} and rgb {c.shape}; expected "
                                       f"[H,W,1] and [H,W,3] (or RGBA)")
            if not np.all(np.isfinite(d)) or d.min() < -1e-6 or d.max() > 1 + 1e-6:
                raise SoundSpacesError(f"{path}: observation {key} depth lies in [{d.min()}, {d.max()}]; expected "
                                       f"habitat's normalised depth in [0, 1] (metres / {MAX_DEPTH:g})")
            depth[i, h] = np.clip(_resize(d, image_size, "depth", path), 0.0, 1.0)
            rgb[i, h] = np.clip(np.rint(_resize(c[..., :3], image_size, "rgb", path)), 0, 255)
    return depth, rgb


# ---------------------------------------------------------------------------------------- RIRs
def rir_folder(data_dir, dataset: str, scene: str) -> Path:
    return Path(data_dir) / "binaural_rirs" / dataset / scene


def rir_path(folder: Path, heading: int, receiver_id: int, source_id: int) -> Path:
    return folder / str(azimuth_of_heading(heading)) / f"{receiver_id}_{source_id}.wav"


@dataclasses.dataclass
class RirIndex:
    """Which RIR files exist for a scene's nodes. present/empty: bool[4, N, N] per (heading, r, s)."""

    present: np.ndarray
    empty: np.ndarray
    digest: str  # of every file's (name, size, mtime): the spectrogram cache key's RIR part

    @property
    def pair_mask(self) -> np.ndarray:
        """bool[N,N]: every heading's file exists and is not empty."""
        return (self.present & ~self.empty).all(axis=0)


def index_rirs(folder: Path, ids: np.ndarray) -> RirIndex:
    """List the RIR folders once (no file is opened). A missing scene folder means no RIRs."""
    n = ids.size
    index = {int(k): i for i, k in enumerate(ids)}
    present = np.zeros((NUM_HEADINGS, n, n), bool)
    empty = np.zeros((NUM_HEADINGS, n, n), bool)
    h = hashlib.sha256(ids.tobytes())
    for hd in range(NUM_HEADINGS):
        sub = folder / str(azimuth_of_heading(hd))
        if not sub.is_dir():
            continue
        entries = []
        with os.scandir(sub) as it:
            for e in it:
                if not e.name.endswith(".wav"):
                    continue
                r, _, s = e.name[:-4].partition("_")
                if not (r.isdigit() and s.isdigit()) or int(r) not in index or int(s) not in index:
                    continue
                st = e.stat()
                entries.append((e.name, st.st_size, st.st_mtime_ns))
                i, j = index[int(r)], index[int(s)]
                present[hd, i, j] = True
                empty[hd, i, j] = st.st_size == 0
        for name, size, mtime in sorted(entries):
            h.update(f"{hd}/{name}:{size}:{mtime};".encode())
    return RirIndex(present, empty, h.hexdigest())


def read_rir(path: Path, sample_rate: int, num_samples: int) -> np.ndarray:
    """f32[2, num_samples] one binaural RIR WAV, truncated or zero padded (only the first second of a
    RIR reaches the first second of the convolution SoundSpaces keeps).

    Raises SoundSpacesError naming the file: unreadable, wrong sample rate, not stereo, non-finite.
    An empty file returns None (SoundSpaces serves silence for it; the caller masks the pair).
    """
    if os.path.getsize(path) == 0:
        return None
    try:
        rate, data = scipy.io.wavfile.read(path)
    except (ValueError, EOFError, OSError, _struct.error) as e:
        raise UnreadableRirError(f"{path}: unreadable WAV ({type(e).__name__}: {e})") from e
    if rate != sample_rate:
        raise SoundSpacesError(f"{path}: sample rate {rate} Hz, expected {sample_rate} Hz for this dataset")
    data = np.asarray(data)
    if data.ndim != 2 or data.shape[1] != 2:
        raise SoundSpacesError(f"{path}: expected a stereo (binaural) RIR, got samples of shape {data.shape}")
    if data.shape[0] == 0:
        return None
    x = sound_lib._wav_to_float(data).T  # float WAVs unchanged, PCM scaled to [-1, 1)
    if not np.all(np.isfinite(x)):
        raise SoundSpacesError(f"{path}: RIR contains NaN or inf samples")
    out = np.zeros((2, num_samples), np.float32)
    k = min(num_samples, x.shape[1])
    out[:, :k] = x[:, :k]
    return out


# ------------------------------------------------------------------------------------ episodes
@dataclasses.dataclass
class Episodes:
    split_dir: str
    by_scene: dict  # scene -> list of (episode dict, file it came from)
    files: list


def _read_json_gz(path: Path):
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError as e:
        raise SoundSpacesError(f"{path}: episode file is missing") from e
    except (OSError, EOFError, zlib.error, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SoundSpacesError(f"{path}: episode file is truncated or corrupt ({type(e).__name__}: {e})") from e


def _scene_of(scene_id: str, dataset: str, path: Path) -> str:
    parts = [p for p in str(scene_id).split("/") if p]
    if dataset in parts and parts.index(dataset) + 1 < len(parts):
        return parts[parts.index(dataset) + 1]
    raise SoundSpacesError(f"{path}: episode scene_id {scene_id!r} does not name a {dataset} scene")


def read_episodes(data_dir, dataset: str, split: str, sound_split: str, episodes_split: str | None = None) -> Episodes:
    """Every episode of ``datasets/audionav/<dataset>/v1/<split dir>/``, grouped by scene.

    The split folder is ``episodes_split`` or the first of ``SPLIT_DIRS[sound_split][split]`` that
    exists. The main ``<dir>.json.gz`` may hold episodes itself and names its per-scene files
    (``content_scenes_path``, default ``{data_path}/content/{scene}.json.gz``) as AudioNavDataset does.
    """
    root = Path(data_dir) / "datasets" / "audionav" / dataset / VERSION
    candidates = [episodes_split] if episodes_split else SPLIT_DIRS[sound_split][split]
    folder = next((root / c for c in candidates if (root / c).is_dir()), None)
    if folder is None:
        found = sorted(p.name for p in root.iterdir()) if root.is_dir() else []
        raise SoundSpacesError(f"{root}: no episode folder for {sound_split}/{split} (tried {candidates}; found "
                               f"{found if root.is_dir() else 'no such directory'})")
    main = folder / f"{folder.name}.json.gz"
    data = _read_json_gz(main)
    pattern = data.get("content_scenes_path", "{data_path}/content/{scene}.json.gz")
    content_dir, ext = pattern.split("{scene}")
    content_dir = Path(content_dir.format(data_path=str(folder)))
    files = [main] + (sorted(content_dir.glob(f"*{ext}")) if content_dir.is_dir() else [])
    by_scene: dict = {}
    for path in files:
        d = data if path == main else _read_json_gz(path)
        for ep in d.get("episodes", []):
            by_scene.setdefault(_scene_of(ep.get("scene_id", ""), dataset, path), []).append((ep, path))
    if not by_scene:
        raise SoundSpacesError(f"{folder}: holds no episodes")
    return Episodes(folder.name, by_scene, files)


def check_episodes(episodes: list, graph: SceneGraph, scene: str) -> None:
    """Every start and goal position must be a graph node, every rotation a multiple of 90 degrees.

    SoundSpaces raises ``ValueError("Position misalignment.")`` in ``_position_to_index``; here the
    error names the episode file, the episode and the position.
    """
    keys = {position_key(p) for p in graph.points}
    for ep, path in episodes:
        eid = ep.get("episode_id")
        try:
            positions = [("start_position", ep["start_position"])] + [
                (f"goals[{i}].position", g["position"]) for i, g in enumerate(ep["goals"][:1])]
            rotation_of_quaternion(ep["start_rotation"])
        except (KeyError, TypeError, ValueError) as e:
            raise SoundSpacesError(f"{path}: episode {eid} of {scene!r} is malformed ({type(e).__name__}: {e})") from e
        for what, p in positions:
            if position_key(p) not in keys:
                raise SoundSpacesError(f"{path}: position misalignment: episode {eid} {what} {list(p)} matches no "
                                       f"node of scene {scene!r} ({graph.graph_file})")


def episode_rows(episodes: list, graph: SceneGraph, remap: np.ndarray, sound_names: Sequence[str],
                 sound_split: str) -> tuple[list[dict], dict]:
    """The scene's episodes (checked by ``check_episodes``) as ``EpisodeTable`` rows, in file order,
    and the counts of those left out: {"unreachable": start or goal outside the graph's largest
    component (dropped nodes), "sound not served": a sound the table does not hold}.

    ``remap`` i64[N]: the bank node index of each graph node (-1 when dropped). Rows hold
    ``start_node``, ``start_heading``, ``goal_node``, ``sound``, ``geodesic`` and ``episode_id``.
    """
    index = {position_key(p): i for i, p in enumerate(graph.points)}
    sound_index = {name: i for i, name in enumerate(sound_names)}
    rows, skipped = [], {"unreachable": 0, "sound not served": 0}
    for ep, _path in episodes:
        start = int(remap[index[position_key(ep["start_position"])]])
        goal = int(remap[index[position_key(ep["goals"][0]["position"])]])
        if start < 0 or goal < 0:
            skipped["unreachable"] += 1
            continue
        # The telephone split serves one sound whatever the files name (SoundSpaces' telephone
        # episodes all play it).
        sound = 0 if sound_split == "telephone" else sound_index.get(str((ep.get("info") or {}).get("sound")))
        if sound is None:
            skipped["sound not served"] += 1
            continue
        rows.append(dict(episode_id=str(ep.get("episode_id")), start_node=start, goal_node=goal, sound=sound,
                         start_heading=heading_of_rotation(rotation_of_quaternion(ep["start_rotation"])),
                         geodesic=float((ep.get("info") or {}).get("geodesic_distance", float("nan")))))
    return rows, skipped


def split_sound_names(episodes: Episodes, sound_split: str, path_hint) -> list[str]:
    """The sounds the split's episodes play (``info['sound']``), sorted; telephone: ['telephone']."""
    if sound_split == "telephone":
        return ["telephone"]
    names = set()
    for eps in episodes.by_scene.values():
        for ep, path in eps:
            try:
                names.add(str(ep["info"]["sound"]))
            except (KeyError, TypeError) as e:
                raise SoundSpacesError(f"{path}: episode {ep.get('episode_id')} has no info['sound']") from e
    if not names:
        raise SoundSpacesError(f"{path_hint}: the episodes name no sounds")
    return sorted(names)


def load_clips(data_dir, names: Sequence[str], sample_rate: int) -> np.ndarray:
    """f32[M, sample_rate] ``sounds/1s_all/<name>.wav`` resampled like ``librosa.load(sr=...)``."""
    folder = Path(data_dir) / "sounds" / "1s_all"
    if not folder.is_dir():
        raise SoundSpacesError(f"{folder}: sound directory is missing")
    clips = []
    for name in names:
        path = folder / f"{name}.wav"
        try:
            clips.append(sound_lib.load_wav_clip(str(path), sample_rate))
        except (FileNotFoundError, ValueError) as e:
            raise SoundSpacesError(f"{path}: {e}") from e
    return np.stack(clips)


# -------------------------------------------------------------------------------------- loading
@dataclasses.dataclass
class SceneAudioStats:
    missing_pairs: int  # (receiver, source) pairs masked
    total_pairs: int
    missing_files: int  # absent WAVs over the 4 azimuths
    empty_files: int
    unreadable_files: int  # only with on_bad_rir="mask"


@dataclasses.dataclass
class LoadReport:
    """What ``load_soundspaces`` loaded and what it cost."""

    dataset: str
    split: str
    sound_split: str
    episodes_split: str
    scenes: list
    nodes: list
    sounds: list
    episodes: int
    audio: dict  # scene -> SceneAudioStats
    dropped_nodes: dict  # scene -> nodes outside the largest connected component
    dropped_edges: dict  # scene -> edges MoveForward can never walk
    node_ids: dict  # scene -> i32[N] SoundSpaces node id of each bank node (Scene.node_ids)
    table_cache_hits: int
    table_cache_misses: int
    load_seconds: float
    table_seconds: float
    bank_bytes: int
    audio_bytes: int
    scene_objects: list = dataclasses.field(default_factory=list, repr=False)  # the Scenes, in slot order
    episode_table: Any = dataclasses.field(default=None, repr=False)  # EpisodeTable of the playable episodes
    episode_ids: list = dataclasses.field(default_factory=list, repr=False)  # their episode_id, in table order
    episodes_skipped: dict = dataclasses.field(default_factory=dict)  # reason -> episodes left out
    # EpisodeTable.geodesic_agreement: the grid graph's start->goal distances against the files'
    # navmesh geodesics (what tells a researcher whether SPLT here measures paths as SoundSpaces does).
    geodesic_agreement: dict = dataclasses.field(default_factory=dict)

    @property
    def missing_rir_pairs(self) -> dict:
        return {k: v.missing_pairs for k, v in self.audio.items()}

    def summary(self) -> str:
        lines = [f"SoundSpaces {self.dataset}/{self.split} ({self.episodes_split}): {len(self.scenes)} scenes, "
                 f"{self.episodes} episodes, sounds {self.sounds if len(self.sounds) <= 4 else f'{len(self.sounds)} sounds'}"]
        left_out = {k: v for k, v in self.episodes_skipped.items() if v}
        if left_out:
            lines.append(f"  episodes left out: {left_out} ({len(self.episode_ids)} playable)")
        g = self.geodesic_agreement
        if g.get("with_geodesic"):
            lines.append(f"  grid-graph distance / dataset geodesic over {g['with_geodesic']} episodes: median "
                         f"{g['ratio_median']:.3f} (5-95 %: {g['ratio_p5']:.3f}-{g['ratio_p95']:.3f}); "
                         f"{100 * g['within_one_step']:.0f} % within one grid step")
        for s, n in zip(self.scenes, self.nodes):
            a = self.audio[s]
            lines.append(f"  {s}: {n} nodes; RIR pairs missing {a.missing_pairs}/{a.total_pairs} "
                         f"({100 * a.missing_pairs / max(a.total_pairs, 1):.1f}%, masked: served as zeros with "
                         f"rir_mask False); files absent {a.missing_files}, empty {a.empty_files}, unreadable "
                         f"{a.unreadable_files}; nodes dropped {self.dropped_nodes[s]}, edges dropped {self.dropped_edges[s]}")
        lines.append(f"  loaded in {self.load_seconds:.1f} s (tables {self.table_seconds:.1f} s, cache hits "
                     f"{self.table_cache_hits}, built {self.table_cache_misses}); bank {self.bank_bytes / 1e6:.1f} MB, "
                     f"audio {self.audio_bytes / 1e6:.1f} MB")
        return "\n".join(lines)


def _table_key(dataset, scene, ids, rirs: RirIndex, clip: np.ndarray, dtype: str) -> str:
    h = hashlib.sha256()
    h.update(f"{TABLE_VERSION}|{dataset}|{scene}|{dtype}|{clip.shape}|".encode())
    h.update(ids.astype(np.int64).tobytes())
    h.update(rirs.digest.encode())
    h.update(np.ascontiguousarray(clip, np.float32).tobytes())
    return h.hexdigest()


def load_scene(data_dir, dataset: str, scene: str, clips: np.ndarray, sound_names: Sequence[str], *,
               image_size: int = 128, dtype: str = "uint8", cache_dir=None, use_cache: bool = True,
               on_bad_rir: str = "raise", episodes: list | None = None, sound_split: str = "telephone",
               progress: bool = False):
    """One scene: (Scene, SceneTable, SceneAudioStats, dropped_nodes, dropped_edges, cache_hits, misses,
    episode rows, episodes skipped) (the last two from ``episode_rows``; empty without ``episodes``).

    ``clips`` f32[M,T]: the M sounds ``sound_names`` at the dataset's rate. ``Scene.node_ids`` holds
    the SoundSpaces node ids (the names of the RIR files). ``binaural_gain`` is each ear's RIR L2 norm
    (zero where masked), a level for placeholder uses; the spectrogram comes from the table.
    """
    info = DATASETS[dataset]
    graph = read_metadata(data_dir, dataset, scene)
    if episodes:
        check_episodes(episodes, graph, scene)
    keep, remap, edges, xy = _bank_nodes(graph, info.grid_size)
    ids = graph.ids[keep]
    ep_rows, ep_skipped = episode_rows(episodes, graph, remap, sound_names, sound_split) if episodes else ([], {})
    depth, rgb = read_observations(data_dir, dataset, scene, ids, image_size)
    folder = rir_folder(data_dir, dataset, scene)
    rirs = index_rirs(folder, ids)
    # Tables are cached per (scene, sound), so a load with other sounds reuses the ones it shares.
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    paths, keys = _table_paths(root, dataset, scene, ids, rirs, clips, sound_names, dtype)
    cached = _read_cached_tables(paths, keys) if use_cache else {}
    todo = [j for j in range(len(sound_names)) if j not in cached]
    if todo:
        built = _build_tables(folder, ids, rirs.pair_mask, clips[todo], info.sample_rate, dtype, on_bad_rir,
                              progress, desc=f"{dataset}/{scene} spectrograms")
        for j, entry in zip(todo, built):
            cached[j] = store_table(paths[j], keys[j], entry) if use_cache else entry
    table, mask, gains, bad = _merge_tables(cached, paths)
    try:
        sc = Scene.from_graph(xy, edges, info.grid_size, name=f"{dataset}/{scene}", depth=depth, rgb=rgb,
                              binaural_gain=gains, rir_mask=mask, sample_rate=info.sample_rate,
                              image_size=image_size)
    except SceneError as err:
        raise SoundSpacesError(f"{graph.graph_file}: {err}") from err
    sc = dataclasses.replace(sc, node_ids=ids.astype(np.int32))
    sc.validate()
    n = ids.size
    stats = SceneAudioStats(missing_pairs=int((~mask).sum()), total_pairs=n * n,
                            missing_files=int((~rirs.present).sum()), empty_files=int(rirs.empty.sum() + bad[0]),
                            unreadable_files=int(bad[1]))
    return (sc, table, stats, graph.ids.size - keep.size, graph.dropped_edges, len(sound_names) - len(todo),
            len(todo), ep_rows, ep_skipped)


def _bank_nodes(graph: SceneGraph, grid_size: float):
    """The graph's nodes the bank keeps, as ``(keep, remap, edges, xy)``.

    keep i64[N]: indices into ``graph.ids`` of the largest connected component (docs/soundspaces.md:
    MP3D houses can have several floors; SoundSpaces' own metadata script already drops components
    under 10 nodes); remap i64[G]: the bank index of each of the G graph nodes, -1 when dropped
    (``episode_rows`` maps episode positions through it); edges i64[E,2]: the kept edges in bank
    indices; xy f64[N,2]: the nodes' plane positions. (``Scene.from_graph`` would drop the other
    components too; the loader drops them first because episodes and RIR file names need ``remap``.)
    """
    keep = _largest_component(graph.ids.size, graph.edges)
    remap = -np.ones(graph.ids.size, np.int64)
    remap[keep] = np.arange(keep.size)
    e = graph.edges[(remap[graph.edges[:, 0]] >= 0) & (remap[graph.edges[:, 1]] >= 0)]
    xy = plane_from_habitat(graph.points[keep])
    # Real points sit on the grid up to a constant sub-grid offset; remove it (exported scenes have none).
    offset = xy[0] - grid_size * np.round(xy[0] / grid_size)
    return keep, remap, remap[e], xy - offset


def _table_paths(root: Path, dataset: str, scene: str, ids: np.ndarray, rirs: RirIndex, clips: np.ndarray,
                 sound_names: Sequence[str], dtype: str) -> tuple[list[Path], list[str]]:
    """Each sound's cache file and key (``_table_key``: the RIR files' names, sizes and mtimes, the clip
    f32[T] and the storage type, so a changed download is never served stale), one table per
    (scene, sound) under ``root/soundspaces-spectrograms-v<TABLE_VERSION>/<dataset>/<scene>/``."""
    paths, keys = [], []
    for j, name in enumerate(sound_names):
        key = _table_key(dataset, scene, ids, rirs, clips[j], dtype)
        paths.append(root / CACHE_SUBDIR / dataset / scene / f"{name}-{dtype}-{key[:16]}.npz")
        keys.append(key)
    return paths, keys


def _read_cached_tables(paths: list[Path], keys: list[str]) -> dict[int, dict]:
    """{sound index: cache entry} for the tables found under their key; a file that is stale or
    damaged (``TableCacheError``) warns and is left out, so it is built again."""
    cached = {}
    for j, (path, key) in enumerate(zip(paths, keys)):
        if path.exists():
            try:
                cached[j] = read_table(path, key)
            except TableCacheError as err:
                warnings.warn(f"{err}; rebuilding it", stacklevel=3)  # points at load_scene's caller
    return cached


def _build_tables(folder: Path, ids: np.ndarray, mask: np.ndarray, clips: np.ndarray, sample_rate: int,
                  dtype: str, on_bad_rir: str, progress: bool, desc: str) -> list[dict]:
    """Build the tables of the K clips f32[K,T] from the scene's RIR WAVs: one cache entry per clip,
    ``values`` [N,4,N,65,F,2] of ``dtype``, ``scale`` f32[], and the parts every sound shares:
    ``rir_mask`` bool[N,N], ``gains`` f32[N,4,N,2] (each ear's RIR L2 norm) and ``bad_files``
    i64[2] (files read as empty, files unreadable and masked).

    ``mask`` bool[N,N] starts as the index's ``pair_mask`` and is narrowed in place while reading.
    """
    n, T = ids.size, clips.shape[1]
    gains = np.zeros((n, NUM_HEADINGS, n, 2), np.float32)
    bad = np.zeros(2, np.int64)  # files read as empty (header only), files unreadable

    def rows(r):
        out = np.zeros((NUM_HEADINGS, n, 2, T), np.float32)
        for h in range(NUM_HEADINGS):
            for s in np.flatnonzero(mask[r]):
                x = _read_pair_rir(rir_path(folder, h, int(ids[r]), int(ids[s])), sample_rate, T, on_bad_rir, bad)
                if x is None:
                    mask[r, s] = False  # one bad heading masks the pair: rir_mask is per pair
                    continue
                out[h, s] = x
                gains[r, h, s] = np.sqrt((x.astype(np.float64) ** 2).sum(axis=1))
        out[:, ~mask[r]] = 0.0
        gains[r, :, ~mask[r]] = 0.0
        return out

    values, scales = build_scene_table(rows, n, clips, sample_rate, dtype=dtype, progress=progress, desc=desc)
    built = [dict(values=values[i], scale=np.asarray(scales[i]), rir_mask=mask.copy(), gains=gains,
                  bad_files=bad.copy()) for i in range(len(clips))]
    return built


def _read_pair_rir(path: Path, sample_rate: int, num_samples: int, on_bad_rir: str, bad: np.ndarray):
    """f32[2,T] one heading's RIR, or None for a file that masks its pair: one read as empty (SoundSpaces
    serves silence for it) counts in ``bad[0]``; with ``on_bad_rir="mask"`` an unreadable one counts
    in ``bad[1]`` (otherwise ``UnreadableRirError`` propagates)."""
    try:
        x = read_rir(path, sample_rate, num_samples)
        if x is None:
            bad[0] += 1
        return x
    except UnreadableRirError:
        if on_bad_rir != "mask":
            raise
        bad[1] += 1
        return None


def _merge_tables(cached: dict[int, dict], paths: list[Path]):
    """The M sounds' cache entries as ``(SceneTable, rir_mask bool[N,N], gains f32[N,4,N,2], bad_files
    i64[2])``. The mask, gains and counts come from sound 0: they depend on the RIR files only, and
    every entry carries them so that a cache hit needs no WAV read. Every key covers the same RIR
    files, so entries whose masks disagree mean an inconsistent cache, which is refused."""
    first = cached[0]
    mask = first["rir_mask"].astype(bool)
    for j in range(1, len(paths)):
        if not np.array_equal(cached[j]["rir_mask"], mask):
            raise SoundSpacesError(f"{paths[j]}: cached mask disagrees with {paths[0]}; delete the cache folder "
                                   f"{paths[0].parent}")
    table = SceneTable.of_sounds([cached[j] for j in range(len(paths))])
    return table, mask, first["gains"].astype(np.float32), first["bad_files"].astype(np.int64)


def load_soundspaces(data_dir, env: str, split: str, *, sound_split: str = "telephone", image_size: int = 128,
                     num_scenes: int | None = None, cache_dir=None, progress: bool = False, dtype: str = "uint8",
                     scenes: Sequence[str] | None = None, episodes_split: str | None = None,
                     max_nodes: int | None = None, num_slots: int | None = None, on_bad_rir: str = "raise",
                     use_cache: bool = True, verbose: bool = True, sounds: Sequence[str] | None = None):
    """Load a SoundSpaces split: ``(SceneBank, SpectrogramTable, LoadReport)``.

    Args:
      data_dir: the folder holding ``metadata/``, ``binaural_rirs/``, ``scene_observations/``,
        ``sounds/`` and ``datasets/`` (SoundSpaces' ``data/``).
      env: "replica" or "mp3d" (the dataset).
      split: "train", "val" or "test"; its scenes are those its episode files name, sorted.
      sound_split: "telephone", "heard" or "unheard": which episode folder, and which sounds the
        table serves (telephone: ``telephone`` only; otherwise every ``info['sound']`` in the
        split's episodes).
      image_size: side of the depth/RGB views (the cached views are 128; integer reductions only).
      num_scenes / scenes: keep the first n scenes / these scenes of the split.
      cache_dir: where spectrogram tables are cached (default ``$FSAAVN_CACHE`` or
        ``~/.cache/fsaavn_jax``); ``use_cache=False`` builds them without reading or writing it.
      dtype: table storage, "uint8" (default), "float16" or "float32".
      max_nodes, num_slots: padding, as ``SceneBank.stack``.
      on_bad_rir: "raise" (default) or "mask": what an unreadable RIR WAV does.
      verbose: print the per-scene summary (missing RIR pairs) to stderr.
      sounds: serve these sounds instead of the split's (each table costs N*4*N*65*F*2 values per
        scene: pick a few of a heard/unheard split when all of them do not fit; docs/soundspaces.md).

    Raises:
      SoundSpacesError naming the file: see the module docstring.
    """
    t0 = time.perf_counter()
    data_dir = _check_load_arguments(data_dir, env, split, sound_split, dtype, on_bad_rir)
    info = DATASETS[env]
    episodes = read_episodes(data_dir, env, split, sound_split, episodes_split)
    names = _scene_names(data_dir, episodes, scenes, num_scenes)
    sound_names = split_sound_names(episodes, sound_split, episodes.files[0]) if sounds is None else list(sounds)
    if not sound_names:
        raise ValueError("sounds must name at least one sound")
    clips = load_clips(data_dir, sound_names, info.sample_rate)
    loaded, t_tables = [], 0.0
    for scene in names:
        t1 = time.perf_counter()
        loaded.append(load_scene(data_dir, env, scene, clips, sound_names, image_size=image_size, dtype=dtype,
                                 cache_dir=cache_dir, use_cache=use_cache, on_bad_rir=on_bad_rir,
                                 episodes=episodes.by_scene[scene], sound_split=sound_split, progress=progress))
        t_tables += time.perf_counter() - t1
    out_scenes = [x[0] for x in loaded]
    bank = SceneBank.stack(out_scenes, max_nodes=max_nodes, num_slots=num_slots)
    source = SpectrogramTable.stack([x[1] for x in loaded], [s.rir_mask for s in out_scenes], sound_names,
                                    info.sample_rate, max_nodes=bank.max_nodes, num_slots=bank.num_slots)
    source.check_matches(bank)
    report = _load_report(env, split, sound_split, episodes, names, sound_names, loaded, bank, source, t0, t_tables)
    if verbose:
        print(report.summary(), file=sys.stderr)
    return bank, source, report


def _check_load_arguments(data_dir, env: str, split: str, sound_split: str, dtype: str, on_bad_rir: str) -> Path:
    """``load_soundspaces``' argument checks, before any file is read: ``ValueError`` for a bad value,
    ``SoundSpacesError`` for a missing data folder; returns ``data_dir`` as a Path."""
    if env not in DATASETS:
        raise ValueError(f"env must be one of {sorted(DATASETS)}, got {env!r}")
    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be train, val or test, got {split!r}")
    if sound_split not in SPLIT_DIRS:
        raise ValueError(f"sound_split must be one of {sorted(SPLIT_DIRS)}, got {sound_split!r}")
    check_dtype(dtype)
    if on_bad_rir not in ("raise", "mask"):
        raise ValueError(f"on_bad_rir must be 'raise' or 'mask', got {on_bad_rir!r}")
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise SoundSpacesError(f"{data_dir}: SoundSpaces data directory is missing")
    return data_dir


def _scene_names(data_dir: Path, episodes: Episodes, scenes: Sequence[str] | None,
                 num_scenes: int | None) -> list[str]:
    """The scenes to load, in bank slot order: the split's (those its episode files name, sorted) or
    ``scenes`` (each must have episodes in the split), then the first ``num_scenes`` of them."""
    names = sorted(episodes.by_scene)
    if scenes is not None:
        unknown = [s for s in scenes if s not in episodes.by_scene]
        if unknown:
            raise SoundSpacesError(f"{data_dir}: scenes {unknown} have no episodes in {episodes.split_dir}")
        names = list(scenes)
    if num_scenes is not None:
        names = names[: int(num_scenes)]
    return names


def _episode_table(loaded: list[tuple], bank: SceneBank, episodes_file: Path):
    """``(rows, skipped, EpisodeTable)`` of the playable episodes of every loaded scene (``load_scene``
    results, in slot order): the rows in file order with ``scene`` set to the bank slot, the skip
    counts summed over scenes. None playable raises ``SoundSpacesError`` naming ``episodes_file``."""
    ep_rows, ep_skipped = [], {}
    for slot, (*_, rows, skipped) in enumerate(loaded):
        ep_rows += [dict(r, scene=slot) for r in rows]  # the scene's bank slot
        for k, v in skipped.items():
            ep_skipped[k] = ep_skipped.get(k, 0) + v
    if not ep_rows:
        raise SoundSpacesError(f"{episodes_file}: none of the {sum(ep_skipped.values())} episodes of the loaded "
                               f"scenes can be played ({ep_skipped})")
    table_of_episodes = EpisodeTable.from_rows(ep_rows)
    table_of_episodes.check_matches(bank)
    return ep_rows, ep_skipped, table_of_episodes


def _load_report(env: str, split: str, sound_split: str, episodes: Episodes, names: list[str],
                 sound_names: Sequence[str], loaded: list[tuple], bank: SceneBank, source: SpectrogramTable,
                 t0: float, t_tables: float) -> LoadReport:
    """The ``LoadReport`` of the scenes ``names`` from their ``load_scene`` results (in slot order),
    with the ``EpisodeTable`` of their playable episodes (``_episode_table``, which raises when there
    are none); ``load_seconds`` counts from ``t0``, ``table_seconds`` is the scenes' own time."""
    ep_rows, ep_skipped, table_of_episodes = _episode_table(loaded, bank, episodes.files[0])
    out_scenes = [x[0] for x in loaded]
    return LoadReport(
        dataset=env, split=split, sound_split=sound_split, episodes_split=episodes.split_dir, scenes=names,
        nodes=[s.num_nodes for s in out_scenes], sounds=list(sound_names),
        episodes=sum(len(episodes.by_scene[s]) for s in names),
        audio={s: x[2] for s, x in zip(names, loaded)}, dropped_nodes={s: x[3] for s, x in zip(names, loaded)},
        dropped_edges={s: x[4] for s, x in zip(names, loaded)},
        node_ids={s: sc.node_ids.copy() for s, sc in zip(names, out_scenes)},
        table_cache_hits=sum(x[5] for x in loaded), table_cache_misses=sum(x[6] for x in loaded),
        load_seconds=time.perf_counter() - t0, table_seconds=t_tables,
        bank_bytes=sum(x.nbytes for x in jax.tree_util.tree_leaves(bank)), audio_bytes=source.nbytes,
        scene_objects=out_scenes, episode_table=table_of_episodes, episode_ids=[r["episode_id"] for r in ep_rows],
        episodes_skipped=ep_skipped, geodesic_agreement=table_of_episodes.geodesic_agreement(bank))


# ------------------------------------------------------------------------------------ exporting
def _procedural_rir_fn(ps, num_samples: int) -> Callable[[int, int, int], np.ndarray]:
    """rir(r, h, s) -> f32[T, 2]: the single binaural RIR of a procedural scene's sparse acoustics.

    ``render_binaural_np`` renders ``h_direct * x + h_low * LP(x)``; LP is linear and time
    invariant, so that equals ``(h_direct + LP(h_low)) * x``: one RIR per ear.
    """
    ac = acoustics.scene_acoustics(ps.plan, ps.scene, num_samples=max(num_samples, ps.scene.sample_rate))
    b, a = head.head_shadow_lowpass(ps.scene.sample_rate)

    def rir(r, h, s):
        hd, hl = acoustics.impulse_responses_np(**ac.pair(r, s), heading=h, sample_rate=ac.sample_rate,
                                                num_samples=num_samples)
        return (hd + scipy.signal.lfilter(b, a, hl, axis=-1)).T.astype(np.float32)

    return rir


def export_soundspaces(scene_or_procedural, out_dir, dataset: str, *, sounds: Sequence[str] = ("telephone",),
                       split: str = "train", sound_split: str = "telephone", episodes_split: str | None = None,
                       episodes_per_scene: int = 10, rir: Callable[[int, int, int], np.ndarray] | None = None,
                       rir_seconds: float = 1.0, scene_name: str | None = None, seed: int = 0,
                       progress: bool = False) -> dict:
    """Write one scene into the SoundSpaces v1 layout under ``out_dir`` (call again for more scenes).

    Args:
      scene_or_procedural: a ``Scene``, or a ``sets.ProceduralScene`` (scene + floor plan), whose RIRs
        then come from its sparse acoustics (``audio.acoustics``).
      dataset: "replica" or "mp3d"; the scene's grid and sample rate must be the dataset's.
      sounds: clip names of the built-in library written to ``sounds/1s_all`` (44.1 kHz float32) and
        drawn by the episodes.
      split, sound_split, episodes_split: the episode folder (default ``SPLIT_DIRS[...][0]``).
      rir: ``rir(r, h, s) -> f[T, 2]`` for a plain Scene (r, s node indices, h project heading); with
        neither ``rir`` nor a floor plan no RIR is written and every pair will load masked.
      rir_seconds: RIR length written (1 s keeps every sample SoundSpaces' first-second convolution
        uses; shorter files drop the late tail).

    Pairs with ``scene.rir_mask`` False are not written. Node i of the scene is SoundSpaces node i.
    Returns a dict of what was written (scene, nodes, rir_files, bytes, seconds).
    """
    t0 = time.perf_counter()
    if dataset not in DATASETS:
        raise ValueError(f"dataset must be one of {sorted(DATASETS)}, got {dataset!r}")
    info = DATASETS[dataset]
    procedural = hasattr(scene_or_procedural, "plan") and hasattr(scene_or_procedural, "scene")
    scene: Scene = scene_or_procedural.scene if procedural else scene_or_procedural
    if abs(scene.grid_size - info.grid_size) > 1e-9 or scene.sample_rate != info.sample_rate:
        raise ValueError(f"scene {scene.name!r} has grid {scene.grid_size} m and {scene.sample_rate} Hz; {dataset} "
                         f"needs {info.grid_size} m and {info.sample_rate} Hz")
    name = scene_name or scene.name.split("/")[-1]
    out = Path(out_dir)
    n = scene.num_nodes
    points = habitat_from_plane(scene.positions.astype(np.float64))  # habitat Y = 0 on the floor grid

    _export_metadata(scene, points, out / "metadata" / dataset / name, info.mesh_height)
    _export_observations(scene, out / "scene_observations" / dataset / f"{name}.pkl")
    T = int(round(rir_seconds * info.sample_rate))
    if rir is None and procedural:
        rir = _procedural_rir_fn(scene_or_procedural, T)
    written, nbytes = _export_rirs(scene, rir, rir_folder(out, dataset, name), info.sample_rate, progress)
    snd = out / "sounds" / "1s_all"
    snd.mkdir(parents=True, exist_ok=True)
    for s in sounds:
        scipy.io.wavfile.write(snd / f"{s}.wav", sound_lib.SAMPLE_RATE, sound_lib.synthesize(s))
    split_dir = episodes_split or SPLIT_DIRS[sound_split][split][0]
    _export_episodes(scene, points, out / "datasets" / "audionav" / dataset / VERSION / split_dir,
                     info.scene_id.format(scene=name), name, sounds, episodes_per_scene, seed)
    return dict(scene=name, nodes=n, rir_files=written, rir_bytes=nbytes, seconds=time.perf_counter() - t0,
                split_dir=split_dir)


def _export_metadata(scene: Scene, points: np.ndarray, meta: Path, mesh_height: float) -> None:
    """``metadata/<dataset>/<scene>/``: points.txt rows (i, x, y, z) in the mesh frame (the inverse
    of ``read_metadata``'s mapping) and graph.pkl, a pickled networkx Graph as SoundSpaces reads it."""
    import networkx as nx

    n = scene.num_nodes
    meta.mkdir(parents=True, exist_ok=True)
    rows = np.column_stack([np.arange(n), points[:, 0], -points[:, 2], points[:, 1] + mesh_height])
    np.savetxt(meta / "points.txt", rows, delimiter="\t", fmt=["%d", "%.7f", "%.7f", "%.7f"])
    graph = nx.Graph()
    for i in range(n):
        graph.add_node(i, point=tuple(float(v) for v in points[i]))
    for h in (0, 1):  # east and north neighbours list every undirected edge once
        src = np.flatnonzero(scene.neighbors[:, h] >= 0)
        graph.add_edges_from((int(a), int(scene.neighbors[a, h])) for a in src)
    write_pickle(meta / "graph.pkl", graph)


def _export_observations(scene: Scene, path: Path) -> None:
    """scene_observations: {(node, rotation): {'rgb', 'depth'}}, as SoundSpaces' cache_observations.py stores them."""
    frames = {(i, rotation_of_heading(h)): {"rgb": scene.rgb[i, h], "depth": scene.depth[i, h]}
              for i in range(scene.num_nodes) for h in range(NUM_HEADINGS)}
    write_pickle(path, frames)


def _export_rirs(scene: Scene, rir, folder: Path, sample_rate: int, progress: bool) -> tuple[int, int]:
    """binaural_rirs/<dataset>/<scene>/<azimuth>/<r>_<s>.wav for every pair with ``rir_mask``
    (float32 IEEE WAVs, as SoundSpaces'); returns (files written, bytes). No ``rir``: none, with a note."""
    if rir is None:
        print(f"export_soundspaces: scene {scene.name!r} has no RIRs (no floor plan, no rir=); every pair will "
              f"load masked", file=sys.stderr)
        return 0, 0
    written = nbytes = 0
    for h in range(NUM_HEADINGS):
        (folder / str(azimuth_of_heading(h))).mkdir(parents=True, exist_ok=True)
    it = range(scene.num_nodes)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"export {folder.name} RIRs", unit="receiver")
    for r in it:
        for s in np.flatnonzero(scene.rir_mask[r]):
            for h in range(NUM_HEADINGS):
                x = np.asarray(rir(r, h, int(s)), np.float32)
                if x.ndim != 2 or x.shape[1] != 2:
                    raise ValueError(f"rir({r}, {h}, {s}) must be f32[T, 2], got shape {x.shape}")
                p = rir_path(folder, h, r, int(s))
                scipy.io.wavfile.write(p, sample_rate, x)
                written += 1
                nbytes += p.stat().st_size
    return written, nbytes


def _export_episodes(scene: Scene, points: np.ndarray, ep_dir: Path, scene_id: str, name: str,
                     sounds: Sequence[str], count: int, seed: int) -> None:
    """``count`` random episodes of the scene in SoundSpaces' NavigationEpisode fields (positions are
    graph points) under ``ep_dir/content/<scene>.json.gz``; the split's main file is created empty
    (it names the per-scene files) when missing."""
    n = scene.num_nodes
    (ep_dir / "content").mkdir(parents=True, exist_ok=True)
    main = ep_dir / f"{ep_dir.name}.json.gz"
    if not main.exists():
        _write_json_gz(main, {"episodes": [], "content_scenes_path": "{data_path}/content/{scene}.json.gz"})
    rng = np.random.default_rng(seed)
    eps = []
    for k in range(int(count)):
        start = int(rng.integers(n))
        goal = int((start + 1 + rng.integers(n - 1)) % n)
        hd = int(rng.integers(NUM_HEADINGS))
        eps.append({
            "episode_id": str(k),
            "scene_id": scene_id,
            "start_position": points[start].tolist(),
            "start_rotation": quaternion_of_rotation(rotation_of_heading(hd)),
            "info": {"geodesic_distance": float(scene.dist[start, goal] * scene.grid_size),
                     "num_action": int(scene.action_dist[start, hd, goal]) + 1,
                     "sound": str(sounds[int(rng.integers(len(sounds)))])},
            "goals": [{"position": points[goal].tolist(), "radius": 1e-05}],
            "shortest_paths": None,
            "start_room": None,
        })
    _write_json_gz(ep_dir / "content" / f"{name}.json.gz", {"episodes": eps})


def _write_json_gz(path: Path, obj) -> None:
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0) as f:
        f.write(json.dumps(obj).encode("utf-8"))
    path.write_bytes(buf.getvalue())


# ------------------------------------------------------------------------------------------ CLI
def subscene(ps, num_nodes: int, start: int = 0):
    """The first ``num_nodes`` nodes of a ProceduralScene reached breadth first from ``start``, as a
    ProceduralScene on the same floor plan (small exports for tests and measurements)."""
    sc = ps.scene
    seen, queue = [int(start)], deque([int(start)])
    while queue and len(seen) < num_nodes:
        u = queue.popleft()
        for v in sc.neighbors[u]:
            if v >= 0 and int(v) not in seen and len(seen) < num_nodes:
                seen.append(int(v))
                queue.append(int(v))
    sub = np.array(sorted(seen))
    idx = {int(v): i for i, v in enumerate(sub)}
    edges = [(idx[int(u)], idx[int(sc.neighbors[u, h])]) for u in sub for h in (0, 1) if int(sc.neighbors[u, h]) in idx]
    scene = Scene.from_graph(sc.positions[sub], np.array(edges), sc.grid_size, name=sc.name, depth=sc.depth[sub],
                             rgb=sc.rgb[sub], sample_rate=sc.sample_rate)
    return ProceduralScene(scene, ps.plan, ps.node_room[sub])


def main(argv=None) -> None:
    """``python -m fsaavn_jax.data.soundspaces export|load ...``: write procedural scenes in the
    SoundSpaces layout, or load a SoundSpaces folder and print its summary, time and peak memory."""
    import argparse
    import resource

    p = argparse.ArgumentParser(prog="python -m fsaavn_jax.data.soundspaces")
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="export procedural scenes into the SoundSpaces v1 layout")
    e.add_argument("--env", choices=sorted(DATASETS), default="replica")
    e.add_argument("--split", choices=("train", "val", "test"), default="train")
    e.add_argument("--indices", type=int, nargs="+", default=[0], help="positions within the split")
    e.add_argument("--nodes", type=int, default=None, help="keep this many nodes (breadth first) per scene")
    e.add_argument("--image-size", type=int, default=128)
    e.add_argument("--sounds", nargs="+", default=["telephone"])
    e.add_argument("--out", required=True)
    l = sub.add_parser("load", help="load a SoundSpaces folder (the training path) and report")
    l.add_argument("--data-dir", required=True)
    l.add_argument("--env", choices=sorted(DATASETS), default="replica")
    l.add_argument("--split", choices=("train", "val", "test"), default="train")
    l.add_argument("--sound-split", choices=sorted(SPLIT_DIRS), default="telephone")
    l.add_argument("--image-size", type=int, default=128)
    l.add_argument("--dtype", choices=DTYPES, default="uint8")
    l.add_argument("--cache-dir", default=None)
    l.add_argument("--num-scenes", type=int, default=None)
    l.add_argument("--check-pairs", type=int, default=0,
                   help="compare this many random (receiver, heading, source) of scene 0 against a float64 "
                        "scipy convolution of the WAV files")
    a = p.parse_args(argv)
    if a.cmd == "export":
        for ps in load_procedural(a.env, a.split, image_size=a.image_size, indices=a.indices):
            if a.nodes:
                ps = subscene(ps, a.nodes)
            info = export_soundspaces(ps, a.out, a.env, sounds=a.sounds, split=a.split, progress=True)
            print(f"exported {info['scene']}: {info['nodes']} nodes, {info['rir_files']} RIR files "
                  f"({info['rir_bytes'] / 1e9:.2f} GB) in {info['seconds']:.0f} s")
    else:
        t0 = time.perf_counter()
        bank, source, report = load_soundspaces(a.data_dir, a.env, a.split, sound_split=a.sound_split,
                                                image_size=a.image_size, dtype=a.dtype, cache_dir=a.cache_dir,
                                                num_scenes=a.num_scenes, progress=True)
        wall = time.perf_counter() - t0
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB
        print(f"wall {wall:.1f} s; peak RSS {peak / 1e9:.2f} GB; SceneBank {report.bank_bytes / 1e6:.1f} MB; "
              f"audio table {report.audio_bytes / 1e6:.1f} MB ({a.dtype}, {source.values.shape})")
        if a.check_pairs:
            _check_pairs(a.data_dir, a.env, report.scenes[0], report.node_ids[report.scenes[0]], bank, source,
                         report.sounds[0], a.check_pairs)


def _check_pairs(data_dir, env, scene, node_ids, bank, source, sound, k, seed=0) -> None:
    """Print the table's largest error over k random pairs of slot 0 against float64 references."""
    sr = DATASETS[env].sample_rate
    clip = load_clips(data_dir, [sound], sr)[0].astype(np.float64)
    folder = rir_folder(data_dir, env, scene)
    n = int(np.asarray(bank.num_nodes)[0])
    rng = np.random.default_rng(seed)
    mask = np.asarray(bank.rir_mask[0])
    ids = node_ids
    errs, top = [], 0.0
    while len(errs) < k:
        r, h, s_ = int(rng.integers(n)), int(rng.integers(NUM_HEADINGS)), int(rng.integers(n))
        if not mask[r, s_]:
            continue
        rir = read_rir(rir_path(folder, h, int(ids[r]), int(ids[s_])), sr, sr).astype(np.float64)
        y = np.stack([scipy.signal.fftconvolve(clip, rir[e])[:sr] for e in range(2)]).astype(np.float32)
        ref = np.asarray(binaural_spectrogram(y))
        errs.append(float(np.abs(np.asarray(source.spectrogram(0, r, h, s_, 0)) - ref).max()))
        top = max(top, float(ref.max()))
    scale = float(source.scale[0, 0])
    table_max = float(np.asarray(source.values[0, 0]).max()) * scale
    print(f"check {k} pairs: largest abs error {max(errs):.5f} (mean per-pair max {np.mean(errs):.5f}); scale "
          f"{scale:.5f}, largest value {top:.3f} in the sample, {table_max:.3f} in the table")


if __name__ == "__main__":
    main()
