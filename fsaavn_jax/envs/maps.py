"""AV-WaN's geometric and acoustic maps, as pure jittable functions of the agent's view and grid pose.

What the maps are (facts from facebookresearch/sound-spaces, ``ss_baselines/av_wan`` and the
``EgoMap`` sensor of ``soundspaces/tasks/nav.py``; docs/baselines.md has the full account):

* **Ego map.** Each depth view is unprojected with the pinhole intrinsics of a 90 degree HFOV
  camera (``EgoMap``: ``K = diag(1/tan(hfov/2), 1/tan(hfov/2), 1, 1)``, pixel coordinates
  ``linspace(-1, 1, W)`` across and ``linspace(1, -1, H)`` down), the camera 1.25 m above the
  floor, depth de-normalised with MIN 0 / MAX 10 m. Points further than ``31 * 0.1 = 3.1`` m or at
  depth 0 are dropped. They fall into a 31 x 31 grid of 0.1 m cells in front of the agent
  (``EGOMAP_SENSOR.MAP_SIZE 31``, ``MAP_RESOLUTION 0.1``); a point is an **obstacle** when its height
  lies in (0.5, 2.0) m and **explored** when it is below 2.0 m (``HEIGHT_THRESH (0.5, 2.0)``). Both
  channels get a 3 x 3 morphological closing (``cv2.MORPH_CLOSE``), and explored |= obstacle.
* **Geometric map.** The ego maps are OR-ed into an allocentric map of 0.1 m cells
  (``GEOMETRIC_MAP.MAP_RESOLUTION 0.1``) at the agent's pose, never writing the agent's own cell
  row (``Mapper.update``); the obstacle bit of the agent's own cell is cleared after each update.
  The policy sees an egocentric crop (``MAP_SIZE`` 200 on Replica, 400 on Matterport3D), the agent
  at cell (G/2, G/2) facing up.
* **Acoustic map.** One cell per navigation-grid cell (the mapper's ``stride`` = action-map
  resolution / 0.1 m); each visit writes the heard intensity, ``average_intensity`` encoding: the
  first value as is, later ones averaged half and half with the stored one. The policy sees a
  20 x 20 egocentric crop, the agent at (10, 10).
* **Action map.** 9 x 9 navigation-grid cells around the agent (``ACTION_MAP.MAP_SIZE 9``), 1 where
  the geometric map has no obstacle at the cell's grid point (unexplored counts as free).

Conventions here (the Scene contract's frame: x east, y north; headings 0 E, 1 N, 2 W, 3 S):

* Allocentric arrays are indexed ``[u, v]``: u counts cells north, v cells east, from a per-scene
  origin (``MapGeometry``). The navigation grid ("lattice") is every ``stride``-th cell: a node at
  lattice (lu, lv) sits on map cell (lu * stride, lv * stride).
* Egocentric arrays are indexed ``[i, j]``, row 0 furthest ahead, column 0 leftmost. An ego cell
  ``forward`` cells ahead and ``right`` cells to the right of the agent's cell c is the allocentric
  cell ``c + forward * F[h] + right * R[h]`` (``F``: the heading's unit step, ``R``: the step of the
  heading on the right). This is exactly the reference's index arithmetic (it rotates the whole map
  by ``np.rot90`` about the agent's cell), so the crops agree with it cell for cell.

Every function is pure and shape-static, so it jits and vmaps.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fsaavn_jax.conventions import HEADING_STEPS, NUM_HEADINGS, TURN_RIGHT
from fsaavn_jax.scenes.render import CAMERA_HEIGHT, HFOV_DEG, MAX_DEPTH

# (du, dv) lattice/map step of each heading: east, north, west, south. The maps index [u north,
# v east], so this is the (x east, y north) heading step with its axes swapped.
HEADING_DUV = np.ascontiguousarray(HEADING_STEPS[:, ::-1]).astype(np.int32)
# The step to the agent's right for each heading: the heading one clockwise turn away (h - 1).
RIGHT_DUV = HEADING_DUV[(np.arange(NUM_HEADINGS) + TURN_RIGHT) % NUM_HEADINGS]
AM_ENCODINGS = ("average_intensity", "intensity")


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """Static map sizes (changing one recompiles). Defaults are AV-WaN's Replica values.

    Attributes:
      resolution: metres per geometric-map cell (0.1, ``GEOMETRIC_MAP.MAP_RESOLUTION``).
      egomap_size: side of the ego map in cells (31, ``EGOMAP_SENSOR.MAP_SIZE``).
      height_thresh: (low, high) metres: obstacle heights lie strictly between, explored below high.
      gm_size: side of the egocentric geometric-map crop (200 Replica, 400 Matterport3D).
      gm_pool: the policy sees that crop mean-pooled ``gm_pool`` x ``gm_pool`` (1: AV-WaN's 0.1 m
        cells; 2: the cpu protocol's 0.2 m cells over the same 20 m, as its 64 px views stand for
        the paper's 128, docs/baselines.md). The maps and the planner keep the 0.1 m cells.
      am_size: side of the egocentric acoustic-map crop (20).
      action_map_size: side of the action map in grid cells (9).
      am_encoding: "average_intensity" (AV-WaN's default) or "intensity" (overwrite).
      hfov_deg, camera_height, max_depth: the camera (90 degrees, 1.25 m, depth = value * 10 m).
    """

    resolution: float = 0.1
    egomap_size: int = 31
    height_thresh: tuple = (0.5, 2.0)
    gm_size: int = 200
    gm_pool: int = 1
    am_size: int = 20
    action_map_size: int = 9
    am_encoding: str = "average_intensity"
    hfov_deg: float = HFOV_DEG
    camera_height: float = CAMERA_HEIGHT
    max_depth: float = MAX_DEPTH

    def __post_init__(self):
        if self.am_encoding not in AM_ENCODINGS:
            raise ValueError(f"am_encoding must be one of {AM_ENCODINGS}, got {self.am_encoding!r}")
        if self.action_map_size % 2 != 1:
            raise ValueError(f"action_map_size must be odd (its centre is the agent), got {self.action_map_size}")
        if self.gm_pool < 1 or self.gm_size % self.gm_pool:
            raise ValueError(f"gm_pool must be a positive divisor of gm_size {self.gm_size}, got {self.gm_pool}")

    @property
    def gm_obs_size(self) -> int:
        """Side of the ``gm`` observation: the crop's ``gm_size`` over ``gm_pool``."""
        return self.gm_size // self.gm_pool

    @classmethod
    def replica(cls, **kw) -> "MapConfig":
        return cls(gm_size=200, **kw)

    @classmethod
    def mp3d(cls, **kw) -> "MapConfig":
        return cls(gm_size=400, **kw)

    def stride(self, grid_size: float) -> int:
        """Map cells per grid step (5 at 0.5 m, 10 at 1 m); the grid must be a whole number of cells."""
        s = grid_size / self.resolution
        if abs(s - round(s)) > 1e-6 or round(s) < 1:
            raise ValueError(f"grid size {grid_size} m is not a whole number of {self.resolution} m map cells")
        return int(round(s))

    def margin(self, stride: int) -> int:
        """Lattice cells kept around a scene's nodes: the action map's half side, and enough that
        every ego-map cell seen from a node lands inside the map (31 cells ahead, 15 aside); +1 spare."""
        return max(self.action_map_size // 2, -(-self.egomap_size // stride)) + 1


@struct.dataclass
class MapGeometry:
    """Where each scene's nodes lie on the map lattice (data: a scene swap does not recompile).

    Attributes:
      node_cell: i32[S,N,2] lattice (u, v) of every node (0 for padded nodes).
      stride: static map cells per grid step.
      lattice_shape: static (Lu, Lv), the same for every slot (the largest scene's).
    """

    node_cell: jnp.ndarray
    stride: int = struct.field(pytree_node=False)
    lattice_shape: tuple = struct.field(pytree_node=False)

    @property
    def map_shape(self) -> tuple[int, int]:
        """(Pu, Pv) geometric-map cells: ``stride`` per lattice cell."""
        return (self.lattice_shape[0] * self.stride, self.lattice_shape[1] * self.stride)

    @classmethod
    def build(cls, bank, config: MapConfig, lattice_shape: tuple | None = None) -> "MapGeometry":
        """Lattice coordinates of a bank's nodes: each scene's node bounding box plus ``margin``.

        Raises:
          ValueError: the bank mixes grid sizes, or its scenes do not fit ``lattice_shape``.
        """
        pos = np.asarray(bank.positions, np.float64)
        mask = np.asarray(bank.node_mask)
        real = np.asarray(bank.scene_mask)
        grids = {float(g) for g, r in zip(np.asarray(bank.grid_size), real) if r}
        if len(grids) != 1:
            raise ValueError(f"one map stride per bank: the bank's scenes have grid sizes {sorted(grids)}")
        grid = grids.pop()
        stride = config.stride(grid)
        margin = config.margin(stride)
        cells = np.zeros(pos.shape, np.int32)
        need = np.zeros(2, np.int64)
        for s in range(pos.shape[0]):
            if not real[s]:
                continue
            p = pos[s][mask[s]]
            # Nodes lie on the grid (Scene.from_graph checks it), so rounding recovers whole steps.
            k = np.round((p - p.min(0)) / grid).astype(np.int64)
            yx = k[:, ::-1] + margin  # (u = north = y, v = east = x)
            cells[s, : len(p)] = yx
            need = np.maximum(need, yx.max(0) + margin + 1)
        shape = tuple(int(n) for n in need) if lattice_shape is None else tuple(lattice_shape)
        if need[0] > shape[0] or need[1] > shape[1]:
            raise ValueError(f"the bank's scenes need a lattice of {tuple(need)}, more than {shape}")
        return cls(node_cell=jnp.asarray(cells), stride=stride, lattice_shape=shape)


@struct.dataclass
class MapState:
    """One agent's maps, allocentric.

    Attributes:
      obstacle, explored: bool[Pu,Pv] geometric map channels 0 and 1.
      acoustic: f32[Lu,Lv] acoustic map, one cell per lattice point.
      blocked: bool[Lu,Lv,4] lattice edges removed after a collision (both directions are set).
    """

    obstacle: jnp.ndarray
    explored: jnp.ndarray
    acoustic: jnp.ndarray
    blocked: jnp.ndarray


def empty_maps(geometry: MapGeometry) -> MapState:
    pu, pv = geometry.map_shape
    lu, lv = geometry.lattice_shape
    return MapState(
        obstacle=jnp.zeros((pu, pv), bool),
        explored=jnp.zeros((pu, pv), bool),
        acoustic=jnp.zeros((lu, lv), jnp.float32),
        blocked=jnp.zeros((lu, lv, 4), bool),
    )


# ----------------------------------------------------------------------------------- projection
def projection_tables(image_shape: tuple[int, int], config: MapConfig) -> dict[str, np.ndarray]:
    """Per-pixel factors f32 that turn a normalised depth value into ego-map coordinates by one
    multiplication each (one rounding, so the numpy twin reproduces them bit for bit).

    With ``m = depth * max_depth`` metres, the reference's point is ``X = x_c * m * tan(hfov/2)``
    (right), height ``y_r * m * tan(hfov/2) + camera_height`` and ``m`` ahead. So:
      lateral f32[W]: ``X / resolution`` per unit depth value; forward f32[]: ``m / resolution`` per
      unit; height f32[H]: ``(height - camera_height)`` per unit; and the thresholds less the camera
      height, lo and hi f32[].
    """
    h, w = image_shape
    tan = np.tan(np.radians(config.hfov_deg) / 2)
    xs = np.linspace(-1.0, 1.0, w)  # the EgoMap sensor's pixel grid (edges, not pixel centres)
    ys = np.linspace(1.0, -1.0, h)
    return {
        "lateral": (xs * tan * config.max_depth / config.resolution).astype(np.float32),
        "forward": np.float32(config.max_depth / config.resolution),
        "height": (ys * tan * config.max_depth).astype(np.float32),
        "lo": np.float32(config.height_thresh[0] - config.camera_height),
        "hi": np.float32(config.height_thresh[1] - config.camera_height),
    }


def _close3(x: jnp.ndarray) -> jnp.ndarray:
    """bool[V,V] 3x3 binary closing (dilate, then erode). OpenCV's default border leaves the
    dilation unaffected by outside cells and the erosion too: padding 0 and then 1 does the same."""
    v = x.shape[0]

    def window(p, op):
        shifts = [p[a : a + v, b : b + v] for a in range(3) for b in range(3)]
        out = shifts[0]
        for s in shifts[1:]:
            out = op(out, s)
        return out

    dil = window(jnp.pad(x, 1, constant_values=False), jnp.logical_or)
    return window(jnp.pad(dil, 1, constant_values=True), jnp.logical_and)


def ego_map(depth: jnp.ndarray, config: MapConfig) -> jnp.ndarray:
    """bool[V,V,2] (obstacle, explored) ego map of a depth view f32[H,W,1] (values metres / 10).

    Row 0 is furthest ahead: row r holds points ``m`` metres ahead with ``31 - r - 1 < m / 0.1 <=
    31 - r`` (the reference's ``int(31 - m / 0.1)``), column c those with ``floor(X / 0.1) = c - 15``.
    """
    t = projection_tables(depth.shape[:2], config)
    v = config.egomap_size
    d = depth[..., 0]
    ahead = d * t["forward"]  # [H,W] metres ahead / resolution
    side = d * t["lateral"][None, :]
    height = d * t["height"][:, None]
    half = float(v // 2)
    valid = (ahead >= 1.0) & (ahead <= float(v)) & (side >= -half) & (side <= half)
    row = v - jnp.ceil(ahead).astype(jnp.int32)
    col = jnp.floor(side).astype(jnp.int32) + v // 2
    explored = valid & (height < t["hi"])
    obstacle = explored & (height > t["lo"])
    row = jnp.where(valid, row, v)  # out of range: dropped by the scatter
    grid = jnp.zeros((v, v, 2), bool)
    grid = grid.at[row, col, 0].max(obstacle, mode="drop")
    grid = grid.at[row, col, 1].max(explored, mode="drop")
    obst = _close3(grid[..., 0])
    expl = _close3(grid[..., 1]) | obst
    return jnp.stack([obst, expl], -1)


def ego_to_allocentric(center: jnp.ndarray, heading: jnp.ndarray, forward: jnp.ndarray, right: jnp.ndarray):
    """i32[...,2] allocentric cells ``forward`` ahead and ``right`` to the right of ``center`` i32[2]."""
    f = jnp.asarray(HEADING_DUV)[heading]
    r = jnp.asarray(RIGHT_DUV)[heading]
    return center + forward[..., None] * f + right[..., None] * r


def geometric_map_update(maps: MapState, ego: jnp.ndarray, agent_cell: jnp.ndarray, heading: jnp.ndarray,
                         stride: int) -> MapState:
    """``maps`` with the ego map bool[V,V,2] OR-ed in at the agent's pose (lattice i32[2], heading).

    Ego row r lands ``V - r`` cells ahead (1..V: the agent's own row is never written, as in
    ``Mapper.update``), column c lands ``c - V//2`` to the right. Then the agent's own cell loses
    its obstacle bit (the reference resets it when the mapper marks it). Cells outside the map are
    dropped (``MapGeometry``'s margin keeps every cell seen from a node inside).
    """
    v = ego.shape[0]
    rr, cc = jnp.meshgrid(jnp.arange(v), jnp.arange(v), indexing="ij")
    pix = agent_cell * stride
    cells = ego_to_allocentric(pix, heading, v - rr, cc - v // 2)  # [V,V,2]
    u, w = cells[..., 0], cells[..., 1]
    pu, pv = maps.obstacle.shape
    inside = (u >= 0) & (u < pu) & (w >= 0) & (w < pv)
    u, w = jnp.where(inside, u, pu), jnp.where(inside, w, pv)
    obstacle = maps.obstacle.at[u, w].max(ego[..., 0], mode="drop")
    explored = maps.explored.at[u, w].max(ego[..., 1], mode="drop")
    obstacle = obstacle.at[pix[0], pix[1]].set(False)
    return maps.replace(obstacle=obstacle, explored=explored)


def acoustic_intensity(spectrogram: jnp.ndarray) -> jnp.ndarray:
    """f32[] the heard intensity: the mean of ``expm1(spectrogram)**2`` over bins, frames and ears,
    i.e. the mean power of the magnitude spectrogram that the env serves (``log1p`` of 4 x 4 pooled
    STFT magnitudes). The reference's ``Intensity`` sensor takes the mean square of the waveform over
    the 150 samples after the onset; the env serves no waveform, so this is a stand-in (docs/baselines.md).
    Silence (the deaf control) gives 0, which leaves the acoustic map untouched."""
    mag = jnp.expm1(spectrogram.astype(jnp.float32))
    return jnp.mean(mag * mag)


def acoustic_map_update(maps: MapState, agent_cell: jnp.ndarray, intensity: jnp.ndarray,
                        encoding: str = "average_intensity") -> MapState:
    """``maps`` with ``intensity`` f32[] written at the agent's lattice cell i32[2] (``Mapper.update``):
    "intensity" overwrites; "average_intensity" stores the first non-zero visit's value and then
    ``0.5 * new + 0.5 * old``."""
    old = maps.acoustic[agent_cell[0], agent_cell[1]]
    if encoding == "intensity":
        new = intensity
    else:
        new = jnp.where(old == 0, intensity, 0.5 * intensity + 0.5 * old)
    return maps.replace(acoustic=maps.acoustic.at[agent_cell[0], agent_cell[1]].set(new.astype(jnp.float32)))


# ---------------------------------------------------------------------------------------- crops
def egocentric_crop(grid: jnp.ndarray, center: jnp.ndarray, heading: jnp.ndarray, size: int) -> jnp.ndarray:
    """f32[size,size,...] of an allocentric ``grid`` [Pu,Pv,...] around ``center`` i32[2], heading up.

    Crop cell (i, j) is ``size//2 - i`` cells ahead and ``j - size//2`` to the right of the centre
    (the reference's ``get_egocentric_*_map`` crops, zero outside the map).
    """
    ii, jj = jnp.meshgrid(jnp.arange(size), jnp.arange(size), indexing="ij")
    cells = ego_to_allocentric(center, heading, size // 2 - ii, jj - size // 2)
    u, v = cells[..., 0], cells[..., 1]
    inside = (u >= 0) & (u < grid.shape[0]) & (v >= 0) & (v < grid.shape[1])
    vals = grid[jnp.clip(u, 0, grid.shape[0] - 1), jnp.clip(v, 0, grid.shape[1] - 1)]
    mask = inside.reshape(inside.shape + (1,) * (grid.ndim - 2))
    return jnp.where(mask, vals, 0).astype(jnp.float32)


def egocentric_geometric_map(maps: MapState, agent_cell, heading, stride: int, size: int,
                             pool: int = 1) -> jnp.ndarray:
    """f32[G/p,G/p,2] (obstacle, explored) crop of side G = ``size``, the agent at (G/2, G/2)
    facing up, mean-pooled over p x p cells (p = ``pool``; ``MapConfig.gm_pool``)."""
    grid = jnp.stack([maps.obstacle, maps.explored], -1)
    return mean_pool(egocentric_crop(grid, agent_cell * stride, heading, size), pool)


def mean_pool(x: jnp.ndarray, pool: int) -> jnp.ndarray:
    """f32[H/p,W/p,C] the means of the p x p blocks of ``x`` f32[H,W,C] (``x`` itself for p = 1)."""
    if pool == 1:
        return x
    h, w, c = x.shape
    return x.reshape(h // pool, pool, w // pool, pool, c).mean(axis=(1, 3))


def egocentric_acoustic_map(maps: MapState, agent_cell, heading, size: int) -> jnp.ndarray:
    """f32[A,A,1] acoustic crop (A = 20), the agent at (A/2, A/2) facing up."""
    return egocentric_crop(maps.acoustic[..., None], agent_cell, heading, size)


def lattice_free(maps: MapState, stride: int) -> jnp.ndarray:
    """bool[Lu,Lv] lattice points whose map cell holds no obstacle (unexplored counts as free)."""
    return ~maps.obstacle[::stride, ::stride]


def action_map(maps: MapState, agent_cell, heading, stride: int, size: int) -> jnp.ndarray:
    """f32[M,M,1] 1 where the waypoint cell (M = 9) is free (``get_egocentric_occupancy_map``); cell
    (i, j) is ``M//2 - i`` grid steps ahead and ``j - M//2`` to the right; the centre is the agent."""
    return egocentric_crop(lattice_free(maps, stride)[..., None], agent_cell, heading, size)


def waypoint_cell(agent_cell: jnp.ndarray, heading: jnp.ndarray, index: jnp.ndarray, size: int) -> jnp.ndarray:
    """i32[2] lattice cell of action-map cell ``index`` (row-major over ``size x size``)."""
    i, j = index // size, index % size
    return ego_to_allocentric(agent_cell, heading, size // 2 - i, j - size // 2)


# ---------------------------------------------------------------------------------------- graph
def lattice_edges(maps: MapState, stride: int) -> jnp.ndarray:
    """bool[Lu,Lv,4] open lattice edges, by heading (E, N, W, S) from each point.

    The reference (``Planner._map_to_graph``/``Mapper.update``) keeps the edge between neighbouring
    grid points when no obstacle cell lies on the straight run of ``stride + 1`` map cells joining
    them, endpoints included; edges removed after a collision stay removed for the episode.
    """
    obst = maps.obstacle
    lu, lv = maps.acoustic.shape
    s = stride
    # North edges from (lu, lv): cells u = lu*s .. lu*s + s at column lv*s.
    cols = obst[:, ::s]  # [Pu, Lv]
    runs = cols[: (lu - 1) * s].reshape(lu - 1, s, lv).any(1) | cols[s : lu * s : s]
    north = jnp.concatenate([~runs, jnp.zeros((1, lv), bool)], 0)  # [Lu,Lv]
    rows = obst[::s, :]  # [Lu, Pv]
    runs = rows[:, : (lv - 1) * s].reshape(lu, lv - 1, s).any(2) | rows[:, s : lv * s : s]
    east = jnp.concatenate([~runs, jnp.zeros((lu, 1), bool)], 1)
    west = jnp.concatenate([jnp.zeros((lu, 1), bool), east[:, :-1]], 1)
    south = jnp.concatenate([jnp.zeros((1, lv), bool), north[:-1]], 0)
    return jnp.stack([east, north, west, south], -1) & ~maps.blocked


def bfs_distance(edges: jnp.ndarray, free: jnp.ndarray, goal: jnp.ndarray, source: jnp.ndarray) -> jnp.ndarray:
    """i32[Lu,Lv] hops to ``goal`` i32[2] over open ``edges`` bool[Lu,Lv,4] (large where unreachable).

    A breadth-first wave from the goal (a free point only), one ring per iteration, stopped once it
    reaches ``source`` i32[2] (the planner needs the source and its neighbours, all set by then) or
    stops growing; bounded by the number of points.
    """
    lu, lv = free.shape
    big = jnp.int32(lu * lv + 1)
    d0 = jnp.full((lu, lv), big, jnp.int32)
    d0 = d0.at[goal[0], goal[1]].set(jnp.where(free[goal[0], goal[1]], 0, big))
    def relax(d):
        # Neighbour's distance in each direction h (E, N, W, S), big outside.
        pe = jnp.pad(d[:, 1:], ((0, 0), (0, 1)), constant_values=big)
        pn = jnp.pad(d[1:, :], ((0, 1), (0, 0)), constant_values=big)
        pw = jnp.pad(d[:, :-1], ((0, 0), (1, 0)), constant_values=big)
        ps = jnp.pad(d[:-1, :], ((1, 0), (0, 0)), constant_values=big)
        nb = jnp.stack([pe, pn, pw, ps], -1)
        best = jnp.min(jnp.where(edges, nb, big), -1)
        return jnp.minimum(d, jnp.minimum(best, big - 1) + 1)

    def cond(c):
        d, changed, it = c
        return changed & (d[source[0], source[1]] >= big) & (it < lu * lv)

    def body(c):
        d, _, it = c
        nd = relax(d)
        return nd, jnp.any(nd != d), it + 1

    return jax.lax.while_loop(cond, body, (d0, jnp.bool_(True), jnp.int32(0)))[0]
