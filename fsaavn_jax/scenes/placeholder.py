"""Placeholder visual and audio tables, computed from the navigability graph alone.

These are *placeholders*: simple, deterministic stand-ins that let the environment, the models and
the trainer be built and tested before the renderer (``render.py``) and the acoustics
(``fsaavn_jax.audio``) exist. They carry the right shapes, dtypes and ranges, and enough signal to be
learnable (walls come nearer as the agent approaches them; the sound is louder near the target and
louder in the ear that faces it), but they are not physically based. Scenes built with them say so
through these function names only; nothing else should rely on their exact values.

The audio table here is the scene's ``binaural_gain``; the spectrogram made from it is the
placeholder audio *source*, ``audio/placeholder.py`` (the audio layer serves every source).
"""

from __future__ import annotations

import numpy as np

from fsaavn_jax.conventions import NUM_HEADINGS

CAMERA_HEIGHT = 1.25  # metres, the SoundSpaces camera height
CEILING_HEIGHT = 2.5  # metres, placeholder room height
MAX_DEPTH = 10.0  # metres; SoundSpaces normalises depth by 10 m
# One colour per heading so that the four views of a node differ (east, north, west, south).
WALL_COLOURS = np.array([[200, 80, 70], [70, 160, 90], [80, 100, 200], [210, 190, 80]], dtype=np.float32)
FLOOR_COLOUR = np.array([120, 100, 80], dtype=np.float32)
CEILING_COLOUR = np.array([225, 225, 230], dtype=np.float32)


def free_run(neighbors: np.ndarray) -> np.ndarray:
    """i32[N,4] how many FORWARD moves succeed from (node, heading) before the first collision."""
    n = neighbors.shape[0]
    run = np.zeros((n, NUM_HEADINGS), dtype=np.int32)
    for h in range(NUM_HEADINGS):
        cur = np.arange(n)
        alive = np.ones(n, dtype=bool)
        for _ in range(n):
            nxt = np.where(alive, neighbors[cur, h], -1)
            alive = nxt >= 0
            if not alive.any():
                break
            run[:, h] += alive
            cur = np.where(alive, nxt, cur)
    return run


def _row_plane_depth(image_size: int) -> np.ndarray:
    """f32[H] distance along the optical axis at which each image row meets the floor or ceiling.

    Pinhole camera with a 90 degree field of view: row r looks at elevation tan = (H/2 - r - 0.5)/(H/2).
    """
    tan = (image_size / 2 - np.arange(image_size) - 0.5) / (image_size / 2)
    with np.errstate(divide="ignore"):
        d = np.where(tan < 0, CAMERA_HEIGHT / -tan, (CEILING_HEIGHT - CAMERA_HEIGHT) / tan)
    return d.astype(np.float32)


def _wall_distance(neighbors: np.ndarray, grid_size: float) -> np.ndarray:
    """f32[N,4] metres to the wall ahead: the blocked cell starts half a cell past the last free node."""
    return ((free_run(neighbors) + 0.5) * grid_size).astype(np.float32)


def placeholder_depth(positions, neighbors, dist, grid_size, image_size: int = 128) -> np.ndarray:
    """f32[N,4,H,W,1] placeholder depth: a flat wall at the free-run distance, floor and ceiling.

    Values are metres / 10 clipped to [0,1], the SoundSpaces depth convention.
    """
    del positions, dist
    wall = _wall_distance(neighbors, grid_size)  # [N,4]
    rows = _row_plane_depth(image_size)  # [H]
    d = np.minimum(wall[:, :, None], rows[None, None, :])  # [N,4,H]
    d = np.clip(d / MAX_DEPTH, 0.0, 1.0).astype(np.float32)
    return np.broadcast_to(d[:, :, :, None, None], d.shape + (image_size, 1)).copy()


def placeholder_rgb(positions, neighbors, dist, grid_size, image_size: int = 128) -> np.ndarray:
    """u8[N,4,H,W,3] placeholder colour views: a wall coloured by heading, shaded by distance."""
    del positions, dist
    wall = _wall_distance(neighbors, grid_size)  # [N,4]
    rows = _row_plane_depth(image_size)  # [H]
    is_wall = wall[:, :, None] <= rows[None, None, :]  # [N,4,H]
    shade = 1.0 / (1.0 + 0.15 * wall)  # nearer walls look brighter
    wall_rgb = WALL_COLOURS[None, :, None, :] * (0.4 + 0.6 * shade[:, :, None, None])  # [N,4,1,3]
    upper = (np.arange(image_size) < image_size / 2)[None, None, :, None]
    plane_rgb = np.where(upper, CEILING_COLOUR, FLOOR_COLOUR)  # [1,1,H,3]
    img = np.where(is_wall[..., None], wall_rgb, plane_rgb)  # [N,4,H,3]
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return np.broadcast_to(img[:, :, :, None, :], img.shape[:3] + (image_size, 3)).copy()


def placeholder_binaural_gain(positions, neighbors, dist, grid_size) -> np.ndarray:
    """f32[N,4,N,2] placeholder (left, right) level of source s at receiver r facing h.

    Level falls off with the geodesic distance in metres (sound goes around walls), and the ear on the
    source's side is louder, by the sine of the source azimuth relative to the heading.
    """
    del neighbors
    n = positions.shape[0]
    delta = positions[None, :, :] - positions[:, None, :]  # [r,s,2]
    bearing = np.arctan2(delta[..., 1], delta[..., 0])  # [r,s], counter-clockwise from +x
    heading_angle = np.arange(NUM_HEADINGS) * (np.pi / 2)
    azimuth = bearing[:, None, :] - heading_angle[None, :, None]  # [r,h,s], positive = to the left
    side = np.where(np.eye(n, dtype=bool)[:, None, :], 0.0, np.sin(azimuth))
    level = 1.0 / (1.0 + dist.astype(np.float32) * grid_size)  # [r,s]
    left = level[:, None, :] * (1.0 + 0.5 * side)
    right = level[:, None, :] * (1.0 - 0.5 * side)
    return np.stack([left, right], axis=-1).astype(np.float32)


def placeholder_top_down_map(positions: np.ndarray, neighbors: np.ndarray, grid_size: float, pixels_per_cell: int = 8):
    """(u8[Hm,Wm,3], f32[4]) a top-down picture (free cells light, the rest dark) and its extent.

    The extent is (x_min, x_max, y_min, y_max) in metres, for ``imshow(..., extent=...)`` with
    ``origin="upper"``.
    """
    del neighbors
    cells = np.round(positions / grid_size).astype(np.int64)
    lo = cells.min(axis=0) - 1
    hi = cells.max(axis=0) + 1
    w, h = (hi - lo + 1)
    img = np.full((h, w, 3), 40, dtype=np.uint8)
    col = cells[:, 0] - lo[0]
    row = hi[1] - cells[:, 1]  # image rows grow downwards, y grows upwards
    img[row, col] = 230
    img = np.repeat(np.repeat(img, pixels_per_cell, axis=0), pixels_per_cell, axis=1)
    extent = np.array(
        [(lo[0] - 0.5) * grid_size, (hi[0] + 0.5) * grid_size, (lo[1] - 0.5) * grid_size, (hi[1] + 0.5) * grid_size],
        dtype=np.float32,
    )
    return img, extent
