"""Plain numpy/Python twin of ``maps.py``, written for clarity with loops, used to check it.

Two projections of a depth view:

* ``ego_map_np``: pixel by pixel, in float32 with the factors that ``maps.projection_tables``
  documents (each coordinate one float32 product), so it must agree with ``maps.ego_map`` exactly.
* ``ego_map_pointcloud``: the EgoMap sensor's procedure literally (soundspaces/tasks/nav.py):
  inverse intrinsics applied to ``(x d, y d, -d, 1)`` in float64, camera height added, grid
  coordinates ``X / res + V // 2`` and ``Z / res + V`` truncated, the height filters, a 3x3 closing.
  It differs from the float32 path only where a coordinate lands within rounding of a cell edge.

``TwinMaps`` keeps one agent's maps and lattice graph with Python sets and a deque BFS.
"""

from __future__ import annotations

import collections

import numpy as np

f32 = np.float32


def heading_step(h: int) -> tuple[int, int]:
    """(du, dv) of heading h: u north, v east; heading h faces (cos(h pi/2), sin(h pi/2)) in (x, y)."""
    return int(round(np.sin(h * np.pi / 2))), int(round(np.cos(h * np.pi / 2)))


def to_allocentric(center, heading: int, forward: int, right: int) -> tuple[int, int]:
    fu, fv = heading_step(heading)
    ru, rv = heading_step((heading - 1) % 4)  # the agent's right is one clockwise turn away
    return center[0] + forward * fu + right * ru, center[1] + forward * fv + right * rv


def close3_np(x: np.ndarray) -> np.ndarray:
    """3x3 closing of bool[V,V]: dilation then erosion, cells outside the image ignored by both
    (OpenCV's default border for ``morphologyEx``)."""
    v = x.shape[0]
    dil = np.zeros_like(x)
    for a in (-1, 0, 1):
        for b in (-1, 0, 1):  # out[i, j] |= x[i + a, j + b] where that cell exists
            dil[max(0, -a):v - max(0, a), max(0, -b):v - max(0, b)] |= x[max(0, a):v - max(0, -a), max(0, b):v - max(0, -b)]
    ero = dil.copy()
    for a in (-1, 0, 1):
        for b in (-1, 0, 1):
            ero[max(0, -a):v - max(0, a), max(0, -b):v - max(0, b)] &= dil[max(0, a):v - max(0, -a), max(0, b):v - max(0, -b)]
    return ero


def ego_map_np(depth: np.ndarray, config) -> np.ndarray:
    """bool[V,V,2] (obstacle, explored) of a depth view f32[H,W,1], pixel by pixel in float32."""
    h, w = depth.shape[:2]
    v = config.egomap_size
    tan = np.tan(np.deg2rad(config.hfov_deg) / 2)
    xs, ys = np.linspace(-1, 1, w), np.linspace(1, -1, h)
    per_col = [f32(x * tan * config.max_depth / config.resolution) for x in xs]
    per_row = [f32(y * tan * config.max_depth) for y in ys]
    per_m = f32(config.max_depth / config.resolution)
    lo = f32(config.height_thresh[0] - config.camera_height)
    hi = f32(config.height_thresh[1] - config.camera_height)
    obst = np.zeros((v, v), bool)
    expl = np.zeros((v, v), bool)
    for r in range(h):
        for c in range(w):
            d = f32(depth[r, c, 0])
            ahead, side, height = f32(d * per_m), f32(d * per_col[c]), f32(d * per_row[r])
            if not (1 <= ahead <= v and -(v // 2) <= side <= v // 2):
                continue
            row, col = v - int(np.ceil(ahead)), int(np.floor(side)) + v // 2
            if height < hi:
                expl[row, col] = True
                if height > lo:
                    obst[row, col] = True
    obst = close3_np(obst)
    return np.stack([obst, close3_np(expl) | obst], -1)


def ego_map_pointcloud(depth: np.ndarray, config) -> np.ndarray:
    """bool[V,V,2] the EgoMap sensor's projection, literally, in float64."""
    h, w = depth.shape[:2]
    v, res = config.egomap_size, config.resolution
    hfov = np.deg2rad(config.hfov_deg)
    k = np.diag([1 / np.tan(hfov / 2), 1 / np.tan(hfov / 2), 1.0, 1.0])
    px, py = np.meshgrid(np.linspace(-1, 1, w), np.linspace(1, -1, h))
    d = depth[..., 0].astype(np.float32).reshape(-1) * f32(config.max_depth)  # de-normalised, MIN 0
    px, py = px.reshape(-1), py.reshape(-1)
    keep = (d != 0.0) & (d <= f32(v * res))
    px, py, d = px[keep], py[keep], d[keep]
    xyz = (np.linalg.inv(k) @ np.vstack([px * d, py * d, -d, np.ones_like(d)])).T[:, :3]
    xyz[:, 1] += config.camera_height
    gx = xyz[:, 0] / res + v // 2
    gy = xyz[:, 2] / res + v
    ok = (gx >= 0) & (gx <= v - 1) & (gy >= 0) & (gy <= v - 1)
    xyz, gx, gy = xyz[ok], gx[ok].astype(int), gy[ok].astype(int)
    below = xyz[:, 1] < config.height_thresh[1]
    obstacle = below & (xyz[:, 1] > config.height_thresh[0])
    obst = np.zeros((v, v), bool)
    expl = np.zeros((v, v), bool)
    obst[gy[obstacle], gx[obstacle]] = True
    expl[gy[below], gx[below]] = True
    obst = close3_np(obst)
    return np.stack([obst, close3_np(expl) | obst], -1)


def intensity_np(spectrogram: np.ndarray) -> float:
    mag = np.expm1(spectrogram.astype(np.float64))
    return float(np.mean(mag * mag))


class TwinMaps:
    """One agent's maps: obstacle/explored bool[Pu,Pv], acoustic f32[Lu,Lv], a set of removed edges."""

    def __init__(self, lattice_shape, stride: int, config):
        self.lu, self.lv = lattice_shape
        self.stride = stride
        self.config = config
        self.obstacle = np.zeros((self.lu * stride, self.lv * stride), bool)
        self.explored = np.zeros_like(self.obstacle)
        self.acoustic = np.zeros((self.lu, self.lv), np.float64)
        self.removed: set[frozenset] = set()

    def update(self, depth, cell, heading: int, intensity: float):
        ego = ego_map_np(depth, self.config)
        v = ego.shape[0]
        pix = (cell[0] * self.stride, cell[1] * self.stride)
        for r in range(v):
            for c in range(v):
                u, w = to_allocentric(pix, heading, v - r, c - v // 2)
                if 0 <= u < self.obstacle.shape[0] and 0 <= w < self.obstacle.shape[1]:
                    self.obstacle[u, w] |= ego[r, c, 0]
                    self.explored[u, w] |= ego[r, c, 1]
        self.obstacle[pix] = False
        old = self.acoustic[cell]
        if self.config.am_encoding == "intensity" or old == 0:
            self.acoustic[cell] = intensity
        else:
            self.acoustic[cell] = 0.5 * intensity + 0.5 * old

    # --- crops
    def crop(self, grid, center, heading: int, size: int) -> np.ndarray:
        out = np.zeros((size, size) + grid.shape[2:], np.float32)
        for i in range(size):
            for j in range(size):
                u, w = to_allocentric(center, heading, size // 2 - i, j - size // 2)
                if 0 <= u < grid.shape[0] and 0 <= w < grid.shape[1]:
                    out[i, j] = grid[u, w]
        return out

    @staticmethod
    def pool(x: np.ndarray, p: int) -> np.ndarray:
        """Block means over p x p cells, one block at a time."""
        n = x.shape[0] // p
        out = np.zeros((n, n) + x.shape[2:], np.float32)
        for i in range(n):
            for j in range(n):
                out[i, j] = x[i * p:(i + 1) * p, j * p:(j + 1) * p].mean(axis=(0, 1))
        return out

    def observation(self, cell, heading: int) -> dict:
        s, cfg = self.stride, self.config
        gm = np.stack([self.obstacle, self.explored], -1)
        free = np.array([[self.is_free((a, b)) for b in range(self.lv)] for a in range(self.lu)], np.float32)
        return {
            "gm": self.pool(self.crop(gm, (cell[0] * s, cell[1] * s), heading, cfg.gm_size), cfg.gm_pool),
            "am": self.crop(self.acoustic[..., None], cell, heading, cfg.am_size),
            "action_map": self.crop(free[..., None], cell, heading, cfg.action_map_size),
        }

    # --- graph
    def is_free(self, p) -> bool:
        return 0 <= p[0] < self.lu and 0 <= p[1] < self.lv and not self.obstacle[p[0] * self.stride, p[1] * self.stride]

    def edge_open(self, p, q) -> bool:
        """Lattice neighbours p, q: no obstacle cell on the run between them, and not removed."""
        if not (self.is_free(p) and self.is_free(q)) or frozenset((p, q)) in self.removed:
            return False
        s = self.stride
        (a, b), (c, d) = sorted([p, q])
        run = self.obstacle[a * s : c * s + 1, b * s] if b == d else self.obstacle[a * s, b * s : d * s + 1]
        return not run.any()

    def neighbours(self, p):
        for h in range(4):
            du, dv = heading_step(h)
            q = (p[0] + du, p[1] + dv)
            if self.is_free(q) and self.edge_open(p, q):
                yield h, q

    def hops_to(self, goal) -> dict:
        """{point: hops to goal} by breadth-first search over the open edges."""
        if not self.is_free(goal):
            return {}
        dist = {goal: 0}
        queue = collections.deque([goal])
        while queue:
            p = queue.popleft()
            for _, q in self.neighbours(p):
                if q not in dist:
                    dist[q] = dist[p] + 1
                    queue.append(q)
        return dist
