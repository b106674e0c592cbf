"""Walls, windows and furniture of a layout as axis-aligned boxes, and each room's materials."""

from __future__ import annotations


import numpy as np

from fsaavn_jax.conventions import HEADING_STEPS
from fsaavn_jax.scenes.furniture import PIECE_KINDS, Piece, make_piece
from fsaavn_jax.scenes.materials import MAT
from fsaavn_jax.scenes.procedural.plan import AGENT_HEIGHT, BK, BODY_RADIUS, CEILING_RGB, DOOR_HEIGHT, DOOR_WIDTH, FLOOR_RGB, PAINTS, ROOM_TYPES, STEP_HEIGHT, WALL_THICKNESS, WALL_TILES
from fsaavn_jax.scenes.procedural.layout import _Layout
from fsaavn_jax.scenes.procedural.navigability import grid_graph, rect_distance, _components

# Per room type: (piece kind, probability, how many at most). Big pieces first: they need the space.
FURNISHING = {
    "living": [("lounge", 0.75, 1), ("sofa", 0.9, 1), ("tv_unit", 0.7, 1), ("armchair", 0.6, 2),
               ("bookshelf", 0.5, 2), ("cabinet", 0.4, 1), ("dining_set", 0.3, 1), ("side_table", 0.4, 1),
               ("plant", 0.7, 2), ("rug", 0.5, 1), ("picture", 0.8, 3)],
    "kitchen": [("kitchen_run", 1.0, 2), ("island", 0.3, 1), ("dining_set", 0.35, 1), ("tall_cabinet", 0.3, 1),
                ("plant", 0.2, 1), ("picture", 0.3, 1)],
    "dining": [("dining_set", 1.0, 1), ("cabinet", 0.6, 2), ("plant", 0.5, 2), ("picture", 0.7, 2)],
    "bedroom": [("bed_set", 0.65, 1), ("bed", 1.0, 1), ("wardrobe", 0.8, 2), ("desk", 0.35, 1),
                ("cabinet", 0.5, 1), ("armchair", 0.3, 1), ("plant", 0.3, 1), ("rug", 0.3, 1), ("picture", 0.6, 2)],
    "bathroom": [("bathtub", 0.55, 1), ("shower", 0.5, 1), ("toilet", 1.0, 1), ("vanity", 1.0, 1),
                 ("washer", 0.2, 1)],
    "study": [("desk", 1.0, 1), ("bookshelf", 0.8, 2), ("armchair", 0.4, 1), ("cabinet", 0.4, 1),
              ("plant", 0.5, 1), ("picture", 0.5, 2)],
    "office": [("office_pod", 0.9, 3), ("office_desk", 0.9, 4), ("tall_cabinet", 0.6, 2), ("cabinet", 0.5, 2),
               ("bookshelf", 0.3, 1), ("plant", 0.7, 3), ("whiteboard", 0.5, 1), ("picture", 0.3, 1)],
    "meeting": [("meeting_table", 1.0, 1), ("whiteboard", 0.8, 1), ("tv_unit", 0.3, 1), ("cabinet", 0.4, 1),
                ("plant", 0.5, 2)],
    "corridor": [("cabinet", 0.25, 1), ("plant", 0.4, 2), ("picture", 0.7, 3)],
    "hall": [("cabinet", 0.5, 1), ("wardrobe", 0.3, 1), ("plant", 0.3, 1), ("picture", 0.5, 1)],
    "lobby": [("sofa", 0.7, 2), ("armchair", 0.7, 3), ("cabinet", 0.7, 1), ("plant", 0.8, 3), ("rug", 0.4, 1),
              ("picture", 0.6, 2)],
    "storage": [("tall_cabinet", 0.8, 2), ("washer", 0.6, 1), ("cabinet", 0.5, 1)],
}
# A piece is skipped when the one named here was placed in the room before it (a lounge already has
# its sofa, a bed set its bed, a bathroom with a tub needs no shower).
EXCLUSIVE = {"sofa": "lounge", "bed": "bed_set", "shower": "bathtub"}
# A smaller variant tried where a piece does not fit: a kitchen without wall units, a narrower bed.
FALLBACK = {"kitchen_run": "kitchen_counter", "bed_set": "bed", "dining_set": "bistro_set", "lounge": "sofa",
            "office_pod": "office_desk"}
# Replica's scans are densely furnished; MP3D houses somewhat less per square metre of graph.
FILL = {"replica": 1.0, "mp3d": 0.85}


def _room_materials(rtype: str, kind: str, rng):
    """(wall, floor, ceiling) material names and colours for a room of ``rtype`` in a ``kind`` building."""
    def pick(options):
        names, probs = zip(*options)
        return names[int(rng.choice(len(names), p=np.array(probs) / sum(probs)))]

    work = kind in ("office",) or rtype in ("office", "meeting")
    if rtype == "bathroom":
        wall = pick([("ceramic_tiles", 0.8), ("painted_brick", 0.2)])
        floor = "floor_tiles"
    elif rtype == "kitchen":
        wall = pick([("painted_brick", 0.5), ("plasterboard", 0.3), ("ceramic_tiles", 0.2)])
        floor = pick([("floor_tiles", 0.6), ("wood_floor", 0.25), ("linoleum", 0.15)])
    elif work:
        wall = pick([("plasterboard", 0.85), ("wooden_lining", 0.15)])
        floor = pick([("carpet_tiles", 0.7), ("linoleum", 0.3)])
    elif rtype == "lobby":
        wall = pick([("painted_brick", 0.6), ("wooden_lining", 0.4)])
        floor = "floor_tiles"
    elif rtype == "storage":
        wall, floor = "painted_brick", "linoleum"
    elif kind == "hotel" and rtype in ("corridor", "bedroom", "hall"):
        wall = pick([("plasterboard", 0.7), ("wooden_lining", 0.3)])
        floor = "carpet"
    else:
        wall = pick([("plasterboard", 0.5), ("painted_brick", 0.4), ("wooden_lining", 0.1)])
        floor = pick([("wood_floor", 0.6), ("carpet", 0.3 if rtype == "bedroom" else 0.15),
                      ("floor_tiles", 0.1)])
    ceiling = "acoustic_tiles" if work and rng.random() < 0.8 else "ceiling_plasterboard"
    if wall == "ceramic_tiles":
        wall_rgb = WALL_TILES[int(rng.integers(len(WALL_TILES)))]
    elif wall == "wooden_lining":
        wall_rgb = FLOOR_RGB["wood_floor"][int(rng.integers(3))]
    else:
        wall_rgb = PAINTS[int(rng.integers(len(PAINTS)))]
    floor_rgb = FLOOR_RGB[floor][int(rng.integers(len(FLOOR_RGB[floor])))]
    ceil_rgb = CEILING_RGB[int(rng.integers(len(CEILING_RGB)))]
    return (MAT[wall], MAT[floor], MAT[ceiling]), (wall_rgb, floor_rgb, ceil_rgb)


def _intervals_minus(lo: float, hi: float, holes) -> list[tuple[float, float]]:
    """[lo, hi] with the intervals ``holes`` removed."""
    pieces = [(lo, hi)]
    for a, b in holes:
        nxt = []
        for p, q in pieces:
            if b <= p or a >= q:
                nxt.append((p, q))
                continue
            if a > p:
                nxt.append((p, a))
            if b < q:
                nxt.append((b, q))
        pieces = nxt
    return [(p, q) for p, q in pieces if q - p > 1e-6]


def _opening_interval(op, g: float) -> tuple[int, float, float, float]:
    """(axis, line coordinate, start, end) in metres of a layout opening."""
    ax, line, k0, k1, full = op
    coord = (line + 0.5) * g
    if full:
        # Open plan: keep 0.3 m wall stubs at the ends, like a wide archway.
        return ax, coord, (k0 - 0.5) * g + 0.3, (k1 - 0.5) * g - 0.3
    centre = k0 * g
    return ax, coord, centre - DOOR_WIDTH / 2, centre + DOOR_WIDTH / 2


def _wall_runs(grid: np.ndarray):
    """Maximal straight wall runs: (axis, line, k_start, k_end) where the cell ids differ across the
    line (axis 0: between cells (line, k) and (line+1, k), for line in -1..X-1)."""
    pad = np.pad(grid, 1, constant_values=-1)
    runs = []
    for ax in (0, 1):
        p = pad if ax == 0 else pad.T
        diff = p[:-1, 1:-1] != p[1:, 1:-1]  # [X+1, Y]: line index L = row - 1
        for row in range(diff.shape[0]):
            ks = np.flatnonzero(diff[row])
            if ks.size == 0:
                continue
            breaks = np.flatnonzero(np.diff(ks) > 1)
            starts = np.concatenate([[ks[0]], ks[breaks + 1]])
            ends = np.concatenate([ks[breaks], [ks[-1]]])
            for s, e in zip(starts, ends):
                runs.append((ax, row - 1, int(s), int(e)))
    return runs


class _Boxes:
    """Accumulates boxes for a FloorPlan."""

    def __init__(self):
        self.lo, self.hi, self.kind, self.mat, self.rgb, self.blocks, self.piece = [], [], [], [], [], [], []

    def add(self, lo, hi, kind, mat=-1, rgb=(0, 0, 0), blocks=True, piece=-1):
        self.lo.append(lo)
        self.hi.append(hi)
        self.kind.append(BK[kind])
        self.mat.append(mat)
        self.rgb.append(rgb)
        self.blocks.append(blocks)
        self.piece.append(piece)

    def __len__(self):
        return len(self.lo)


def _structure(lay: _Layout, ceiling: float, rng, boxes: _Boxes, windows_on: bool = True):
    """Walls (with the openings cut out), lintels and windows. Returns openings f32[D,5], rooms i32[D,2]
    and the window zones [(axis, line, start, end, sill)]."""
    g, t = lay.g, WALL_THICKNESS
    ops = [_opening_interval(o, g) for o in lay.openings]
    tops = [ceiling if o[4] and rng.random() < 0.5 else (ceiling - 0.25 if o[4] else DOOR_HEIGHT) for o in lay.openings]
    for ax, line, k0, k1 in _wall_runs(lay.grid):
        coord = (line + 0.5) * g
        lo, hi = (k0 - 0.5) * g - t / 2, (k1 + 0.5) * g + t / 2
        holes = [(a, b) for (oax, oc, a, b) in ops if oax == ax and abs(oc - coord) < 1e-6]
        for a, b in _intervals_minus(lo, hi, holes):
            if ax == 0:
                boxes.add((coord - t / 2, a, 0.0), (coord + t / 2, b, ceiling), "wall")
            else:
                boxes.add((a, coord - t / 2, 0.0), (b, coord + t / 2, ceiling), "wall")
    rooms = []
    for (ax, coord, a, b), top, op in zip(ops, tops, lay.openings):
        if top < ceiling:
            if ax == 0:
                boxes.add((coord - t / 2, a, top), (coord + t / 2, b, ceiling), "lintel", blocks=False)
            else:
                boxes.add((a, coord - t / 2, top), (b, coord + t / 2, ceiling), "lintel", blocks=False)
        oax, line, k0 = op[0], op[1], op[2]
        ca = (line, k0) if oax == 0 else (k0, line)
        cb = (line + 1, k0) if oax == 0 else (k0, line + 1)
        rooms.append((lay.grid[ca], lay.grid[cb]))
    # Windows on exterior walls: 0-2 per room, none in corridors and storage.
    windows = []
    ext = [r for r in _wall_runs(lay.grid)]
    pad = np.pad(lay.grid, 1, constant_values=-1)
    by_room: dict[int, list] = {}
    for ax, line, k0, k1 in ext:
        # Split each run into stretches facing one room across the outside.
        for k in range(k0, k1 + 1):
            a = pad[line + 1, k + 1] if ax == 0 else pad[k + 1, line + 1]
            b = pad[line + 2, k + 1] if ax == 0 else pad[k + 1, line + 2]
            if (a < 0) == (b < 0):
                continue
            room = int(max(a, b))
            by_room.setdefault(room, []).append((ax, line, k))
    for room, segs in sorted(by_room.items()):
        if not windows_on or ROOM_TYPES[lay.types[room]] in ("corridor", "storage"):
            continue
        runs = {}
        for ax, line, k in segs:
            runs.setdefault((ax, line), []).append(k)
        cand = []
        for (ax, line), ks in runs.items():
            ks = sorted(ks)
            start = ks[0]
            for p, q in zip(ks, ks[1:] + [None]):
                if q != p + 1:
                    if (p - start + 1) * g >= 1.5:
                        cand.append((ax, line, start, p))
                    start = q
        rng.shuffle(cand)
        nwin = int(rng.integers(1, 3)) if ROOM_TYPES[lay.types[room]] != "bathroom" else 1
        for ax, line, k0, k1 in cand[:nwin]:
            coord = (line + 0.5) * g
            length = (k1 - k0 + 1) * g
            ww = min(length - 0.6, rng.uniform(0.9, 2.0))
            start = (k0 - 0.5) * g + 0.3 + rng.random() * max(0.0, length - 0.6 - ww)
            rtype = ROOM_TYPES[lay.types[room]]
            # Bathroom windows sit high; kitchen sills clear the 0.9 m worktop.
            sill = {"bathroom": rng.uniform(1.3, 1.5), "kitchen": rng.uniform(1.0, 1.15)}.get(rtype, rng.uniform(0.8, 1.0))
            top = min(ceiling - 0.2, rng.uniform(2.0, 2.2))
            e = t / 2 + 0.005  # 5 mm proud of both faces, so the glass is what the camera sees
            if ax == 0:
                boxes.add((coord - e, start, sill), (coord + e, start + ww, top), "window",
                          MAT["glass_window"], (200, 220, 236), blocks=False)
            else:
                boxes.add((start, coord - e, sill), (start + ww, coord + e, top), "window",
                          MAT["glass_window"], (200, 220, 236), blocks=False)
            windows.append((ax, coord, start, start + ww, sill, top))
    openings = np.array([(ax, c, a, b, top) for (ax, c, a, b), top in zip(ops, tops)], dtype=np.float32).reshape(-1, 5)
    return openings, np.array(rooms, dtype=np.int32).reshape(-1, 2), windows


def _piece_boxes(piece: Piece, side: int, origin: np.ndarray):
    """World boxes [(lo, hi, part)] of a piece whose back lies on a wall facing away from ``side``.

    ``side`` is the heading (0 east, 1 north, 2 west, 3 south) of the wall's outward normal n; the
    piece's u axis runs along t = n rotated by +90 degrees and its v axis along -n, from ``origin``.
    """
    n = HEADING_STEPS[side].astype(np.float64)
    tvec = np.array([-n[1], n[0]])
    out = []
    for p in piece.parts:
        c0 = origin + p.u0 * tvec - p.v0 * n
        c1 = origin + p.u1 * tvec - p.v1 * n
        lo = np.minimum(c0, c1)
        hi = np.maximum(c0, c1)
        out.append(((lo[0], lo[1], p.z0), (hi[0], hi[1], p.z1), p))
    return out


class _RoomFurnisher:
    """Places pieces in one room, keeping doors clear and the room's free nodes connected."""

    RES = 0.05  # metres per pixel of the interior mask

    def __init__(self, lay, room, wall_rects, door_zones, window_zones, door_cells, body_radius):
        self.lay, self.room, self.g = lay, room, lay.g
        g, t = self.g, WALL_THICKNESS
        ii, jj = np.nonzero(lay.grid == room)
        self.cells = np.stack([ii, jj], axis=1)
        self.x0, self.y0 = ii.min() * g - g / 2, jj.min() * g - g / 2
        nxp = int(round((ii.max() - ii.min() + 1) * g / self.RES))
        nyp = int(round((jj.max() - jj.min() + 1) * g / self.RES))
        xs = self.x0 + (np.arange(nxp) + 0.5) * self.RES
        ys = self.y0 + (np.arange(nyp) + 0.5) * self.RES
        # Interior: inside the room's cells and clear of the wall half-thickness.
        pts = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
        inside = lay.grid[np.clip(np.floor(pts[..., 0] / g + 0.5).astype(int), 0, lay.grid.shape[0] - 1),
                          np.clip(np.floor(pts[..., 1] / g + 0.5).astype(int), 0, lay.grid.shape[1] - 1)] == room
        near = [r for r in wall_rects if r[1] >= self.x0 - g and r[0] <= self.x0 + nxp * self.RES + g
                and r[3] >= self.y0 - g and r[2] <= self.y0 + nyp * self.RES + g]
        self.walls = np.array(near, dtype=np.float64).reshape(-1, 4)
        for r in self.walls:
            sx = (xs >= r[0]) & (xs <= r[1])
            sy = (ys >= r[2]) & (ys <= r[3])
            inside[np.ix_(sx, sy)] = False
        self.inside = inside
        self.door_zones = door_zones
        self.window_zones = window_zones
        self.body_radius = body_radius
        self.placed: list[tuple] = []  # (lo, hi, part)
        self.blocking = np.zeros((0, 4))
        # Door cells that are free in the bare room (all of them, unless the geometry is very tight).
        cells, _ = grid_graph(np.where(lay.grid == room, 0, -1), self.g, self.walls, body_radius)
        free = {tuple(c) for c in cells}
        self.door_cells = [c for c in door_cells if tuple(c) in free]
        # Wall runs of this room, from its own side: (side, face coordinate, start, end).
        self.runs = self._room_runs(t)

    def _room_runs(self, t):
        g, grid, room = self.g, self.lay.grid, self.room
        pad = np.pad(grid, 1, constant_values=-2)
        runs = []
        for side, (di, dj) in enumerate(((1, 0), (0, 1), (-1, 0), (0, -1))):
            segs = {}
            for i, j in self.cells:
                if pad[i + 1 + di, j + 1 + dj] != room:
                    if di:
                        segs.setdefault(i, []).append(j)
                    else:
                        segs.setdefault(j, []).append(i)
            for line, ks in segs.items():
                ks = sorted(ks)
                start = ks[0]
                for p, q in zip(ks, ks[1:] + [None]):
                    if q != p + 1:
                        face = (line + 0.5 * (di + dj)) * g - (di + dj) * t / 2
                        runs.append((side, face, (start - 0.5) * g + t / 2, (p + 0.5) * g - t / 2))
                        start = q
        return runs

    def _inside(self, lo, hi) -> bool:
        i0 = int(np.floor((lo[0] - self.x0) / self.RES + 0.5))
        i1 = int(np.ceil((hi[0] - self.x0) / self.RES - 0.5))
        j0 = int(np.floor((lo[1] - self.y0) / self.RES + 0.5))
        j1 = int(np.ceil((hi[1] - self.y0) / self.RES - 0.5))
        i1, j1 = max(i1, i0 + 1), max(j1, j0 + 1)  # thin parts (mirrors, screens) test one pixel
        if i0 < 0 or j0 < 0 or i1 > self.inside.shape[0] or j1 > self.inside.shape[1]:
            return False
        return bool(self.inside[i0:i1, j0:j1].all())

    def _navigable(self, extra: np.ndarray) -> bool:
        rects = np.concatenate([self.walls, self.blocking, extra], axis=0)
        sub = np.where(self.lay.grid == self.room, 0, -1)
        cells, edges = grid_graph(sub, self.g, rects, self.body_radius)
        if cells.shape[0] == 0:
            return False
        index = {tuple(c): k for k, c in enumerate(cells)}
        doors = [index.get(tuple(c)) for c in self.door_cells]
        if any(d is None for d in doors):
            return False
        labels = _components(cells.shape[0], edges)
        main = labels[doors[0]] if doors else np.argmax(np.bincount(labels))
        if any(labels[d] != main for d in doors):
            return False
        # Small pockets cut off by furniture are tolerated (they leave the graph), large ones are not.
        return (labels == main).sum() >= 0.8 * cells.shape[0]

    def try_place(self, piece: Piece, rng, attempts: int = 30) -> list | None:
        for _ in range(attempts):
            if piece.placement == "free":
                # Any orientation, anywhere its footprint fits in the room's bounding box.
                side = int(rng.integers(4))
                rel = _piece_boxes(piece, side, np.zeros(2))
                fmin = np.min([lo[:2] for lo, _, _ in rel], axis=0)
                fmax = np.max([hi[:2] for _, hi, _ in rel], axis=0)
                lo_b = np.array([self.x0, self.y0]) + WALL_THICKNESS / 2 - fmin
                hi_b = np.array([self.x0, self.y0]) + np.array(self.inside.shape) * self.RES - WALL_THICKNESS / 2 - fmax
                if np.any(hi_b < lo_b):
                    continue
                origin = lo_b + rng.random(2) * (hi_b - lo_b)
            else:
                if not self.runs:
                    return None
                side, face, a, b = self.runs[int(rng.integers(len(self.runs)))]
                if b - a < piece.width:
                    continue
                s = rng.uniform(a, b - piece.width)
                # origin on the face; u runs along t = rot90(n), which points to +y for east walls.
                tvec = [(0, 1), (-1, 0), (0, -1), (1, 0)][side]
                along = s if (tvec[0] + tvec[1]) > 0 else b - (s - a)
                origin = np.array([face, along]) if side in (0, 2) else np.array([along, face])
                origin = origin.astype(np.float64)
            boxes = _piece_boxes(piece, side, origin)
            if self._valid(piece, boxes):
                self.placed += boxes
                blk = [_rect(lo, hi) for lo, hi, p in boxes if _blocks(p.z0, p.z1)]
                if blk:
                    self.blocking = np.concatenate([self.blocking, np.array(blk)], axis=0)
                return boxes
        return None

    def _valid(self, piece: Piece, boxes) -> bool:
        decor = piece.placement == "decor"
        rug = piece.kind == "rug"
        for lo, hi, p in boxes:
            if not self._inside(lo, hi) and not decor:
                return False
            r = _rect(lo, hi)
            for qlo, qhi, q in self.placed:
                if rect_distance(r, _rect(qlo, qhi)) >= 0.02:
                    continue
                qrug = q.z1 <= STEP_HEIGHT
                if rug or qrug:
                    if rug and qrug:
                        return False
                    continue  # rugs lie under furniture
                if lo[2] < qhi[2] and qlo[2] < hi[2]:
                    return False
            if decor:
                # Pictures keep clear of openings and windows, on the wall only.
                for (ax, c, a, b) in [z[:4] for z in self.window_zones] + self.door_zones:
                    if _zone_hit(r, ax, c, a, b, 0.3):
                        return False
                continue
            if _blocks(p.z0, p.z1):
                for ax, c, a, b in self.door_zones:
                    if _zone_hit(r, ax, c, a - 0.15, b + 0.15, max(0.8, self.g)):
                        return False
            for ax, c, a, b, sill, top in self.window_zones:
                # Low pieces (beds, sofas, desks, worktops) may stand under a window, not tall ones.
                if hi[2] > sill + 0.3 and lo[2] < top and _zone_hit(r, ax, c, a, b, 0.35):
                    return False
        if decor or rug:
            return True
        extra = np.array([_rect(lo, hi) for lo, hi, p in boxes if _blocks(p.z0, p.z1)]).reshape(-1, 4)
        return self._navigable(extra)


def _rect(lo, hi):
    return np.array([lo[0], hi[0], lo[1], hi[1]], dtype=np.float64)


def _area_overlap(a, b) -> float:
    return max(0.0, min(a[1], b[1]) - max(a[0], b[0])) * max(0.0, min(a[3], b[3]) - max(a[2], b[2]))


def _blocks(z0: float, z1: float) -> bool:
    return z0 < AGENT_HEIGHT and z1 > STEP_HEIGHT


def _zone_hit(r, ax, c, a, b, depth) -> bool:
    """Whether rect r meets the zone within ``depth`` of the wall line (axis ax at c) over [a, b]."""
    zone = np.array([c - depth, c + depth, a, b]) if ax == 0 else np.array([a, b, c - depth, c + depth])
    return _area_overlap(r, zone) > 1e-6


def _door_cells(lay: _Layout, room: int, openings: np.ndarray) -> list[tuple[int, int]]:
    """Cells of ``room`` that sit right in front of one of its openings."""
    g = lay.g
    out = []
    for ax, c, a, b, _ in openings:
        line = int(round(c / g - 0.5))
        ks = [k for k in range(int(np.floor(a / g)), int(np.ceil(b / g)) + 1) if a - 1e-6 <= k * g <= b + 1e-6]
        for k in ks:
            for cell in ((line, k), (line + 1, k)) if ax == 0 else ((k, line), (k, line + 1)):
                if 0 <= cell[0] < lay.grid.shape[0] and 0 <= cell[1] < lay.grid.shape[1] and lay.grid[cell] == room:
                    out.append(cell)
    return out


def _furnish(lay: _Layout, family: str, kind: str, ceiling: float, openings, windows, boxes: _Boxes, rng):
    """Furniture for every room; appends boxes and returns (piece_kind, piece_room) lists."""
    wall_rects = [(lo[0], hi[0], lo[1], hi[1]) for lo, hi, k in zip(boxes.lo, boxes.hi, boxes.kind) if k == BK["wall"]]
    door_zones = [(int(o[0]), float(o[1]), float(o[2]), float(o[3])) for o in openings]
    piece_kind, piece_room = [], []
    for room, rt in enumerate(lay.types):
        rtype = ROOM_TYPES[rt]
        area = float((lay.grid == room).sum()) * lay.g ** 2
        f = _RoomFurnisher(lay, room, wall_rects, door_zones, windows, _door_cells(lay, room, openings), BODY_RADIUS)
        placed_kinds = set()
        for name, prob, most in FURNISHING[rtype]:
            if EXCLUSIVE.get(name) in placed_kinds:
                continue
            # Large rooms get more of the repeatable pieces (office desks, plants, pictures).
            count = most if area < 30 else most + int(area // 30)
            for _ in range(count):
                # Essential pieces (a bed in a bedroom, a toilet in a bathroom) are always tried.
                if prob < 1.0 and rng.random() >= prob * FILL[family]:
                    break
                piece = make_piece(name, rng)
                placed = f.try_place(piece, rng)
                if placed is None and name in FALLBACK:
                    name = FALLBACK[name]
                    for _ in range(3):  # a few fresh draws of the smaller variant
                        piece = make_piece(name, rng)
                        placed = f.try_place(piece, rng)
                        if placed is not None:
                            break
                if placed is None:
                    break
                placed_kinds.add(name)
                pid = len(piece_kind)
                piece_kind.append(PIECE_KINDS.index(name))
                piece_room.append(room)
                bkind = "decor" if piece.placement == "decor" else "furniture"
                for lo, hi, p in placed:
                    hi = (hi[0], hi[1], min(hi[2], ceiling - 0.01))
                    boxes.add(lo, hi, bkind, p.material, p.rgb, blocks=bkind == "furniture" and _blocks(p.z0, p.z1),
                              piece=pid)
    return piece_kind, piece_room
