"""Contact sheets of a scene: the top-down map with its graph, and depth/RGB views from a few nodes.

Pure numpy, no plotting library: images are u8 arrays, written with a minimal PNG encoder (zlib), and
labels use a built-in 3x5 pixel font.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from fsaavn_jax.conventions import HEADING_NAMES, NUM_HEADINGS
from fsaavn_jax.scenes.scene import Scene

_FONT = {  # 3x5 glyphs, rows top to bottom, 3 bits each
    "0": "111101101101111", "1": "010110010010111", "2": "111001111100111", "3": "111001111001111",
    "4": "101101111001001", "5": "111100111001111", "6": "111100111101111", "7": "111001010010010",
    "8": "111101111101111", "9": "111101111001111", "A": "010101111101101", "B": "110101110101110",
    "C": "011100100100011", "D": "110101101101110", "E": "111100110100111", "F": "111100110100100",
    "G": "011100101101011", "H": "101101111101101", "I": "111010010010111", "K": "101101110101101",
    "L": "100100100100111", "M": "101111111101101", "N": "110101101101101", "O": "010101101101010",
    "P": "110101110100100", "R": "110101110101101", "S": "011100010001110", "T": "111010010010010",
    "U": "101101101101111", "V": "101101101101010", "W": "101101111111101", "X": "101101010101101",
    "Y": "101101010010010", "Z": "111001010100111", " ": "000000000000000", "-": "000000111000000",
    "/": "001001010100100", ".": "000000000000010", "_": "000000000000111", ":": "000010000010000",
    "J": "001001001101010", "Q": "010101101110011",
}


def write_png(path: str, img: np.ndarray) -> None:
    """Write u8[H,W,3] (or [H,W]) as an 8-bit PNG with zlib, no dependencies."""
    img = np.asarray(img, dtype=np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[r].tobytes() for r in range(h))

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)


def draw_text(img: np.ndarray, text: str, row: int, col: int, colour=(255, 255, 255), scale: int = 2) -> None:
    """Draw ``text`` (digits, capitals, a few signs) into ``img`` in place, top-left at (row, col)."""
    for k, ch in enumerate(text.upper()):
        bits = _FONT.get(ch, _FONT[" "])
        glyph = np.array([int(b) for b in bits], dtype=bool).reshape(5, 3)
        glyph = np.repeat(np.repeat(glyph, scale, 0), scale, 1)
        r0, c0 = row, col + k * 4 * scale
        r1, c1 = min(r0 + glyph.shape[0], img.shape[0]), min(c0 + glyph.shape[1], img.shape[1])
        if r1 <= r0 or c1 <= c0 or r0 < 0 or c0 < 0:
            continue
        sub = img[r0:r1, c0:c1]
        sub[glyph[: r1 - r0, : c1 - c0]] = colour


def _disk(img, r, c, radius, colour):
    rr, cc = np.ogrid[: img.shape[0], : img.shape[1]]
    img[(rr - r) ** 2 + (cc - c) ** 2 <= radius ** 2] = colour


def _line(img, r0, c0, r1, c1, colour, width=1):
    n = int(max(abs(r1 - r0), abs(c1 - c0))) + 1
    rs = np.round(np.linspace(r0, r1, n)).astype(int)
    cs = np.round(np.linspace(c0, c1, n)).astype(int)
    for dr in range(-(width // 2), width - width // 2):
        for dc in range(-(width // 2), width - width // 2):
            r, c = np.clip(rs + dr, 0, img.shape[0] - 1), np.clip(cs + dc, 0, img.shape[1] - 1)
            img[r, c] = colour


def spread_nodes(positions: np.ndarray, k: int) -> np.ndarray:
    """i64[k] nodes far apart (farthest-point sampling from the node nearest the centroid)."""
    pos = np.asarray(positions, dtype=np.float64)
    first = int(np.argmin(((pos - pos.mean(0)) ** 2).sum(1)))
    chosen = [first]
    d = ((pos - pos[first]) ** 2).sum(1)
    for _ in range(min(k, len(pos)) - 1):
        nxt = int(np.argmax(d))
        chosen.append(nxt)
        d = np.minimum(d, ((pos - pos[nxt]) ** 2).sum(1))
    return np.array(chosen)


def map_with_graph(scene: Scene, nodes=(), scale: int = 1) -> np.ndarray:
    """u8[H,W,3] the scene's top-down map with graph edges, nodes, and ``nodes`` numbered."""
    img = np.repeat(np.repeat(scene.top_down_map, scale, 0), scale, 1).copy()
    x0, x1, y0, y1 = [float(v) for v in scene.map_extent]
    h, w = img.shape[:2]

    def to_px(p):
        return (y1 - p[..., 1]) / (y1 - y0) * h, (p[..., 0] - x0) / (x1 - x0) * w

    pr, pc = to_px(scene.positions)
    rad = max(2, int(round(0.06 * w / (x1 - x0))))
    src, hd = np.nonzero(scene.neighbors >= 0)
    for a, hh in zip(src, hd):
        b = scene.neighbors[a, hh]
        if a < b:
            _line(img, pr[a], pc[a], pr[b], pc[b], (40, 150, 230), width=max(1, rad // 2))
    for r, c in zip(pr, pc):
        _disk(img, r, c, rad, (20, 90, 200))
    for k, n in enumerate(nodes):
        _disk(img, pr[n], pc[n], rad * 2.5, (230, 40, 40))
        draw_text(img, str(k), int(pr[n] - rad * 1.6), int(pc[n] - rad * 1.2), (255, 255, 255), scale=max(1, rad // 2))
    return img


def open_nodes(scene: Scene, k: int) -> np.ndarray:
    """i64[k] nodes far apart among the half with the deepest views (corners show only walls)."""
    openness = scene.depth.reshape(scene.num_nodes, -1).mean(axis=1)
    pool = np.flatnonzero(openness >= np.median(openness))
    return pool[spread_nodes(scene.positions[pool], k)]


def contact_sheet(scene: Scene, num_nodes: int = 4, nodes=None, title: str | None = None) -> np.ndarray:
    """u8[H,W,3]: the map with graph on the left; per chosen node a row of RGB and a row of depth views
    for headings E, N, W, S. Depth is drawn as sqrt(depth) in grey (0 m black, 10 m white): indoor
    depths are mostly under 4 m, which a linear ramp would leave nearly black."""
    nodes = open_nodes(scene, num_nodes) if nodes is None else np.asarray(nodes)
    s = scene.image_shape[0]
    gap = 6
    label = 22
    rows = len(nodes) * 2
    grid_h = label + rows * (s + gap)
    grid_w = 4 * (s + gap) + 40
    m = map_with_graph(scene, nodes, scale=1)
    # Scale the map by an integer factor to about the views' height.
    f = max(1, int(grid_h // max(m.shape[0], 1)))
    if f > 1:
        m = map_with_graph(scene, nodes, scale=f)
    if m.shape[0] > grid_h:
        step = int(np.ceil(m.shape[0] / grid_h))
        m = m[::step, ::step]
    h = max(grid_h, m.shape[0] + label) + gap
    sheet = np.full((h, m.shape[1] + grid_w + 3 * gap, 3), 250, np.uint8)
    sheet[label:label + m.shape[0], gap:gap + m.shape[1]] = m
    draw_text(sheet, title or scene.name, 4, gap, (20, 20, 20), scale=3)
    c0 = m.shape[1] + 2 * gap + 40
    for k, hname in enumerate(HEADING_NAMES):
        draw_text(sheet, hname, label - 14, c0 + k * (s + gap) + s // 2 - 3, (20, 20, 20), scale=2)
    for i, n in enumerate(nodes):
        r0 = label + 2 * i * (s + gap)
        draw_text(sheet, str(i), r0 + s // 2 - 5, c0 - 30, (200, 30, 30), scale=3)
        draw_text(sheet, "RGB", r0 + 2, c0 - 38, (80, 80, 80), scale=1)
        draw_text(sheet, "DEPTH", r0 + s + gap + 2, c0 - 38, (80, 80, 80), scale=1)
        draw_text(sheet, "SQRT", r0 + s + gap + 10, c0 - 38, (80, 80, 80), scale=1)
        for hh in range(NUM_HEADINGS):
            cc = c0 + hh * (s + gap)
            sheet[r0:r0 + s, cc:cc + s] = scene.rgb[n, hh]
            d = np.round(np.sqrt(scene.depth[n, hh, :, :, 0]) * 255).astype(np.uint8)
            sheet[r0 + s + gap:r0 + 2 * s + gap, cc:cc + s] = d[:, :, None]
    return sheet
