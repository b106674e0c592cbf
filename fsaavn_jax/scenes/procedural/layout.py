"""Room layouts on the grid: BSP apartments, corridors with rooms, single rooms; doors and openings."""

from __future__ import annotations


import numpy as np

from fsaavn_jax.scenes.procedural.plan import DOOR_WIDTH, FAMILIES, RT

class _Layout:
    """Mutable room grid and openings while a plan is drawn (cells are half-open index ranges)."""

    def __init__(self, nx: int, ny: int, g: float):
        self.grid = -np.ones((nx, ny), dtype=np.int32)
        self.g = g
        self.types: list[int] = []
        self.openings: list[tuple] = []  # (axis, line_index, cell_lo, cell_hi, full_open)

    def add(self, rtype: str, i0: int, i1: int, j0: int, j1: int) -> int:
        rid = len(self.types)
        self.types.append(RT[rtype])
        self.grid[i0:i1, j0:j1] = rid
        return rid

    def boundary(self, a: int, b: int) -> list[tuple[int, int, int]]:
        """(axis, line, k) unit boundaries between rooms a and b: axis 0 is between cells (line, k) and
        (line+1, k); axis 1 between (k, line) and (k, line+1)."""
        gr = self.grid
        out = []
        va, vb = gr[:-1, :], gr[1:, :]
        for i, j in zip(*np.nonzero(((va == a) & (vb == b)) | ((va == b) & (vb == a)))):
            out.append((0, int(i), int(j)))
        va, vb = gr[:, :-1], gr[:, 1:]
        for i, j in zip(*np.nonzero(((va == a) & (vb == b)) | ((va == b) & (vb == a)))):
            out.append((1, int(j), int(i)))
        return out

    def adjacent(self, a: int, b: int) -> bool:
        return len(self.door_slots(a, b)) > 0

    def door_slots(self, a: int, b: int) -> list[tuple[int, int, int]]:
        """Unit boundaries where a door of ``DOOR_WIDTH`` fits between a and b.

        When the door is wider than a cell (0.5 m grid), the cells on both sides along the wall must
        border the same two rooms, so that the opening does not cut into a crossing wall.
        """
        segs = set(self.boundary(a, b))
        if self.g >= DOOR_WIDTH + 0.1:
            return sorted(segs)
        return sorted(s for s in segs if (s[0], s[1], s[2] - 1) in segs and (s[0], s[1], s[2] + 1) in segs)

    def door(self, a: int, b: int, rng: np.random.Generator) -> bool:
        slots = self.door_slots(a, b)
        if not slots:
            return False
        ax, line, k = slots[int(rng.integers(len(slots)))]
        self.openings.append((ax, line, k, k + 1, False))
        return True

    def open_wall(self, a: int, b: int, rng: np.random.Generator) -> bool:
        """Remove the shared wall between a and b along its longest straight run (open plan)."""
        segs = self.boundary(a, b)
        if not segs:
            return False
        runs = {}
        for ax, line, k in segs:
            runs.setdefault((ax, line), []).append(k)
        (ax, line), ks = max(runs.items(), key=lambda kv: len(kv[1]))
        ks = sorted(ks)
        # The longest consecutive stretch.
        best, start = (ks[0], ks[0]), ks[0]
        for p, q in zip(ks, ks[1:] + [None]):
            if q != p + 1:
                if p - start > best[1] - best[0]:
                    best = (start, p)
                start = q
        if best[1] - best[0] + 1 < 2:
            return self.door(a, b, rng)  # too short for an archway: a door
        self.openings.append((ax, line, best[0], best[1] + 1, True))
        return True


def _split_length(total: int, lo: int, hi: int, rng: np.random.Generator) -> list[int]:
    """Integer parts of ``total`` each in [lo, hi] (as far as possible), in random order."""
    parts = []
    left = total
    while left > hi:
        p = int(rng.integers(lo, hi + 1))
        if left - p < lo:
            p = left - lo
        parts.append(p)
        left -= p
    parts.append(left)
    return parts


def _bsp(rect, min_side: int, max_area: int, rng, out):
    """Recursive binary split of a cell rectangle (i0, i1, j0, j1) into rooms."""
    i0, i1, j0, j1 = rect
    w, h = i1 - i0, j1 - j0
    can_x, can_y = w >= 2 * min_side, h >= 2 * min_side
    if (w * h <= max_area and max(w, h) <= 2.2 * min(w, h)) or not (can_x or can_y):
        out.append(rect)
        return
    split_x = can_x and (not can_y or w > h or (w == h and rng.random() < 0.5))
    if split_x:
        c = int(rng.integers(i0 + min_side, i1 - min_side + 1))
        _bsp((i0, c, j0, j1), min_side, max_area, rng, out)
        _bsp((c, i1, j0, j1), min_side, max_area, rng, out)
    else:
        c = int(rng.integers(j0 + min_side, j1 - min_side + 1))
        _bsp((i0, i1, j0, c), min_side, max_area, rng, out)
        _bsp((i0, i1, c, j1), min_side, max_area, rng, out)


def _cells(m: float, g: float) -> int:
    return max(1, int(round(m / g)))


def _connect_tree(lay: _Layout, rooms: list[int], root: int, rng, extra: float = 0.15, open_pairs=()):
    """Doors along a random spanning tree of the room adjacency graph from ``root``, plus a few loops.

    ``open_pairs`` are joined by an open-plan opening instead of a door when they are adjacent.
    Returns the rooms reached.
    """
    reached = [root]
    pending = [r for r in rooms if r != root]
    opened = {frozenset(p) for p in open_pairs}
    while pending:
        pairs = [(a, b) for a in reached for b in pending if lay.adjacent(a, b) or
                 (frozenset((a, b)) in opened and lay.boundary(a, b))]
        if not pairs:
            break
        a, b = pairs[int(rng.integers(len(pairs)))]
        if frozenset((a, b)) in opened:
            lay.open_wall(a, b, rng)
        else:
            lay.door(a, b, rng)
        reached.append(b)
        pending.remove(b)
    bath = RT["bathroom"]
    for i, a in enumerate(reached):
        for b in reached[i + 1:]:
            if bath in (lay.types[a], lay.types[b]):
                continue
            if rng.random() < extra and lay.adjacent(a, b):
                lay.door(a, b, rng)
    return reached


def _assign_home_types(lay: _Layout, rooms: list[int], rng, have_kitchen: bool, have_living: bool):
    """Room types for a home's ordinary rooms by size: bathrooms smallest, living largest."""
    g2 = lay.g ** 2
    area = {r: int((lay.grid == r).sum()) * g2 for r in rooms}
    order = sorted(rooms, key=lambda r: area[r])
    n = len(order)
    n_bath = max(1, min(3, n // 3))
    # The smallest rooms are bathrooms, as long as they are bathroom-sized (at most 12 m^2).
    baths = [r for r in order[:n_bath] if area[r] <= 12.0]
    for r in baths:
        lay.types[r] = RT["bathroom"] if area[r] >= 2.5 or r == order[0] else RT["storage"]
    rest = [r for r in order if r not in baths][::-1]  # largest first
    wanted = []
    if not have_living:
        wanted.append("living")
    if not have_kitchen:
        wanted.append("kitchen")
    wanted += ["bedroom", "bedroom", "study", "dining", "bedroom", "bedroom", "study", "bedroom"]
    for k, r in enumerate(rest):
        name = wanted[k] if k < len(wanted) else str(rng.choice(["bedroom", "study", "storage"]))
        if name == "storage" and area[r] > 8:
            name = "bedroom"
        ii, jj = np.nonzero(lay.grid == r)
        narrow = min(ii.max() - ii.min() + 1, jj.max() - jj.min() + 1) * lay.g < 2.6
        if name == "bedroom" and narrow:
            # A bed (2 m long) with room to walk past it needs 2.6 m; narrower rooms are studies.
            name = "study" if area[r] >= 5 else "storage"
        lay.types[r] = RT[name]


def _layout_bsp_apartment(family: str, rng) -> _Layout:
    """An apartment as a binary space partition of a rectangle: living room hub, kitchen, bed, bath."""
    g = FAMILIES[family]["grid_size"]
    if family == "replica":
        w, h = rng.uniform(6.0, 9.5), rng.uniform(5.0, 7.5)
        min_side, max_area = 2.5, rng.uniform(14.0, 24.0)
    else:
        w, h = rng.uniform(10.0, 17.0), rng.uniform(8.0, 13.0)
        min_side, max_area = 2.0, rng.uniform(20.0, 36.0)
    nx, ny = _cells(w, g), _cells(h, g)
    lay = _Layout(nx, ny, g)
    # At least three rooms (living, kitchen, bath or bed): split finer until there are.
    for _ in range(8):
        rects: list = []
        _bsp((0, nx, 0, ny), _cells(min_side, g), int(max_area / g ** 2), rng, rects)
        if len(rects) >= 3:
            break
        max_area *= 0.75
    rooms = [lay.add("bedroom", *r) for r in rects]
    areas = [(r[1] - r[0]) * (r[3] - r[2]) for r in rects]
    living = rooms[int(np.argmax(areas))]
    lay.types[living] = RT["living"]
    others = [r for r in rooms if r != living]
    # Kitchen: a room next to the living room when there is one.
    nxt = [r for r in others if lay.boundary(living, r)]
    kitchen = None
    if nxt and len(others) >= 2:
        kitchen = nxt[int(rng.integers(len(nxt)))]
        lay.types[kitchen] = RT["kitchen"]
        others.remove(kitchen)
    _assign_home_types(lay, others, rng, have_kitchen=kitchen is not None, have_living=True)
    opens = [(living, kitchen)] if kitchen is not None and rng.random() < 0.5 else []
    _connect_tree(lay, rooms, living, rng, open_pairs=opens)
    return lay


def _layout_corridor(family: str, kind: str, rng) -> _Layout:
    """A corridor along x with rooms on both sides, and a large room at its west end (MP3D scale).

    Homes: living/kitchen zone at the end, bedrooms, bathrooms, study off the corridor, sometimes an
    L-shaped footprint. Offices: open-plan area at the end, private offices, a meeting room, a
    kitchenette and restrooms. Hotels: a lobby at the end and guest rooms, each a bedroom with an
    en-suite bathroom by its door.

    The steps below draw from ``rng`` in this order (a scene is a function of its seed).
    """
    g = FAMILIES[family]["grid_size"]
    length, band, corridor, end, room_w = _corridor_sizes(kind, rng)
    nl, ne, nc = _cells(length, g), _cells(end, g), _cells(corridor, g)
    ns, nn = _cells(band[0], g), _cells(band[1], g)
    nx, ny = ne + nl, ns + nc + nn
    lay = _Layout(nx, ny, g)
    hall = lay.add("corridor", ne, nx, ns, ns + nc)
    band_rects = _band_rects(kind, g, ne, nx, (ns, nc, nn), room_w, rng)
    end_rooms = _end_rooms(lay, kind, ne, ny, rng)
    plain, suites = _band_rooms(lay, kind, band_rects, rng)
    _type_corridor_rooms(lay, kind, plain, suites, end_rooms, rng)
    _corridor_doors(lay, kind, hall, plain, suites, end_rooms, rng)
    return lay


def _corridor_sizes(kind: str, rng):
    """Sizes in metres: corridor length, depth of the room bands on its two sides, corridor width,
    depth of the large room at its west end, and the range of room widths along it."""
    if kind == "hotel":
        length, band = rng.uniform(14.0, 26.0), (rng.uniform(5.0, 6.5), rng.uniform(5.0, 6.5))
        corridor, end, room_w = 2.0, rng.uniform(4.0, 6.0), (3.0, 4.0)
    elif kind == "office":
        length, band = rng.uniform(14.0, 24.0), (rng.uniform(4.0, 6.0), rng.uniform(4.0, 6.0))
        corridor, end, room_w = float(rng.choice([1.0, 2.0])), rng.uniform(6.0, 10.0), (3.0, 5.0)
    else:  # home
        length, band = rng.uniform(10.0, 20.0), (rng.uniform(3.0, 6.0), rng.uniform(3.0, 6.0))
        corridor, end, room_w = float(rng.choice([1.0, 2.0])), rng.uniform(5.0, 8.0), (3.0, 5.0)
    return length, band, corridor, end, room_w


def _band_rects(kind: str, g: float, ne: int, nx: int, depths, room_w, rng):
    """[((i0, i1, j0, j1), south)]: the rooms of the two bands along the corridor, in cells, west to
    east, south band first. ``depths`` (ns, nc, nn): south band, corridor, north band in cells."""
    ns, nc, nn = depths
    ny = ns + nc + nn
    out = []
    # An L-shaped footprint: the north band stops short.
    cut = _cells(rng.uniform(3.0, 6.0), g) if (kind == "home" and nn and rng.random() < 0.5) else 0
    for (j0, j1, i_hi) in ((0, ns, nx), (ns + nc, ny, nx - cut)):
        if j1 <= j0:
            continue
        x = ne
        widths = _split_length(i_hi - ne, _cells(room_w[0], g), _cells(room_w[1], g), rng)
        wide = [k for k, w_ in enumerate(widths) if w_ * g >= 5.0]
        if kind == "home" and wide and rng.random() < 0.8:
            # A 2 m slot beside a wide room: the bathroom a home's corridor serves.
            k = wide[int(rng.integers(len(wide)))]
            two = _cells(2.0, g)
            widths[k:k + 1] = [two, widths[k] - two] if rng.random() < 0.5 else [widths[k] - two, two]
        for wcells in widths:
            out.append(((x, x + wcells, j0, j1), j0 == 0))
            x += wcells
    return out


def _end_rooms(lay: _Layout, kind: str, ne: int, ny: int, rng) -> list[int]:
    """The room(s) at the corridor's west end: [living, kitchen], [one room], or [] (no end)."""
    if not ne:
        return []
    g = lay.g
    if kind == "home" and rng.random() < 0.7:
        # The kitchen takes 3-4 m of one end, the living room the rest.
        kd = min(_cells(rng.uniform(3.0, 4.0), g), ny - _cells(3.0, g))
        if rng.random() < 0.5:
            return [lay.add("living", 0, ne, kd, ny), lay.add("kitchen", 0, ne, 0, kd)]
        return [lay.add("living", 0, ne, 0, ny - kd), lay.add("kitchen", 0, ne, ny - kd, ny)]
    return [lay.add({"home": "living", "office": "office", "hotel": "lobby"}[kind], 0, ne, 0, ny)]


def _band_rooms(lay: _Layout, kind: str, band_rects, rng):
    """(plain, suites): the band rooms added to ``lay``; ``plain`` open on the corridor, ``suites``
    (outer, inner) pairs where the inner room (a hotel's bathroom, a deep room's back half) is
    reached through the outer one."""
    g = lay.g
    plain, suites = [], []
    for (i0, i1, j0, j1), south in band_rects:
        if kind == "hotel" and (i1 - i0) * g >= 3.0:
            # Guest room: the bathroom sits by the corridor, beside the entry strip.
            bw, bd = _cells(rng.uniform(1.8, 2.2), g), _cells(rng.uniform(2.0, 2.5), g)
            left = rng.random() < 0.5
            bi0, bi1 = (i0, i0 + bw) if left else (i1 - bw, i1)
            bj0, bj1 = (j1 - bd, j1) if south else (j0, j0 + bd)
            bed = lay.add("bedroom", i0, i1, j0, j1)
            bath = lay.add("bathroom", bi0, bi1, bj0, bj1)
            suites.append((bed, bath))
        elif kind != "hotel" and (j1 - j0) * g >= 5.5 and (i1 - i0) * g >= 3.0 and rng.random() < 0.5:
            # A deep room split in two: an inner room reached through the outer one.
            d = _cells(rng.uniform(2.0, 3.0), g)
            outer = lay.add("bedroom", i0, i1, j1 - d, j1) if south else lay.add("bedroom", i0, i1, j0, j0 + d)
            inner = lay.add("bedroom", i0, i1, j0, j1 - d) if south else lay.add("bedroom", i0, i1, j0 + d, j1)
            plain.append(outer)
            suites.append((outer, inner))
        else:
            plain.append(lay.add("bedroom", i0, i1, j0, j1))
    return plain, suites


def _type_corridor_rooms(lay: _Layout, kind: str, plain, suites, end_rooms, rng) -> None:
    """Room types of a home's or an office's band rooms (a hotel's keep their bedroom and bathroom)."""
    if kind == "home":
        inner_rooms = [b for _, b in suites]
        _assign_home_types(lay, plain + inner_rooms, rng, have_kitchen=len(end_rooms) == 2,
                           have_living=bool(end_rooms))
    elif kind == "office":
        areas = {r: int((lay.grid == r).sum()) for r in plain + [b for _, b in suites]}
        order = sorted(areas, key=areas.get)
        types = ["bathroom", "kitchen", "storage"] if len(order) > 4 else ["kitchen"]
        for k, r in enumerate(order):
            lay.types[r] = RT[types[k]] if k < len(types) else RT["office"]
        big = [r for r in order[len(types):]]
        if big:
            lay.types[big[-1]] = RT["meeting"]
        if not end_rooms and len(big) > 1:
            lay.types[big[-2]] = RT["office"]


def _corridor_doors(lay: _Layout, kind: str, hall: int, plain, suites, end_rooms, rng) -> None:
    """Doors: every corridor-side room to the corridor, inner rooms to their outer room, and the end
    room(s) joined to the corridor (and to each other)."""
    for r in plain + [a for a, _ in suites if a not in plain]:
        lay.door(hall, r, rng)
    for a, b in suites:
        lay.door(a, b, rng)
    if len(end_rooms) == 2:
        living, kitchen = end_rooms
        _join(lay, living, kitchen, rng, p_open=0.6)
        if lay.boundary(hall, living):
            lay.open_wall(hall, living, rng)
        else:
            lay.door(hall, kitchen, rng)
        if lay.boundary(hall, kitchen) and rng.random() < 0.5:
            lay.door(hall, kitchen, rng)
    elif end_rooms:
        _join(lay, hall, end_rooms[0], rng, p_open=0.5 if kind == "office" else 1.0)


def _join(lay: _Layout, a: int, b: int, rng, p_open: float) -> None:
    """Join rooms a and b by an open-plan opening with probability ``p_open``, else by a door."""
    if rng.random() < p_open:
        lay.open_wall(a, b, rng)
    else:
        lay.door(a, b, rng)


def _layout_single_room(family: str, kind: str, rng) -> _Layout:
    """Replica-style single spaces: a living room with a dining/kitchen alcove, or an office with a
    meeting room or store, or a hotel suite (entry hall, bathroom, bedroom)."""
    g = FAMILIES[family]["grid_size"]
    if kind == "hotel":
        w, d = rng.uniform(3.5, 4.5), rng.uniform(6.0, 7.5)
        nx, ny = _cells(w, g), _cells(d, g)
        lay = _Layout(nx, ny, g)
        bw, bd = _cells(rng.uniform(1.8, 2.3), g), _cells(rng.uniform(2.0, 2.5), g)
        bed = lay.add("bedroom", 0, nx, bd, ny)
        hall = lay.add("hall", bw, nx, 0, bd)
        bath = lay.add("bathroom", 0, bw, 0, bd)
        lay.door(hall, bath, rng)
        _join(lay, hall, bed, rng, p_open=0.5)
        return lay
    w, d = rng.uniform(4.5, 7.5), rng.uniform(4.0, 6.0)
    nx, ny = _cells(w, g), _cells(d, g)
    extra = rng.random() < 0.65
    ad = _cells(rng.uniform(2.5, 3.5), g) if extra else 0
    aw = _cells(rng.uniform(2.5, min(4.5, w)), g)
    lay = _Layout(nx, ny + ad, g)
    main = lay.add("living" if kind == "room" else "office", 0, nx, 0, ny)
    if extra:
        a0 = int(rng.integers(0, nx - aw + 1))
        other = "kitchen" if kind == "room" and rng.random() < 0.5 else ("dining" if kind == "room" else
                                                                         str(rng.choice(["meeting", "storage"])))
        alc = lay.add(other, a0, a0 + aw, ny, ny + ad)
        if kind == "room":
            lay.open_wall(main, alc, rng)
        else:
            lay.door(main, alc, rng)
    return lay



def _draw_layout(family: str, kind: str, rng) -> _Layout:
    if kind == "apartment":
        return _layout_bsp_apartment(family, rng)
    if family == "replica" and kind in ("room", "office", "hotel"):
        return _layout_single_room(family, kind, rng)
    return _layout_corridor(family, kind, rng)
