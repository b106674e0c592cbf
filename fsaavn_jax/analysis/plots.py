"""Pictures of evaluation episodes: trajectories on the top-down map (paper Fig. 5) and episode videos.

* ``trajectory_figure`` / ``save_trajectory_png``: the scene's top-down map with the agent's path
  (blue, as the paper's "shorter blue paths"), the moving target's path (red), both starts and ends,
  and the episode's SPLT in the title, like Fig. 5 and the appendix's trajectory figures.
* ``episode_frames`` / ``write_gif``: one frame per step, side by side: the egocentric RGB and depth
  views, the binaural spectrogram (left and right ear), and the map with the paths so far; the
  appendix's example navigation videos show the same views.

Coordinates follow ``scenes/scene.py``: positions are (x east, y north) in metres and the map covers
``map_extent = (x_min, x_max, y_min, y_max)``, drawn with ``imshow(origin="upper")``. Headings 0..3
face east, north, west, south. Everything draws with matplotlib's Agg canvas (no display, no
pyplot state); GIFs are written with Pillow.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from PIL import Image

from fsaavn_jax.conventions import ACTION_NAMES

AGENT_COLOUR = "#1f5fd6"
TARGET_COLOUR = "#d62728"
# Unit vectors of the four headings (east, north, west, south), as scene.HEADING_STEPS.
HEADING_VECTORS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
# Video frame: 12.8 x 3.6 inches at 100 dpi.
FRAME_INCHES = (12.8, 3.6)
FRAME_DPI = 100
FRAME_SHAPE = (int(FRAME_INCHES[1] * FRAME_DPI), int(FRAME_INCHES[0] * FRAME_DPI), 3)  # (H, W, 3)


def _draw_map(ax, top_down_map: np.ndarray, map_extent: Sequence[float]) -> None:
    x0, x1, y0, y1 = (float(v) for v in map_extent)
    ax.imshow(top_down_map, extent=(x0, x1, y0, y1), origin="upper", interpolation="nearest")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xticks([])
    ax.set_yticks([])


def _offset(xy: np.ndarray, grid_size: float, sign: float) -> np.ndarray:
    """The path shifted by a tenth of a grid cell, so agent and target paths on one node both show."""
    return np.asarray(xy, dtype=np.float64) + sign * 0.1 * float(grid_size)


def draw_trajectory(ax, top_down_map: np.ndarray, map_extent: Sequence[float], agent_xy: np.ndarray,
                    target_xy: np.ndarray, grid_size: float = 1.0, legend: bool = True) -> None:
    """Draw the map, the agent's path f[L,2] and the target's path f[L,2] (metres) on ``ax``."""
    _draw_map(ax, top_down_map, map_extent)
    a = _offset(agent_xy, grid_size, -1.0)
    t = _offset(target_xy, grid_size, +1.0)
    ax.plot(t[:, 0], t[:, 1], "-", color=TARGET_COLOUR, lw=2.0, alpha=0.8, label="target path")
    ax.plot(a[:, 0], a[:, 1], "-", color=AGENT_COLOUR, lw=2.5, alpha=0.9, label="agent path")
    ax.plot(*a[0], "o", ms=9, mfc="white", mec=AGENT_COLOUR, mew=2.5, label="agent start")
    ax.plot(*a[-1], "o", ms=9, color=AGENT_COLOUR, mec="white", mew=1.0, label="agent end")
    ax.plot(*t[0], "*", ms=13, mfc="white", mec=TARGET_COLOUR, mew=1.5, label="target start")
    ax.plot(*t[-1], "*", ms=14, color=TARGET_COLOUR, mec="white", mew=0.8, label="target end")
    if legend:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


def trajectory_figure(top_down_map: np.ndarray, map_extent: Sequence[float], agent_xy: np.ndarray,
                      target_xy: np.ndarray, title: str, grid_size: float = 1.0, width_in: float = 7.0) -> Figure:
    """A figure of one episode on the scene's map (Fig. 5 style); the SPLT belongs in ``title``.

    Args:
      top_down_map: u8[Hm,Wm,3]; map_extent: f32[4] (x_min, x_max, y_min, y_max) metres.
      agent_xy, target_xy: f[L+1,2] positions (metres) before each step and after the last.
    """
    x0, x1, y0, y1 = (float(v) for v in map_extent)
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    map_w = width_in * 0.72
    fig = Figure(figsize=(width_in, max(2.5, map_w * aspect + 0.8)), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.02, 0.04, 0.70, 0.84))
    draw_trajectory(ax, top_down_map, map_extent, agent_xy, target_xy, grid_size)
    fig.suptitle(title, fontsize=9, wrap=True)
    return fig


def save_trajectory_png(path: str, top_down_map, map_extent, agent_xy, target_xy, title: str,
                        grid_size: float = 1.0) -> str:
    """Write ``trajectory_figure`` to ``path`` (PNG); returns the path."""
    fig = trajectory_figure(top_down_map, map_extent, agent_xy, target_xy, title, grid_size)
    fig.savefig(path, format="png")
    return path


def _canvas_rgb(fig: Figure) -> np.ndarray:
    canvas = fig.canvas
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def episode_frames(top_down_map: np.ndarray, map_extent: Sequence[float], agent_xy: np.ndarray,
                   heading: np.ndarray, target_xy: np.ndarray, rgb: np.ndarray | None, depth: np.ndarray | None,
                   spectrogram: np.ndarray, actions: np.ndarray, title: str, grid_size: float = 1.0) -> np.ndarray:
    """u8[L+1, 360, 1280, 3]: one frame per state of an episode (``FRAME_SHAPE``).

    Args:
      agent_xy, target_xy: f[L+1,2] metres; heading: i[L+1] (0..3).
      rgb: u8[L+1,H,W,3] or None; depth: f[L+1,H,W] in [0,1] or None (the panel then says so).
      spectrogram: f[L+1,65,F,2] the binaural observation at each state.
      actions: i[L] the action taken from each state (the last frame has none).
    """
    steps = len(agent_xy)
    fig = Figure(figsize=FRAME_INCHES, dpi=FRAME_DPI)
    FigureCanvasAgg(fig)
    fig.suptitle(title, fontsize=9)
    ax_rgb = fig.add_axes((0.005, 0.05, 0.2, 0.78))
    ax_depth = fig.add_axes((0.21, 0.05, 0.2, 0.78))
    ax_l = fig.add_axes((0.425, 0.47, 0.22, 0.36))
    ax_r = fig.add_axes((0.425, 0.05, 0.22, 0.36))
    ax_map = fig.add_axes((0.66, 0.05, 0.335, 0.78))
    for ax in (ax_rgb, ax_depth, ax_l, ax_r):
        ax.set_xticks([])
        ax.set_yticks([])
    im_rgb = ax_rgb.imshow(rgb[0] if rgb is not None else np.zeros((2, 2, 3), np.uint8))
    ax_rgb.set_title("RGB" if rgb is not None else "RGB (none)", fontsize=8)
    im_depth = ax_depth.imshow(depth[0] if depth is not None else np.zeros((2, 2)), cmap="gray", vmin=0.0, vmax=1.0)
    ax_depth.set_title("depth (black 0 m, white 10 m)" if depth is not None else "depth (none)", fontsize=8)
    spec = np.asarray(spectrogram, dtype=np.float32)
    # The values (log1p of STFT magnitudes) span many decades, most of the energy in a few low bins: a
    # logarithmic colour scale over the whole episode shows the rest, and the change as the agent moves.
    vmax = float(spec.max()) if spec.size and spec.max() > 0 else 1.0
    norm = LogNorm(vmin=max(vmax * 1e-5, 1e-9), vmax=vmax, clip=True)
    im_l = ax_l.imshow(spec[0, :, :, 0], origin="lower", aspect="auto", cmap="magma", norm=norm)
    im_r = ax_r.imshow(spec[0, :, :, 1], origin="lower", aspect="auto", cmap="magma", norm=norm)
    ax_l.set_title("spectrogram (log colour): left ear", fontsize=8)
    ax_r.text(0.02, 0.9, "right ear", color="white", fontsize=7, transform=ax_r.transAxes)
    _draw_map(ax_map, top_down_map, map_extent)
    a = _offset(agent_xy, grid_size, -1.0)
    t = _offset(target_xy, grid_size, +1.0)
    (t_line,) = ax_map.plot([], [], "-", color=TARGET_COLOUR, lw=1.8, alpha=0.8)
    (a_line,) = ax_map.plot([], [], "-", color=AGENT_COLOUR, lw=2.2, alpha=0.9)
    ax_map.plot(*a[0], "o", ms=7, mfc="white", mec=AGENT_COLOUR, mew=2.0)
    (t_dot,) = ax_map.plot([], [], "*", ms=12, color=TARGET_COLOUR, mec="white", mew=0.6)
    (a_dot,) = ax_map.plot([], [], "o", ms=7, color=AGENT_COLOUR, mec="white", mew=0.8)
    x0, x1 = float(map_extent[0]), float(map_extent[1])
    arrow_len = max(0.6 * float(grid_size), 0.05 * (x1 - x0))
    arrow = None
    step_text = ax_map.text(0.01, 1.02, "", transform=ax_map.transAxes, fontsize=8)
    frames = np.empty((steps,) + FRAME_SHAPE, np.uint8)
    for i in range(steps):
        if rgb is not None:
            im_rgb.set_data(rgb[i])
        if depth is not None:
            im_depth.set_data(depth[i])
        im_l.set_data(spec[i, :, :, 0])
        im_r.set_data(spec[i, :, :, 1])
        t_line.set_data(t[: i + 1, 0], t[: i + 1, 1])
        a_line.set_data(a[: i + 1, 0], a[: i + 1, 1])
        t_dot.set_data([t[i, 0]], [t[i, 1]])
        a_dot.set_data([a[i, 0]], [a[i, 1]])
        if arrow is not None:
            arrow.remove()
        dx, dy = HEADING_VECTORS[int(heading[i]) % 4] * arrow_len
        arrow = ax_map.arrow(a[i, 0], a[i, 1], dx, dy, width=0.15 * arrow_len, color=AGENT_COLOUR,
                             length_includes_head=True)
        nxt = ACTION_NAMES[int(actions[i])] if i < len(actions) and int(actions[i]) >= 0 else "end"
        step_text.set_text(f"step {i}/{steps - 1}, next action: {nxt}")
        img = _canvas_rgb(fig)
        if img.shape != FRAME_SHAPE:
            raise RuntimeError(f"matplotlib drew a {img.shape} frame, expected {FRAME_SHAPE}")
        frames[i] = img
    return frames


def write_gif(path: str, frames: np.ndarray, fps: float = 4.0) -> str:
    """Write u8[T,H,W,3] frames as a looping GIF (Pillow, adaptive palette); returns the path."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"frames must be u8[T,H,W,3] with T >= 1, got {frames.dtype}{list(frames.shape)}")
    images = [Image.fromarray(f).quantize(colors=255, method=Image.Quantize.MEDIANCUT) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0,
                   optimize=False, disposal=1)
    return path


def read_gif(path: str) -> np.ndarray:
    """u8[T,H,W,3] the frames of a GIF (to check what ``write_gif`` wrote)."""
    with Image.open(path) as im:
        out = []
        for i in range(im.n_frames):
            im.seek(i)
            out.append(np.asarray(im.convert("RGB")))
    return np.stack(out)
