"""Egocentric depth and RGB views of a floor plan, by vectorised numpy ray casting, and a top-down map.

The camera is SoundSpaces' (habitat's default sensor): at the node, 1.25 m above the floor, level
(no pitch), looking along the heading, with a 90 degree horizontal field of view on a square image, so
the vertical field of view is 90 degrees too. Pixel (r, c) of an S x S image looks along
``forward + x_c * right + y_c * up`` with ``x_c = (2 (c + 0.5) / S - 1) tan(45)`` and
``y_c = (1 - 2 (r + 0.5) / S) tan(45)``: row 0 is the top, column 0 the left.

Depth is **z-depth**, the distance along the optical axis (to the image plane), not the length of
the ray. That is what habitat-sim's depth sensor returns (habitat renders a pinhole z-buffer; see
erikwijmans in facebookresearch/Replica-Dataset#64: "distance to the image plane ... just the z
component of the point, not ||(x, y, z)||"). SoundSpaces then clips at 10 m and divides by 10
(``MAX_DEPTH 10, NORMALIZE_DEPTH True``), so values lie in [0, 1]. A flat wall d metres ahead reads
d / 10 in every column.

Why the casting is cheap: with a level camera, every pixel of one image column lies in one vertical
plane. Parametrising the column's horizontal ray by the unnormalised direction ``forward + x_c *
right``, its parameter *is* the z-depth, and the ray's height at depth t is ``1.25 + y_c * t``. So a
2D slab test per (column, box) gives where the column enters and leaves each box's footprint, and the
rows only decide whether the ray passes over, through or under the box there: a side face at the
entry, the top face (furniture below the camera shows its top), or the bottom face (lintels, wall
cabinets). Full-height walls are the nearest occluder of a whole column, so only lower boxes in
front of the nearest wall are tested per row.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from fsaavn_jax.conventions import HEADING_STEPS
from fsaavn_jax.scenes.materials import TEX, TEXTURE
from fsaavn_jax.scenes.procedural import FloorPlan

HFOV_DEG = 90.0  # SoundSpaces / habitat HFOV
CAMERA_HEIGHT = 1.25  # metres above the floor, habitat's default sensor position
MAX_DEPTH = 10.0  # metres; SoundSpaces clips and normalises depth by 10 m
HEADING_DIRS = HEADING_STEPS.astype(np.float64)  # f64[4,2] unit (x, y) vectors of the headings

# Surface codes in the packed hit (2 bits): a side face crossing x, a side face crossing y, top, bottom.
FACE_X, FACE_Y, FACE_TOP, FACE_BOTTOM = 0, 1, 2, 3
# Pixel surfaces.
SURF_FLOOR, SURF_CEILING, SURF_BOX = 0, 1, 2
LIGHT = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
EXTERIOR_RGB = np.array([150.0, 150.0, 150.0])


def pixel_tangents(image_size: int, hfov_deg: float = HFOV_DEG) -> tuple[np.ndarray, np.ndarray]:
    """(x_c f64[S] per column, y_c f64[S] per row) image-plane coordinates at unit z-depth."""
    s = image_size
    tan = np.tan(np.radians(hfov_deg) / 2)
    x = (2 * (np.arange(s) + 0.5) / s - 1) * tan
    y = (1 - 2 * (np.arange(s) + 0.5) / s) * tan
    return x, y


def _u32_hash(*ints) -> np.ndarray:
    """Integer hash of integer arrays to floats in [0, 1): platform-exact, unlike sin-based hashes."""
    h = np.uint32(2166136261)
    with np.errstate(over="ignore"):
        for k, a in enumerate(ints):
            a = np.asarray(a).astype(np.int64).astype(np.uint32)
            h = (h ^ (a * np.uint32(0x9E3779B1 + 2 * k))) * np.uint32(16777619)
            h = h ^ (h >> np.uint32(15))
            h = h * np.uint32(0x2C1B3C6D)
            h = h ^ (h >> np.uint32(12))
    return (h >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)


BOOK_RGB = np.array([[150, 40, 40], [40, 70, 120], [60, 110, 70], [200, 170, 90], [90, 60, 110],
                     [220, 220, 210], [30, 30, 35], [180, 100, 50], [70, 130, 150]], dtype=np.float32)
ART_RGB = np.array([[210, 120, 60], [60, 90, 150], [230, 200, 120], [90, 140, 100], [170, 60, 70],
                    [240, 236, 226], [40, 50, 70], [120, 170, 200]], dtype=np.float32)


class _Surface(NamedTuple):
    """The hit points of one texture and what its pattern reads (see ``_texture``); ``col`` f32[M,3]
    and ``fac`` f32[M] are the colours and brightness factors of all M points, written in place."""

    i: np.ndarray  # i64[K] the points with this texture
    u: np.ndarray  # f32[K] their surface coordinates
    v: np.ndarray
    z: np.ndarray  # f32[M] (all points)
    horizontal: np.ndarray
    fx: np.ndarray
    box: np.ndarray
    tables: Any
    col: np.ndarray
    fac: np.ndarray

    def extent(self):
        """(u0, u1, v0, v1) of each point's box face, in the face's surface coordinates."""
        i = self.i
        lo, hi = self.tables.lo32[self.box[i]], self.tables.hi32[self.box[i]]
        ax = np.where(self.fx[i], 1, 0)
        r = np.arange(i.size)
        return lo[r, ax], hi[r, ax], lo[:, 2], hi[:, 2]


def _pattern_paint(s: _Surface) -> None:
    i = s.i
    s.fac[i] = 0.985 + 0.03 * _u32_hash(np.floor(s.u / 0.9), np.floor(s.v / 0.9))
    # Baseboard: a 9 cm strip at the foot of every painted wall.
    bb = i[~s.horizontal[i] & (s.z[i] < 0.09)]
    s.col[bb] = np.minimum(s.col[bb] * 0.75 + 60, 250)


def _pattern_tile(s: _Surface) -> None:
    i = s.i
    size = np.where(s.horizontal[i], 0.45, 0.3).astype(np.float32)
    fu, fv = (s.u / size) % 1.0, (s.v / size) % 1.0
    grout = (np.minimum(fu, 1 - fu) < 0.025) | (np.minimum(fv, 1 - fv) < 0.025)
    f = 0.96 + 0.08 * _u32_hash(np.floor(s.u / size), np.floor(s.v / size), 7)
    s.fac[i] = np.where(grout, 0.72, f)


def _pattern_planks(s: _Surface) -> None:
    i = s.i
    # Boards 0.18 m wide along x on floors (vertical on wall lining), 1.2 m long, staggered.
    hz = s.horizontal[i]
    across = np.where(hz, s.v, s.u)
    along = np.where(hz, s.u, s.v)
    board = np.floor(across / 0.18)
    shift = _u32_hash(board, 3)
    seg = np.floor(along / 1.2 + shift)
    gap = ((across / 0.18) % 1.0 < 0.06) | (((along / 1.2 + shift) % 1.0) < 0.008)
    grain = 0.96 + 0.04 * np.sin(along * 23.0 + 5 * _u32_hash(board, seg, 1))
    s.fac[i] = np.where(gap, 0.68, (0.84 + 0.3 * _u32_hash(board, seg)) * grain)


def _pattern_carpet(s: _Surface) -> None:
    i = s.i
    s.fac[i] = 0.9 + 0.2 * _u32_hash(np.floor(s.u / 0.03), np.floor(s.v / 0.03), 11)


def _pattern_wood(s: _Surface) -> None:
    i = s.i
    # Fine straight grain with a slow wobble, and a per-piece tone.
    grain = np.sin(s.u * 60.0 + 0.8 * np.sin(s.v * 4.0 + s.u * 2.0)) * 0.5 + 0.5
    s.fac[i] = (0.94 + 0.06 * grain) * (0.95 + 0.1 * _u32_hash(s.box[i], 13))


def _pattern_fabric(s: _Surface) -> None:
    i = s.i
    s.fac[i] = 0.93 + 0.1 * _u32_hash(np.floor(s.u / 0.015), np.floor(s.v / 0.015), 5)


def _pattern_ceiling_tile(s: _Surface) -> None:
    i = s.i
    fu, fv = (s.u / 0.6) % 1.0, (s.v / 0.6) % 1.0
    line = (np.minimum(fu, 1 - fu) < 0.035) | (np.minimum(fv, 1 - fv) < 0.035)
    s.fac[i] = np.where(line, 0.8, 0.97 + 0.05 * _u32_hash(np.floor(s.u / 0.05), np.floor(s.v / 0.05)))


def _pattern_foliage(s: _Surface) -> None:
    i = s.i
    s.fac[i] = 0.55 + 0.75 * _u32_hash(np.floor(s.u / 0.06), np.floor(s.v / 0.06), np.floor(s.z[i] / 0.06))


def _pattern_glass(s: _Surface) -> None:
    i = s.i
    u0, u1, v0, v1 = s.extent()
    du = np.minimum(s.u - u0, u1 - s.u)
    dv = np.minimum(s.v - v0, v1 - s.v)
    frame = (du < 0.05) | (dv < 0.05) | (np.abs(s.u - (u0 + u1) / 2) < 0.025)
    sfrac = np.clip((s.v - v0) / np.maximum(v1 - v0, 1e-3), 0, 1)[:, None]
    sky = np.array([222, 234, 246], np.float32) * (1 - sfrac) + np.array([150, 190, 236], np.float32) * sfrac
    trees = sfrac < (0.3 + 0.1 * np.sin(s.u * 9.0))[:, None]
    sky = np.where(trees, np.array([104, 136, 96], np.float32) * (0.85 + 0.3 * sfrac), sky)
    s.col[i] = np.where(frame[:, None], np.array([236, 236, 232], np.float32), sky)


def _pattern_screen(s: _Surface) -> None:
    i = s.i
    _, _, v0, v1 = s.extent()
    gr = np.clip((s.v - v0) / np.maximum(v1 - v0, 1e-3), 0, 1)
    s.col[i] = np.array([22, 24, 28], np.float32) + (28 * gr)[:, None]


def _pattern_books(s: _Surface) -> None:
    i = s.i
    _, _, v0, _ = s.extent()
    item = s.box[i]
    rel = s.v - v0
    shelf = np.floor(rel / 0.36)
    fz = rel - shelf * 0.36
    book = np.floor(s.u / 0.035 + _u32_hash(shelf, item) * 3)
    hb = _u32_hash(book, shelf, item)
    tall = 0.05 + 0.28 * (0.65 + 0.35 * _u32_hash(book, shelf, 2))
    rgb = BOOK_RGB[(hb * len(BOOK_RGB)).astype(np.int64) % len(BOOK_RGB)]
    rgb = rgb * (0.8 + 0.25 * _u32_hash(book, 9))[:, None]
    s.col[i] = np.where((fz < 0.035)[:, None], s.col[i],
                        np.where((fz > tall)[:, None], np.array([46, 40, 34], np.float32), rgb))


def _pattern_art(s: _Surface) -> None:
    i = s.i
    u0, u1, v0, v1 = s.extent()
    du = np.minimum(s.u - u0, u1 - s.u)
    dv = np.minimum(s.v - v0, v1 - s.v)
    frame = ((du < 0.035) | (dv < 0.035))[:, None]
    mat = ((du < 0.08) | (dv < 0.08))[:, None]
    cu = np.floor((s.u - u0) / np.maximum(u1 - u0, 1e-3) * 3)
    cv = np.floor((s.v - v0) / np.maximum(v1 - v0, 1e-3) * 2)
    pick = (_u32_hash(cu, cv, s.box[i]) * len(ART_RGB)).astype(np.int64) % len(ART_RGB)
    s.col[i] = np.where(frame, np.array([40, 34, 30], np.float32),
                      np.where(mat, np.array([240, 238, 232], np.float32), ART_RGB[pick]))


_PATTERNS = {"paint": _pattern_paint, "tile": _pattern_tile, "planks": _pattern_planks, "carpet": _pattern_carpet, "wood": _pattern_wood, "fabric": _pattern_fabric, "ceiling_tile": _pattern_ceiling_tile, "foliage": _pattern_foliage, "glass": _pattern_glass, "screen": _pattern_screen, "books": _pattern_books, "art": _pattern_art}


def _texture(tex, base, u, v, z, horizontal, fx, box, tables):
    """f32[M,3] surface colours before lighting: each texture's pattern (``_PATTERNS``) on its points.

    Args:
      tex: i32[M] texture ids (``materials.TEXTURES``); base: f32[M,3] material colours.
      u, v: f32[M] surface coordinates in metres (horizontal faces: x, y; vertical faces: the
        horizontal coordinate along the face and z).
      z: f32[M] height of the point.
      horizontal: bool[M] the face is a floor, ceiling, top or bottom; fx: bool[M] it faces +-x.
      box: i64[M] the box hit (any value for floors and ceilings): windows, books and pictures are
        drawn relative to their box, and two pictures differ.
      tables: the plan's ``_PlanTables``.
    """
    col = base.astype(np.float32, copy=True)
    fac = np.ones(u.shape, np.float32)
    for name, pattern in _PATTERNS.items():
        i = np.flatnonzero(tex == TEX[name])
        if i.size:
            pattern(_Surface(i, u[i], v[i], z, horizontal, fx, box, tables, col, fac))
    return col * fac[:, None]


class _PlanTables:
    """Per-plan lookups used for every pixel: surfaces, rooms and their centres, box bounds.

    Every pixel's surface is one row of the surface tables: the floor, ceiling or wall paint of a
    room (3R rows), a box's own material (B rows), or the outside (1 row).
    """

    def __init__(self, plan: FloorPlan):
        self.plan = plan
        self.lo = plan.box_lo.astype(np.float64)
        self.hi = plan.box_hi.astype(np.float64)
        self.lo32 = plan.box_lo.astype(np.float32)
        self.hi32 = plan.box_hi.astype(np.float32)
        self.full = (self.lo[:, 2] <= 1e-6) & (self.hi[:, 2] >= plan.ceiling_height - 1e-4)
        g = plan.grid_size
        r = max(plan.num_rooms, 1)
        self.num_rooms = r
        ii, jj = np.nonzero(plan.room_grid >= 0)
        ids = plan.room_grid[ii, jj]
        cnt = np.maximum(np.bincount(ids, minlength=r), 1)
        self.centre = np.stack([np.bincount(ids, ii * g, r) / cnt, np.bincount(ids, jj * g, r) / cnt],
                               axis=1).astype(np.float32)
        self.spread = (np.sqrt(cnt * g * g) / 2 + 0.5).astype(np.float32)  # about half the room's side
        pad = lambda a, n: np.concatenate([a, np.zeros((n - len(a),) + a.shape[1:], a.dtype)]) if len(a) < n else a
        rgb = [pad(plan.room_floor_rgb, r), pad(plan.room_ceiling_rgb, r), pad(plan.room_wall_rgb, r),
               plan.box_rgb.reshape(-1, 3), EXTERIOR_RGB[None].astype(np.uint8)]
        mats = [pad(plan.room_floor_material, r), pad(plan.room_ceiling_material, r),
                pad(plan.room_wall_material, r), np.maximum(plan.box_material, 0)]
        self.surf_rgb = np.concatenate(rgb).astype(np.float32)
        tex = TEXTURE[np.concatenate(mats).astype(np.int64)]
        self.surf_tex = np.concatenate([tex, [TEX["plain"]]]).astype(np.int32)
        self.box_is_wall = plan.box_material < 0


def _shade(tables: _PlanTables, surf, box, face, t, px, py, pz, dx, dy):
    """u8[M,3] colours of M pixels from their hit description (see ``_cast_columns``)."""
    plan = tables.plan
    r = tables.num_rooms
    isbox = surf == SURF_BOX
    fx = isbox & (face == FACE_X)
    fy = isbox & (face == FACE_Y)
    sx = -np.sign(dx).astype(np.float32)  # the face's normal, for side faces
    sy = -np.sign(dy).astype(np.float32)
    horizontal = ~(fx | fy)
    b = np.maximum(box, 0)
    wall_surface = isbox & tables.box_is_wall[b] if len(tables.box_is_wall) else isbox & False

    # The room a surface belongs to: the point itself for floors and ceilings, a step off the face
    # (into the room it faces) for walls, whose two sides belong to two rooms.
    qx = np.where(fx, px + 0.03 * sx, px)
    qy = np.where(fy, py + 0.03 * sy, py)
    room = plan.room_at(np.stack([qx, qy], axis=-1))
    inroom = room >= 0
    rsafe = np.maximum(room, 0)
    outside = ~inroom & ~(isbox & ~wall_surface)
    sid = np.select(
        [outside, surf == SURF_FLOOR, surf == SURF_CEILING, wall_surface],
        [3 * r + len(tables.box_is_wall), rsafe, r + rsafe, 2 * r + rsafe],
        default=3 * r + b,
    )
    base = tables.surf_rgb[sid]
    tex = tables.surf_tex[sid]
    # Lintel undersides and the jambs of doorways read as painted frames.
    tex = np.where(wall_surface & horizontal, TEX["plain"], tex)

    u = np.where(fx, py, px)
    v = np.where(horizontal, py, pz)
    col = _texture(tex, base, u, v, pz, horizontal, fx, b, tables)

    # Lighting: a fixed sky-like direction (surfaces of different orientation differ), a ceiling light
    # at each room's centre, a little distance fall-off, and contact darkening near the floor.
    lx, ly, lz = (float(c) for c in LIGHT)
    up = (surf == SURF_FLOOR) | (isbox & (face == FACE_TOP))
    lam = np.select(
        [up, fx, fy],
        [np.float32(0.62 + 0.38 * lz), 0.62 + 0.38 * np.maximum(sx * lx, 0), 0.62 + 0.38 * np.maximum(sy * ly, 0)],
        default=np.float32(0.93),  # ceilings and undersides: lit from the room
    ).astype(np.float32)
    d2 = ((px - tables.centre[rsafe, 0]) ** 2 + (py - tables.centre[rsafe, 1]) ** 2) / tables.spread[rsafe] ** 2
    room_light = np.where(inroom, 0.8 + 0.25 * np.exp(-d2), np.float32(0.85))
    near_floor = np.where(horizontal, np.float32(1.0), 0.82 + 0.18 * np.clip(pz / 0.35, 0, 1))
    fog = 0.78 + 0.22 / (1.0 + 0.035 * t)
    light = (lam * room_light * near_floor * fog).astype(np.float32)
    return np.clip(col * light[:, None] + 0.5, 0, 255).astype(np.uint8)


def _cast_columns(tables: _PlanTables, origins: np.ndarray, headings: np.ndarray, image_size: int):
    """Cast every pixel of the views at ``origins`` f[n,2] for ``headings`` i[k].

    Returns per pixel, shaped [n,k,H,W]: t (z-depth, metres), surf, box, face, and the hit point.
    """
    plan = tables.plan
    s = image_size
    hc = CAMERA_HEIGHT
    xc, yc = pixel_tangents(s)
    fwd = HEADING_DIRS[headings]  # [k,2]
    right = np.stack([fwd[:, 1], -fwd[:, 0]], axis=1)
    dirs = fwd[:, None, :] + xc[None, :, None] * right[:, None, :]  # [k,S,2]
    n, k = origins.shape[0], headings.shape[0]
    o = np.broadcast_to(origins[:, None, None, :], (n, k, s, 2)).reshape(-1, 2)
    d = np.broadcast_to(dirs[None], (n, k, s, 2)).reshape(-1, 2)
    nr = o.shape[0]
    lo, hi = tables.lo, tables.hi
    nb = lo.shape[0]

    # 2D slab test of every column ray against every box footprint: [R,B].
    with np.errstate(divide="ignore", invalid="ignore"):
        dx = np.where(np.abs(d[:, 0]) < 1e-12, 1e-12, d[:, 0])
        dy = np.where(np.abs(d[:, 1]) < 1e-12, 1e-12, d[:, 1])
        ax_ = (lo[None, :, 0] - o[:, None, 0]) / dx[:, None]
        bx_ = (hi[None, :, 0] - o[:, None, 0]) / dx[:, None]
        ay_ = (lo[None, :, 1] - o[:, None, 1]) / dy[:, None]
        by_ = (hi[None, :, 1] - o[:, None, 1]) / dy[:, None]
    nx_, fx_ = np.minimum(ax_, bx_), np.maximum(ax_, bx_)
    ny_, fy_ = np.minimum(ay_, by_), np.maximum(ay_, by_)
    tnear = np.maximum(nx_, ny_)
    tfar = np.minimum(fx_, fy_)
    entry_face = np.where(nx_ >= ny_, FACE_X, FACE_Y)
    tn = np.maximum(tnear, 0.0)
    hit = tfar > tn

    # The nearest full-height wall ends each column.
    tw_all = np.where(hit & tables.full[None, :], tn, np.inf)
    wall = np.argmin(tw_all, axis=1) if nb else np.zeros(nr, np.int64)
    t_wall = tw_all[np.arange(nr), wall] if nb else np.full(nr, np.inf)
    wall_face = entry_face[np.arange(nr), wall] if nb else np.zeros(nr, np.int64)

    # Floor or ceiling per row, then the wall, as the background of each pixel.
    ceil_h = plan.ceiling_height
    with np.errstate(divide="ignore"):
        t_plane = np.where(yc < 0, -hc / yc, (ceil_h - hc) / yc)  # [S rows]
    plane_surf = np.where(yc < 0, SURF_FLOOR, SURF_CEILING)
    bg_wall = t_wall[:, None] <= t_plane[None, :]  # [R,S]
    t = np.where(bg_wall, t_wall[:, None], t_plane[None, :])
    surf = np.where(bg_wall, SURF_BOX, plane_surf[None, :]).astype(np.int64)
    box = np.where(bg_wall, wall[:, None], -1)
    face = np.where(bg_wall, wall_face[:, None], 0)

    # Lower boxes in front of the wall, row by row.
    cand = hit & ~tables.full[None, :] & (tn < t_wall[:, None])
    ri, bi = np.nonzero(cand)
    if ri.size:
        ptn, ptf = tn[ri, bi], tfar[ri, bi]
        z0, z1 = lo[bi, 2][:, None], hi[bi, 2][:, None]
        y = yc[None, :]
        z_in = hc + y * ptn[:, None]  # [P,S]
        side = (z_in >= z0) & (z_in <= z1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_top = (z1 - hc) / y
            t_bot = (z0 - hc) / y
        top = ~side & (y < 0) & (z_in > z1) & (t_top <= ptf[:, None])
        bot = ~side & (y > 0) & (z_in < z0) & (t_bot <= ptf[:, None])
        th = np.where(side, ptn[:, None], np.where(top, t_top, np.where(bot, t_bot, np.inf)))
        fc = np.where(side, entry_face[ri, bi][:, None], np.where(top, FACE_TOP, FACE_BOTTOM))
        # Pack (t, box, face) into one sortable int64 so that one minimum-reduction per column finds
        # the nearest hit and what it is: non-negative float32 bit patterns order like the floats.
        tbits = np.minimum(th, 1e30).astype(np.float32).view(np.int32).astype(np.int64)
        packed = (tbits << 24) | (bi[:, None].astype(np.int64) << 2) | fc
        starts = np.flatnonzero(np.r_[True, ri[1:] != ri[:-1]])
        best = np.minimum.reduceat(packed, starts, axis=0)  # [rays with candidates, S]
        rays = ri[starts]
        bt = (best >> 24).astype(np.int32).view(np.float32).astype(np.float64)
        bbox = (best >> 2) & ((1 << 22) - 1)
        bface = best & 3
        closer = bt < t[rays]
        t[rays] = np.where(closer, bt, t[rays])
        surf[rays] = np.where(closer, SURF_BOX, surf[rays])
        box[rays] = np.where(closer, bbox, box[rays])
        face[rays] = np.where(closer, bface, face[rays])

    f32 = np.float32
    px = (o[:, 0:1] + t * d[:, 0:1]).astype(f32)
    py = (o[:, 1:2] + t * d[:, 1:2]).astype(f32)
    pz = (hc + yc[None, :] * t).astype(f32)
    dxr = np.broadcast_to(d[:, 0:1].astype(f32), t.shape)
    dyr = np.broadcast_to(d[:, 1:2].astype(f32), t.shape)
    t = t.astype(f32)
    box = box.astype(np.int32)
    surf = surf.astype(np.int8)
    face = face.astype(np.int8)
    # [n,k,W(cols),H(rows)] -> [n,k,H,W]
    shape = (n, k, s, s)
    out = [a.reshape(shape).swapaxes(2, 3) for a in (t, surf, box, face, px, py, pz, dxr, dyr)]
    return out


def render_views(plan: FloorPlan, positions: np.ndarray, image_size: int = 128,
                 headings=(0, 1, 2, 3), pixels_per_chunk: int = 1 << 18):
    """Depth and RGB of every node and heading.

    Args:
      plan: the floor plan.
      positions: f32[N,2] camera positions (graph nodes) in metres.
      image_size: S, the side of the square views (128 in SoundSpaces).
      headings: which headings to render, in order (default all four: east, north, west, south).
      pixels_per_chunk: work size; memory grows with it (about 1 KB per pixel at peak).

    Returns:
      depth f32[N,K,S,S,1] z-depth / 10 clipped to [0,1]; rgb u8[N,K,S,S,3].
    """
    tables = _PlanTables(plan)
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    heads = np.asarray(headings, dtype=np.int64)
    n, k, s = positions.shape[0], heads.shape[0], image_size
    depth = np.empty((n, k, s, s, 1), np.float32)
    rgb = np.empty((n, k, s, s, 3), np.uint8)
    step = max(1, pixels_per_chunk // (k * s * s))
    for a in range(0, n, step):
        b = min(n, a + step)
        t, surf, box, face, px, py, pz, dx, dy = _cast_columns(tables, positions[a:b], heads, s)
        depth[a:b, ..., 0] = np.clip(t / MAX_DEPTH, 0.0, 1.0)
        flat = lambda x: x.reshape(-1)
        col = _shade(tables, flat(surf), flat(box), flat(face), flat(t), flat(px), flat(py), flat(pz),
                     flat(dx), flat(dy))
        rgb[a:b] = col.reshape(b - a, k, s, s, 3)
    return depth, rgb


def top_down_map(plan: FloorPlan, pixels_per_metre: float = 32.0):
    """(u8[Hm,Wm,3], f32[4]) the plan seen from above, and its extent (x_min, x_max, y_min, y_max).

    Row 0 is the north edge (largest y), as ``imshow(img, extent=extent, origin="upper")`` expects,
    matching ``Scene.top_down_map``. Floors carry their texture, furniture its colour (taller pieces
    drawn over lower ones and slightly brighter), walls are dark, windows light blue.
    """
    x0, x1, y0, y1 = [float(v) for v in plan.bounds]
    pad = 0.25
    x0, x1, y0, y1 = x0 - pad, x1 + pad, y0 - pad, y1 + pad
    w = int(np.ceil((x1 - x0) * pixels_per_metre))
    h = int(np.ceil((y1 - y0) * pixels_per_metre))
    xs = x0 + (np.arange(w) + 0.5) / pixels_per_metre
    ys = y1 - (np.arange(h) + 0.5) / pixels_per_metre
    px, py = np.meshgrid(xs, ys)
    room = plan.room_at(np.stack([px, py], axis=-1)).reshape(-1)
    inroom = room >= 0
    r = np.maximum(room, 0)
    base = plan.room_floor_rgb[r].astype(np.float32)
    tex = TEXTURE[plan.room_floor_material[r]]
    m = px.size
    ones = np.ones(m, bool)
    zero = np.zeros(m, np.float32)
    col = _texture(tex, base, px.reshape(-1).astype(np.float32), py.reshape(-1).astype(np.float32), zero, ones,
                   ~ones, np.zeros(m, np.int64), _PlanTables(plan))
    col[~inroom] = 44
    img = col.reshape(h, w, 3)
    order = np.argsort(plan.box_hi[:, 2], kind="stable")
    for bidx in order:
        kind = plan.box_kind[bidx]
        if kind == 1 or kind == 4:  # lintels and wall decor are not seen from above
            continue
        lo, hi = plan.box_lo[bidx], plan.box_hi[bidx]
        c0 = int(np.floor((lo[0] - x0) * pixels_per_metre))
        c1 = int(np.ceil((hi[0] - x0) * pixels_per_metre))
        r0 = int(np.floor((y1 - hi[1]) * pixels_per_metre))
        r1 = int(np.ceil((y1 - lo[1]) * pixels_per_metre))
        c0, r0 = max(c0, 0), max(r0, 0)
        if c1 <= c0 or r1 <= r0:
            continue
        if kind == 0:
            img[r0:r1, c0:c1] = (58, 58, 62)
        elif kind == 2:
            img[r0:r1, c0:c1] = (170, 210, 240)
        else:
            shade = 0.7 + 0.3 * min(float(hi[2]) / 2.2, 1.0)
            img[r0:r1, c0:c1] = plan.box_rgb[bidx].astype(np.float32) * shade
            # A thin outline so that adjacent pieces read separately.
            edge = np.array(plan.box_rgb[bidx], np.float32) * 0.55
            img[r0:r1, c0] = edge
            img[r0:r1, min(c1, w) - 1] = edge
            img[r0, c0:c1] = edge
            img[min(r1, h) - 1, c0:c1] = edge
    extent = np.array([x0, x1, y0, y1], dtype=np.float32)
    return np.clip(np.round(img), 0, 255).astype(np.uint8), extent
