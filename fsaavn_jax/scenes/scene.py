"""The Scene contract and the SceneBank that serves several scenes to one compiled program.

A ``Scene`` is what every scene source produces (the procedural generator, the SoundSpaces loader,
``from_ascii``): plain numpy arrays, no Python objects, so it can be cached on disk and stacked.

Conventions, shared by every module:

* ``positions[:, 0]`` is x (east) and ``positions[:, 1]`` is y (north), in metres, on a top-down
  plane. Nodes lie on a regular grid of pitch ``grid_size``.
* Heading ``h`` in {0,1,2,3} faces the unit vector ``(cos(h*pi/2), sin(h*pi/2))``: 0 = +x (east),
  1 = +y (north), 2 = -x (west), 3 = -y (south). TurnLeft is counter-clockwise, ``h+1 mod 4``;
  TurnRight is ``h-1 mod 4`` (SoundSpaces turns by 90 degrees on its grid; docs/design.md, "Scene").
  ``fsaavn_jax/conventions.py`` holds these numbers for every module.
* ``neighbors[n, h]`` is the node that MoveForward reaches from ``n`` facing ``h``, or -1 when the
  move collides. SoundSpaces moves to the graph neighbour that lies in the facing direction; on a
  4-connected grid graph that is exactly one grid step along the heading vector.
* ``dist[i, j]`` is the geodesic distance in hops (multiply by ``grid_size`` for metres).
* ``next_hop[i, j]`` is the first node on a shortest path from ``i`` to ``j`` (``next_hop[i, i] = i``);
  ties go to the lowest heading index, so the table is deterministic. The moving target walks it.
* ``action_dist[n, h, j]`` is the fewest FORWARD/LEFT/RIGHT actions that bring an agent at node ``n``
  facing ``h`` onto node ``j`` (any final heading). It gives SNAT's shortest action count.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Sequence

import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from flax import struct

from fsaavn_jax.conventions import HEADING_STEPS, NUM_HEADINGS, TURN_BACK
from fsaavn_jax.scenes import placeholder

# Padding value of ``dist``/``action_dist`` for padded nodes: larger than any real distance, and far
# from int32 overflow when a few are added together.
UNREACHABLE = 1 << 20


class SceneError(ValueError):
    """A scene's data is malformed. The message names the scene and what is wrong."""


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """One navigable scene: graph, egocentric visual tables and audio tables (numpy, host side).

    Attributes (N nodes, H x W images):
      name: identifier, e.g. ``"replica/apartment_0"``.
      grid_size: grid pitch in metres (0.5 for Replica, 1.0 for Matterport3D).
      positions: f32[N,2] node positions in metres (x, y).
      neighbors: i32[N,4] MoveForward target per (node, heading), -1 for a collision.
      dist: i32[N,N] geodesic hops.
      next_hop: i32[N,N] first node on a shortest path.
      action_dist: i32[N,4,N] fewest non-STOP actions from (node, heading) onto a node.
      depth: f32[N,4,H,W,1] depth in [0,1] (metres / 10, clipped at 10 m, as SoundSpaces gives it).
      rgb: u8[N,4,H,W,3] colour views.
      binaural_gain: f32[N,4,N,2] linear (left, right) level of a source at node s heard at receiver
        node r with heading h: ``binaural_gain[r, h, s]``. The audio model turns it into a
        spectrogram (see ``fsaavn_jax.scenes.placeholder``).
      rir_mask: bool[N,N] True where audio data exists for (receiver, source). Real SoundSpaces
        downloads lack some pairs; those are masked, never served as silence unannounced.
      sample_rate: audio sample rate in Hz (44100 Replica, 16000 Matterport3D).
      top_down_map: u8[Hm,Wm,3] picture of the scene seen from above, for plots.
      map_extent: f32[4] (x_min, x_max, y_min, y_max) in metres covered by ``top_down_map``.
      node_ids: i32[N] the index each node had in the source data (before dropping components).
    """

    name: str
    grid_size: float
    positions: np.ndarray
    neighbors: np.ndarray
    dist: np.ndarray
    next_hop: np.ndarray
    action_dist: np.ndarray
    depth: np.ndarray
    rgb: np.ndarray
    binaural_gain: np.ndarray
    rir_mask: np.ndarray
    sample_rate: int
    top_down_map: np.ndarray
    map_extent: np.ndarray
    node_ids: np.ndarray

    @property
    def num_nodes(self) -> int:
        return int(self.positions.shape[0])

    @property
    def image_shape(self) -> tuple[int, int]:
        return tuple(self.depth.shape[2:4])

    @classmethod
    def from_graph(
        cls,
        positions,
        edges,
        grid_size: float,
        *,
        name: str = "scene",
        depth=None,
        rgb=None,
        binaural_gain=None,
        rir_mask=None,
        sample_rate: int = 44100,
        top_down_map=None,
        map_extent=None,
        image_size: int = 128,
    ) -> "Scene":
        """Build a scene from node positions and undirected edges, deriving every graph table.

        Args:
          positions: f32[N,2] node positions in metres.
          edges: i32[E,2] undirected edges; each must join nodes one grid step apart along x or y.
          grid_size: grid pitch in metres.
          depth, rgb, binaural_gain, rir_mask: per-node tables indexed by the caller's node ids
            (shapes as in the class docstring, with the caller's N). When omitted, the placeholder
            computations of ``fsaavn_jax.scenes.placeholder`` fill them from the graph.
          image_size: side of the placeholder images when ``depth``/``rgb`` are omitted.

        On a disconnected graph only the largest connected component is kept, with a warning that
        says how many nodes were dropped; ``node_ids`` maps kept nodes back to the caller's ids.

        Raises:
          SceneError: NaN or infinite positions, bad shapes, duplicate positions, out-of-range or
            self-loop edges, edges that are not one grid step in one of the 4 directions, fewer than
            two connected nodes, or tables of the wrong shape, dtype or range.
        """
        positions, edges, cells = _checked_graph(positions, edges, grid_size, name)
        n_in = positions.shape[0]
        keep = _largest_component(edges, n_in, name)
        neighbors = _neighbor_table(cells, edges, keep, n_in)
        n = keep.size
        dist = _geodesic_hops(neighbors)
        next_hop = _next_hop(neighbors, dist)
        action_dist = _action_distances(neighbors)
        pos = positions[keep].astype(np.float32)

        # The per-node tables: the caller's (restricted to the kept nodes) or the placeholders'.
        geometry = dict(positions=pos, neighbors=neighbors, dist=dist, grid_size=float(grid_size))
        if depth is None:
            depth = placeholder.placeholder_depth(**geometry, image_size=image_size)
        else:
            depth = _take(depth, keep, name, "depth")
        if rgb is None:
            rgb = placeholder.placeholder_rgb(**geometry, image_size=image_size)
        else:
            rgb = _take(rgb, keep, name, "rgb")
        if binaural_gain is None:
            binaural_gain = placeholder.placeholder_binaural_gain(**geometry)
        else:
            binaural_gain = _take(_take(binaural_gain, keep, name, "binaural_gain"), keep, name, "binaural_gain", axis=2)
        if rir_mask is None:
            rir_mask = np.ones((n, n), dtype=bool)
        else:
            rir_mask = _take(_take(rir_mask, keep, name, "rir_mask"), keep, name, "rir_mask", axis=1)
        if top_down_map is None or map_extent is None:
            top_down_map, map_extent = placeholder.placeholder_top_down_map(pos, neighbors, float(grid_size))

        scene = cls(
            name=name,
            grid_size=float(grid_size),
            positions=pos,
            neighbors=neighbors,
            dist=dist,
            next_hop=next_hop,
            action_dist=action_dist,
            depth=np.asarray(depth),
            rgb=np.asarray(rgb),
            binaural_gain=np.asarray(binaural_gain, dtype=np.float32),
            rir_mask=np.asarray(rir_mask, dtype=bool),
            sample_rate=int(sample_rate),
            top_down_map=np.asarray(top_down_map, dtype=np.uint8),
            map_extent=np.asarray(map_extent, dtype=np.float32),
            node_ids=keep.astype(np.int32),
        )
        scene.validate()
        return scene

    def validate(self) -> None:
        """Check every table's shape, dtype and range, and the graph tables' consistency.

        Scenes read from a cache or built field by field go through here too.

        Raises:
          SceneError: naming the scene, the field and what is wrong.
        """
        name = self.name
        n = self.num_nodes

        def need(cond, msg):
            if not cond:
                raise SceneError(f"scene {name!r}: {msg}")

        need(n >= 2, f"needs at least two nodes, has {n}")
        need(self.grid_size > 0, f"grid_size must be positive, got {self.grid_size}")
        need(np.all(np.isfinite(self.positions)), "positions contain NaN or inf")
        checks = {
            "positions": ((n, 2), np.float32),
            "neighbors": ((n, NUM_HEADINGS), np.int32),
            "dist": ((n, n), np.int32),
            "next_hop": ((n, n), np.int32),
            "action_dist": ((n, NUM_HEADINGS, n), np.int32),
            "binaural_gain": ((n, NUM_HEADINGS, n, 2), np.float32),
            "rir_mask": ((n, n), np.bool_),
            "node_ids": ((n,), np.int32),
            "map_extent": ((4,), np.float32),
        }
        for field, (shape, dtype) in checks.items():
            arr = getattr(self, field)
            need(arr.shape == shape, f"{field} must have shape {shape}, got {arr.shape}")
            need(arr.dtype == dtype, f"{field} must have dtype {np.dtype(dtype).name}, got {arr.dtype}")
        need(self.depth.ndim == 5 and self.depth.shape[:2] == (n, NUM_HEADINGS) and self.depth.shape[4] == 1,
             f"depth must have shape [N={n},4,H,W,1], got {self.depth.shape}")
        need(self.depth.dtype == np.float32, f"depth must have dtype float32, got {self.depth.dtype}")
        need(np.all(np.isfinite(self.depth)), "depth contains NaN or inf")
        need(self.depth.min() >= 0.0 and self.depth.max() <= 1.0,
             f"depth must lie in [0,1] (metres / 10), got [{self.depth.min()}, {self.depth.max()}]")
        need(self.rgb.shape == self.depth.shape[:4] + (3,),
             f"rgb must have shape {self.depth.shape[:4] + (3,)}, got {self.rgb.shape}")
        need(self.rgb.dtype == np.uint8, f"rgb must have dtype uint8, got {self.rgb.dtype}")
        need(np.all(np.isfinite(self.binaural_gain)) and self.binaural_gain.min() >= 0,
             "binaural_gain must be finite and non-negative")
        need(self.sample_rate > 0, f"sample_rate must be positive, got {self.sample_rate}")
        need(self.top_down_map.ndim == 3 and self.top_down_map.shape[2] == 3 and self.top_down_map.dtype == np.uint8,
             f"top_down_map must be u8[Hm,Wm,3], got {self.top_down_map.dtype}{list(self.top_down_map.shape)}")
        # Graph consistency: every forward move is one grid step along its heading, and reversible.
        nb = self.neighbors
        need(np.all((nb >= -1) & (nb < n)), "neighbors holds indices outside [-1, N)")
        src, hd = np.nonzero(nb >= 0)
        dst = nb[src, hd]
        steps = (self.positions[dst] - self.positions[src]) / self.grid_size
        need(np.allclose(steps, HEADING_STEPS[hd], atol=1e-3),
             "neighbors[n, h] must be one grid step from n along heading h")
        need(np.all(nb[dst, (hd + TURN_BACK) % NUM_HEADINGS] == src), "neighbors must be symmetric (undirected edges)")
        need(np.array_equal(self.dist, _geodesic_hops(nb)), "dist disagrees with the graph (or graph is disconnected)")
        need(np.array_equal(self.next_hop, _next_hop(nb, self.dist)), "next_hop disagrees with the graph")


def _heading_index(step: np.ndarray) -> np.ndarray:
    """i64[E] heading index of integer grid steps i64[E,2], or -1 when not a unit cardinal step."""
    match = np.all(step[:, None, :] == HEADING_STEPS[None, :, :], axis=2)  # [E,4]
    return np.where(match.any(axis=1), match.argmax(axis=1), -1)


def _take(table, keep: np.ndarray, name: str, field: str, axis: int = 0) -> np.ndarray:
    table = np.asarray(table)
    n_in = int(keep.max()) + 1
    if table.ndim <= axis or table.shape[axis] < n_in:
        raise SceneError(
            f"scene {name!r}: {field} must have one entry per input node along axis {axis}, "
            f"got shape {table.shape}"
        )
    return np.take(table, keep, axis=axis)


def _checked_graph(positions, edges, grid_size: float, name: str):
    """(positions f64[N,2], edges i64[E,2], grid cells i64[N,2]) of a graph that ``Scene.from_graph``
    accepts, or ``SceneError`` naming what is wrong: NaN/inf or duplicate positions, off-grid nodes,
    bad shapes, out-of-range or self-loop edges, edges that are not one grid step along x or y."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 2:
        raise SceneError(f"scene {name!r}: positions must have shape [N,2], got {positions.shape}")
    if not np.all(np.isfinite(positions)):
        bad = np.flatnonzero(~np.all(np.isfinite(positions), axis=1))
        raise SceneError(f"scene {name!r}: positions contain NaN or inf at nodes {bad[:10].tolist()}")
    if not (np.isfinite(grid_size) and grid_size > 0):
        raise SceneError(f"scene {name!r}: grid_size must be a positive number, got {grid_size}")
    n_in = positions.shape[0]
    edges = np.asarray(edges)
    if edges.size == 0:
        edges = edges.reshape(0, 2)
    if edges.ndim != 2 or edges.shape[1] != 2:
        raise SceneError(f"scene {name!r}: edges must have shape [E,2], got {edges.shape}")
    if not np.issubdtype(edges.dtype, np.integer):
        if not np.all(np.isfinite(edges)) or np.any(edges != np.round(edges)):
            raise SceneError(f"scene {name!r}: edges must hold integer node indices")
        edges = edges.astype(np.int64)
    if edges.size and (edges.min() < 0 or edges.max() >= n_in):
        raise SceneError(
            f"scene {name!r}: edge endpoints must lie in [0, {n_in}), got range "
            f"[{edges.min()}, {edges.max()}]"
        )
    if np.any(edges[:, 0] == edges[:, 1]):
        raise SceneError(f"scene {name!r}: self-loop edge at node {edges[edges[:, 0] == edges[:, 1]][0, 0]}")

    # Snap positions to integer grid cells; refuse off-grid nodes and duplicates.
    cells_f = positions / grid_size
    cells = np.round(cells_f).astype(np.int64)
    off = np.abs(cells_f - cells) > 1e-3
    if np.any(off):
        i = int(np.flatnonzero(off.any(axis=1))[0])
        raise SceneError(
            f"scene {name!r}: node {i} at {positions[i].tolist()} is not on the {grid_size} m grid"
        )
    _, counts = np.unique(cells, axis=0, return_counts=True)
    if np.any(counts > 1):
        raise SceneError(f"scene {name!r}: {int((counts > 1).sum())} grid cells hold more than one node")

    heading_of_edge = _heading_index(cells[edges[:, 1]] - cells[edges[:, 0]])
    if np.any(heading_of_edge < 0):
        k = int(np.flatnonzero(heading_of_edge < 0)[0])
        a, b = edges[k]
        raise SceneError(
            f"scene {name!r}: edge ({a}, {b}) joins {positions[a].tolist()} and {positions[b].tolist()}, "
            f"which is not one {grid_size} m grid step along x or y"
        )
    return positions, edges, cells


def _largest_component(edges: np.ndarray, n_in: int, name: str) -> np.ndarray:
    """i64[K] the sorted node indices of the graph's largest connected component (a warning says how
    many nodes the others drop); ``SceneError`` if it has fewer than two nodes."""
    adj = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_in, n_in)).tocsr()
    n_comp, labels = scipy.sparse.csgraph.connected_components(adj, directed=False)
    sizes = np.bincount(labels, minlength=n_comp)
    keep = np.flatnonzero(labels == int(np.argmax(sizes)))
    if keep.size < 2:
        raise SceneError(f"scene {name!r}: needs at least two connected nodes, largest component has {keep.size}")
    if keep.size < n_in:
        warnings.warn(
            f"scene {name!r}: graph has {n_comp} connected components; keeping the largest "
            f"({keep.size} of {n_in} nodes, {n_in - keep.size} dropped)",
            stacklevel=3,
        )
    return keep


def _neighbor_table(cells: np.ndarray, edges: np.ndarray, keep: np.ndarray, n_in: int) -> np.ndarray:
    """i32[K,4] the neighbour of each kept node in each heading (-1: none), numbered in ``keep``'s order."""
    remap = -np.ones(n_in, dtype=np.int64)
    remap[keep] = np.arange(keep.size)
    e_keep = edges[(remap[edges[:, 0]] >= 0) & (remap[edges[:, 1]] >= 0)]
    h_keep = _heading_index(cells[e_keep[:, 1]] - cells[e_keep[:, 0]])
    u, v = remap[e_keep[:, 0]], remap[e_keep[:, 1]]
    neighbors = -np.ones((keep.size, NUM_HEADINGS), dtype=np.int32)
    neighbors[u, h_keep] = v
    neighbors[v, (h_keep + TURN_BACK) % NUM_HEADINGS] = u  # edges are undirected
    return neighbors


def _geodesic_hops(neighbors: np.ndarray) -> np.ndarray:
    """i32[N,N] breadth-first hop counts of the graph given by i32[N,4] neighbours."""
    n = neighbors.shape[0]
    src, hd = np.nonzero(neighbors >= 0)
    adj = scipy.sparse.csr_matrix((np.ones(src.size), (src, neighbors[src, hd])), shape=(n, n))
    hops = scipy.sparse.csgraph.shortest_path(adj, unweighted=True, directed=False)
    return np.where(np.isfinite(hops), hops, UNREACHABLE).astype(np.int32)


def _next_hop(neighbors: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """i32[N,N] first node on a shortest path from i to j; ties go to the lowest heading."""
    n = neighbors.shape[0]
    nxt = np.tile(np.arange(n, dtype=np.int32)[:, None], (1, n))
    chosen = np.zeros((n, n), dtype=bool)
    chosen[np.arange(n), np.arange(n)] = True
    for h in range(NUM_HEADINGS):
        nb = neighbors[:, h]
        ok = nb >= 0
        # Neighbour k is on a shortest path to j iff dist[k, j] == dist[i, j] - 1.
        on_path = np.zeros((n, n), dtype=bool)
        on_path[ok] = dist[nb[ok]] == dist[ok] - 1
        take = on_path & ~chosen
        nxt[take] = np.broadcast_to(nb[:, None], (n, n))[take]
        chosen |= take
    return nxt


def _action_distances(neighbors: np.ndarray) -> np.ndarray:
    """i32[N,4,N] fewest FORWARD/LEFT/RIGHT actions from (node, heading) onto each node.

    Bellman iteration over all (state, target) pairs at once; it converges in at most
    (number of states) sweeps and in practice in about twice the graph diameter.
    """
    n = neighbors.shape[0]
    big = np.int64(UNREACHABLE)
    a = np.full((n, NUM_HEADINGS, n), big, dtype=np.int64)
    a[np.arange(n), :, np.arange(n)] = 0
    fwd = np.where(neighbors >= 0, neighbors, np.arange(n)[:, None])  # collision = stay
    while True:
        left = np.roll(a, -1, axis=1)  # a[n, h+1]
        right = np.roll(a, 1, axis=1)  # a[n, h-1]
        forward = a[fwd, np.arange(NUM_HEADINGS)[None, :], :]  # a[fwd[n,h], h]
        new = np.minimum(a, 1 + np.minimum(np.minimum(left, right), forward))
        if np.array_equal(new, a):
            break
        a = new
    return np.minimum(a, big).astype(np.int32)


@struct.dataclass
class SceneBank:
    """Several scenes padded to ``N_max`` nodes and stacked, on device, for one compiled program.

    Every environment carries a scene index into the leading axis. ``EnvParams`` holds the bank as
    data, not as a compile-time constant, so replacing it by another bank of the same shapes (the next
    chunk of a dataset larger than memory) reuses the compiled program. Padded nodes are masked out of
    every random choice and are unreachable.

    Attributes (S scene slots, N = N_max):
      positions f32[S,N,2]; neighbors i32[S,N,4]; dist i32[S,N,N]; next_hop i32[S,N,N];
      action_dist i32[S,N,4,N]; depth f32[S,N,4,H,W,1]; rgb u8[S,N,4,H,W,3];
      binaural_gain f32[S,N,4,N,2]; rir_mask bool[S,N,N];
      node_mask bool[S,N] real nodes; num_nodes i32[S]; grid_size f32[S];
      scene_mask bool[S] slots that hold a scene (a short final chunk leaves some empty);
      sample_rate i32[S];
      by_distance i32[S,N,N] for each node, every node ordered by (hops from it, index), padded
        nodes last: the env draws start targets at a hop range from it in O(1).

    Invariants the env relies on: real nodes are 0..num_nodes-1 of their slot, and real scenes fill
    slots 0..sum(scene_mask)-1; padding is always at the end.
    """

    positions: jnp.ndarray
    neighbors: jnp.ndarray
    dist: jnp.ndarray
    next_hop: jnp.ndarray
    action_dist: jnp.ndarray
    depth: jnp.ndarray
    rgb: jnp.ndarray
    binaural_gain: jnp.ndarray
    rir_mask: jnp.ndarray
    node_mask: jnp.ndarray
    num_nodes: jnp.ndarray
    grid_size: jnp.ndarray
    scene_mask: jnp.ndarray
    sample_rate: jnp.ndarray
    by_distance: jnp.ndarray

    @property
    def num_slots(self) -> int:
        return int(self.node_mask.shape[0])

    @property
    def max_nodes(self) -> int:
        return int(self.node_mask.shape[1])

    @property
    def image_shape(self) -> tuple[int, int]:
        return tuple(self.depth.shape[3:5])

    @classmethod
    def stack(cls, scenes: Sequence[Scene], max_nodes: int | None = None, num_slots: int | None = None) -> "SceneBank":
        """Pad ``scenes`` to ``max_nodes`` and stack them into ``num_slots`` slots.

        Args:
          scenes: one or more validated scenes with equal image size and sample rate.
          max_nodes: N_max; defaults to the largest scene. Fix it across dataset chunks so that
            swapping chunks keeps the shapes (and the compiled program).
          num_slots: S; defaults to ``len(scenes)``. Extra slots are masked out.

        Raises:
          SceneError: no scenes, mismatched image sizes or sample rates, a scene larger than
            ``max_nodes``, or more scenes than slots.
        """
        scenes = list(scenes)
        if not scenes:
            raise SceneError("SceneBank.stack needs at least one scene")
        sizes = {s.image_shape for s in scenes}
        if len(sizes) != 1:
            raise SceneError(f"scenes have different image sizes {sorted(sizes)}; render them at one size")
        rates = {s.sample_rate for s in scenes}
        if len(rates) != 1:
            raise SceneError(f"scenes have different sample rates {sorted(rates)}; one bank serves one rate")
        n_max = max(s.num_nodes for s in scenes) if max_nodes is None else int(max_nodes)
        too_big = [s.name for s in scenes if s.num_nodes > n_max]
        if too_big:
            raise SceneError(f"scenes {too_big} have more than max_nodes={n_max} nodes")
        slots = len(scenes) if num_slots is None else int(num_slots)
        if slots < len(scenes):
            raise SceneError(f"{len(scenes)} scenes do not fit in num_slots={slots}")
        h, w = scenes[0].image_shape

        def pad(field, fill, dtype, node_axes):
            first = getattr(scenes[0], field)
            shape = list(first.shape)
            for ax in node_axes:
                shape[ax] = n_max
            out = np.full([slots] + shape, fill, dtype=dtype)
            for i, s in enumerate(scenes):
                arr = getattr(s, field)
                out[(i,) + tuple(slice(0, d) for d in arr.shape)] = arr
            return out

        dist = pad("dist", UNREACHABLE, np.int32, (0, 1))
        # Stable sort: equal hop counts keep index order, a rule the numpy twin states independently.
        by_distance = np.argsort(dist, axis=2, kind="stable").astype(np.int32)
        next_hop = pad("next_hop", 0, np.int32, (0, 1))
        # A padded node's next hop is itself, so that no gather ever leaves the padded range.
        idx = np.arange(n_max, dtype=np.int32)
        for i in range(slots):
            n = scenes[i].num_nodes if i < len(scenes) else 0
            next_hop[i, n:, :] = idx[n:, None]
            next_hop[i, :n, n:] = idx[:n, None]
        node_mask = np.zeros((slots, n_max), dtype=bool)
        for i, s in enumerate(scenes):
            node_mask[i, : s.num_nodes] = True
        scene_mask = np.arange(slots) < len(scenes)
        fill_scene = lambda attr, default: np.array(
            [getattr(scenes[i], attr) if i < len(scenes) else default for i in range(slots)]
        )
        return cls(
            positions=jnp.asarray(pad("positions", 0.0, np.float32, (0,))),
            neighbors=jnp.asarray(pad("neighbors", -1, np.int32, (0,))),
            dist=jnp.asarray(dist),
            next_hop=jnp.asarray(next_hop),
            action_dist=jnp.asarray(pad("action_dist", UNREACHABLE, np.int32, (0, 2))),
            depth=jnp.asarray(pad("depth", 1.0, np.float32, (0,))),
            rgb=jnp.asarray(pad("rgb", 0, np.uint8, (0,))),
            binaural_gain=jnp.asarray(pad("binaural_gain", 0.0, np.float32, (0, 2))),
            rir_mask=jnp.asarray(pad("rir_mask", False, bool, (0, 1))),
            node_mask=jnp.asarray(node_mask),
            num_nodes=jnp.asarray(fill_scene("num_nodes", 0).astype(np.int32)),
            grid_size=jnp.asarray(fill_scene("grid_size", 1.0).astype(np.float32)),
            scene_mask=jnp.asarray(scene_mask),
            sample_rate=jnp.asarray(fill_scene("sample_rate", scenes[0].sample_rate).astype(np.int32)),
            by_distance=jnp.asarray(by_distance),
        )
