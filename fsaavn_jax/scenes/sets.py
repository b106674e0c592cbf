"""The procedural scene sets (Replica-like and Matterport3D-like), their splits, and the disk cache.

``load_procedural(env, split)`` returns the split's scenes with their floor plans (``data.load``
stacks them into a ``SceneBank`` with their audio). The sets mirror the SoundSpaces datasets they
stand in for:

=========  ====  ==========  ===============  ===================  ===========
env        grid  nodes       scenes           train / val / test   audio rate
=========  ====  ==========  ===============  ===================  ===========
replica    0.5   ~40-160     18               9 / 4 / 5            44.1 kHz
mp3d       1.0   ~60-320     85               59 / 10 / 16         16 kHz
=========  ====  ==========  ===============  ===================  ===========

Scene ``i`` of a family is drawn from seed ``SEED_BASE[env] + i`` with a fixed kind (apartment,
office, ...), interleaved so that every split holds a mix of kinds in the family's proportions.

Cache: each (scene, image size) is one ``.npz`` under ``cache_dir/procedural-v{GENERATOR_VERSION}/``
holding the Scene's arrays, the FloorPlan's arrays (for the acoustics) and a SHA-256 of all of them.
Writes go to a temporary file in the same directory and are renamed into place (``os.replace`` is
atomic on POSIX and Windows), so a crash never leaves a half-written file under the final name. A
file that fails to open or whose checksum disagrees is reported (naming the file) and regenerated.
The cache directory defaults to ``$FSAAVN_CACHE`` or ``~/.cache/fsaavn_jax``.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from fsaavn_jax.checked_npz import read_checked_npz, write_checked_npz
from fsaavn_jax.scenes.procedural import (
    GENERATOR_VERSION,
    FloorPlan,
    generate_floor_plan,
    navigability_graph,
)
from fsaavn_jax.scenes.render import render_views, top_down_map
from fsaavn_jax.scenes.scene import Scene

ENVS = ("replica", "mp3d")
SPLITS = ("train", "val", "test")
SPLIT_SIZES = {"replica": (9, 4, 5), "mp3d": (59, 10, 16)}
SAMPLE_RATE = {"replica": 44100, "mp3d": 16000}
SEED_BASE = {"replica": 310_000, "mp3d": 320_000}
# How many scenes of each kind a family has. Replica's 18 scans are 9 apartments (apartment_0-2,
# frl_apartment_0-5), 5 offices, 3 rooms and 1 hotel room; Matterport3D's houses are mostly homes.
KIND_COUNTS = {
    "replica": {"apartment": 9, "office": 5, "room": 3, "hotel": 1},
    "mp3d": {"home": 55, "apartment": 16, "office": 8, "hotel": 6},
}
MAP_PIXELS_PER_METRE = {"replica": 32.0, "mp3d": 20.0}
CACHE_ENV_VAR = "FSAAVN_CACHE"


class CacheError(RuntimeError):
    """A cache file is unreadable, truncated or fails its checksum. The message names the file."""


def _interleave(counts: dict[str, int]) -> list[str]:
    """Kinds in a fixed order that spreads each kind evenly (so any contiguous split gets a mix)."""
    total = sum(counts.values())
    done = {k: 0 for k in counts}
    out = []
    for pos in range(total):
        # The kind furthest behind its proportional share; ties by the table's order.
        k = max(counts, key=lambda k: counts[k] * (pos + 1) / total - done[k])
        out.append(k)
        done[k] += 1
    return out


SCENE_KINDS = {env: _interleave(KIND_COUNTS[env]) for env in ENVS}


def _check_env(env: str):
    if env not in ENVS:
        raise ValueError(f"unknown env {env!r}; choose one of {ENVS}")


def split_indices(env: str, split: str) -> list[int]:
    """Family-wide indices of the scenes in ``split`` (``"all"`` for every scene)."""
    _check_env(env)
    sizes = SPLIT_SIZES[env]
    if split == "all":
        return list(range(sum(sizes)))
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {SPLITS} or 'all'")
    start = sum(sizes[: SPLITS.index(split)])
    return list(range(start, start + sizes[SPLITS.index(split)]))


def split_of(env: str, index: int) -> str:
    for split in SPLITS:
        if index in split_indices(env, split):
            return split
    raise ValueError(f"{env} has {sum(SPLIT_SIZES[env])} scenes; index {index} is out of range")


def scene_seed(env: str, index: int) -> int:
    return SEED_BASE[env] + int(index)


def scene_name(env: str, index: int) -> str:
    return f"{env}/{SCENE_KINDS[env][index]}_{index:02d}"


@dataclasses.dataclass(frozen=True, eq=False)
class ProceduralScene:
    """A generated scene with its floor plan.

    Attributes:
      scene: the Scene (graph, views, placeholder audio tables).
      plan: the FloorPlan it was rendered from (geometry and materials, for acoustics).
      node_room: i32[N] the room of each scene node (index into the plan's rooms).
    """

    scene: Scene
    plan: FloorPlan
    node_room: np.ndarray


def generate_scene(env: str, index: int, image_size: int = 128, timings: dict | None = None) -> ProceduralScene:
    """Generate scene ``index`` of family ``env`` (no cache): floor plan, graph, views, map.

    ``timings``, when given, receives the seconds spent in each phase: plan (floor plan and graph),
    render (depth and RGB), tables (graph tables, placeholder audio, map).
    """
    _check_env(env)
    n = sum(SPLIT_SIZES[env])
    if not 0 <= index < n:
        raise ValueError(f"{env} has {n} scenes; index {index} is out of range")
    name = scene_name(env, index)
    t0 = time.perf_counter()
    plan = generate_floor_plan(env, SCENE_KINDS[env][index], scene_seed(env, index), name=name)
    positions, edges, node_room = navigability_graph(plan)
    t1 = time.perf_counter()
    depth, rgb = render_views(plan, positions, image_size)
    t2 = time.perf_counter()
    tdm, extent = top_down_map(plan, MAP_PIXELS_PER_METRE[env])
    scene = Scene.from_graph(
        positions, edges, plan.grid_size, name=name, depth=depth, rgb=rgb,
        binaural_gain=None,  # the placeholder fills it; the acoustics issue replaces it from ``plan``
        sample_rate=SAMPLE_RATE[env], top_down_map=tdm, map_extent=extent, image_size=image_size,
    )
    if timings is not None:
        timings.update(plan=t1 - t0, render=t2 - t1, tables=time.perf_counter() - t2)
    # from_graph keeps the largest component, which navigability_graph has already taken.
    return ProceduralScene(scene, plan, node_room[scene.node_ids])


# ------------------------------------------------------------------------------------------- cache
def default_cache_dir() -> Path:
    return Path(os.environ.get(CACHE_ENV_VAR) or Path.home() / ".cache" / "fsaavn_jax")


def cache_path(cache_dir, env: str, index: int, image_size: int) -> Path:
    """Where scene ``index`` of ``env`` at ``image_size`` lives: keyed by generator version and seed."""
    kind = SCENE_KINDS[env][index]
    return (Path(cache_dir) / f"procedural-v{GENERATOR_VERSION}" / env /
            f"{kind}_{index:02d}-seed{scene_seed(env, index)}-{image_size}px.npz")


_SCENE_FIELDS = [f.name for f in dataclasses.fields(Scene)]


def _to_arrays(ps: ProceduralScene) -> dict[str, np.ndarray]:
    out = {f"scene.{k}": np.asarray(getattr(ps.scene, k)) for k in _SCENE_FIELDS}
    out.update({f"plan.{k}": v for k, v in ps.plan.to_arrays().items()})
    out["node_room"] = np.asarray(ps.node_room)
    out["meta.version"] = np.asarray(GENERATOR_VERSION)
    return out


def write_cached_scene(path, ps: ProceduralScene) -> Path:
    """Write ``ps`` to ``path`` atomically, with a checksum (``checked_npz``)."""
    return write_checked_npz(path, _to_arrays(ps))


def read_cached_scene(path) -> ProceduralScene:
    """Read a cache file written by ``write_cached_scene``.

    Raises:
      CacheError: the file is missing pieces, truncated, not an npz, from another generator version,
        or its checksum disagrees with its contents. The message names the file.
    """
    path = Path(path)
    arrays = read_checked_npz(path, CacheError)
    if int(arrays.get("meta.version", -1)) != GENERATOR_VERSION:
        raise CacheError(f"cache file {path} was written by generator version {arrays.get('meta.version')}, "
                         f"not {GENERATOR_VERSION}")
    try:
        kw = {k: arrays[f"scene.{k}"] for k in _SCENE_FIELDS}
        kw["name"] = str(kw["name"])
        kw["grid_size"] = float(kw["grid_size"])
        kw["sample_rate"] = int(kw["sample_rate"])
        scene = Scene(**kw)
        plan = FloorPlan.from_arrays({k[5:]: v for k, v in arrays.items() if k.startswith("plan.")})
        node_room = arrays["node_room"]
    except KeyError as e:
        raise CacheError(f"cache file {path} lacks the field {e}") from e
    scene.validate()
    return ProceduralScene(scene, plan, node_room)


def load_procedural(env: str, split: str, *, image_size: int = 128, indices: Sequence[int] | None = None,
                    num_scenes: int | None = None, cache_dir=None, use_cache: bool = True,
                    on_corrupt: str = "regenerate", progress: bool = False) -> list[ProceduralScene]:
    """The procedural scenes of ``split`` with their floor plans, from the cache or generated.

    Args:
      env: "replica" or "mp3d".
      split: "train", "val", "test" or "all".
      image_size: side of the depth/RGB views (128 in SoundSpaces; smaller is faster and lighter).
      indices: positions within the split to load (default all); ``num_scenes`` keeps the first n.
      cache_dir: cache root (default ``$FSAAVN_CACHE`` or ``~/.cache/fsaavn_jax``).
      use_cache: read and write the disk cache.
      on_corrupt: "regenerate" (warn, naming the file, and rebuild it) or "raise" (``CacheError``).
      progress: show a progress bar.
    """
    if on_corrupt not in ("regenerate", "raise"):
        raise ValueError(f"on_corrupt must be 'regenerate' or 'raise', got {on_corrupt!r}")
    members = split_indices(env, split)
    if indices is not None:
        bad = [i for i in indices if not 0 <= i < len(members)]
        if bad:
            raise ValueError(f"{env}/{split} has {len(members)} scenes; indices {bad} are out of range")
        members = [members[i] for i in indices]
    if num_scenes is not None:
        members = members[: int(num_scenes)]
    root = default_cache_dir() if cache_dir is None else Path(cache_dir)
    it = members
    if progress:
        from tqdm import tqdm

        it = tqdm(members, desc=f"{env}/{split} scenes", unit="scene")
    out = []
    for index in it:
        path = cache_path(root, env, index, image_size)
        ps = None
        if use_cache and path.exists():
            try:
                ps = read_cached_scene(path)
            except CacheError as e:
                if on_corrupt == "raise":
                    raise
                warnings.warn(f"{e}; regenerating it", stacklevel=2)
        if ps is None:
            ps = generate_scene(env, index, image_size)
            if use_cache:
                write_cached_scene(path, ps)
        out.append(ps)
    return out


def scene_nbytes(scene: Scene) -> int:
    """Bytes of all of a scene's arrays."""
    return sum(np.asarray(getattr(scene, k)).nbytes for k in _SCENE_FIELDS)


def build_report(env: str, split: str = "all", image_size: int = 128, cache_dir=None, write_cache: bool = False,
                 out=sys.stdout) -> list[dict]:
    """Generate the scenes of ``split``, printing per scene the nodes, seconds per phase and MB, then
    totals (the figures quoted in docs). Returns the rows. ``write_cache`` also stores them."""
    rows = []
    root = default_cache_dir() if cache_dir is None else Path(cache_dir)
    for index in split_indices(env, split):
        t = {}
        ps = generate_scene(env, index, image_size, timings=t)
        if write_cache:
            write_cached_scene(cache_path(root, env, index, image_size), ps)
        row = dict(name=ps.scene.name, nodes=ps.scene.num_nodes, plan_s=t["plan"], render_s=t["render"],
                   tables_s=t["tables"], mb=scene_nbytes(ps.scene) / 1e6)
        rows.append(row)
        print(f"{row['name']:<24} {row['nodes']:4d} nodes  plan {row['plan_s']:5.2f} s  render {row['render_s']:5.2f} s"
              f"  tables {row['tables_s']:5.2f} s  {row['mb']:7.1f} MB", file=out, flush=True)
    tot = lambda k: sum(r[k] for r in rows)
    print(f"{env} {split}: {len(rows)} scenes at {image_size} px, {tot('nodes')} nodes "
          f"(max {max(r['nodes'] for r in rows)}), plan {tot('plan_s'):.1f} s, render {tot('render_s'):.1f} s, "
          f"tables {tot('tables_s'):.1f} s, {tot('mb'):.0f} MB", file=out)
    return rows
