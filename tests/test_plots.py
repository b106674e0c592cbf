"""Pictures (fsaavn_jax/analysis/plots.py): trajectory plots and episode videos are drawn, decode to
frames of the expected size and show what they claim; ``evaluate --render`` writes them for real
episodes (one per recorded state)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from PIL import Image

from fsaavn_jax.analysis import plots
from fsaavn_jax.scenes import from_ascii
from fsaavn_jax.data import TINY_ROOM


@pytest.fixture(scope="module")
def room():
    return from_ascii(TINY_ROOM, grid_size=1.0, name="tiny_room", sample_rate=16000, image_size=32)


def _walk(scene, nodes):
    return scene.positions[np.asarray(nodes)]


def _has_colour(img: np.ndarray, hex_colour: str, tol: int = 40) -> bool:
    rgb = np.array([int(hex_colour[i : i + 2], 16) for i in (1, 3, 5)])
    return bool(np.any(np.all(np.abs(img[..., :3].astype(int) - rgb) < tol, axis=-1)))


def test_trajectory_png_shows_both_paths(room, tmp_path):
    agent, target = _walk(room, [0, 1, 2, 3, 8]), _walk(room, [14, 13, 12])
    path = plots.save_trajectory_png(str(tmp_path / "t.png"), room.top_down_map, room.map_extent, agent, target,
                                     "tiny_room: SPLT 0.500", grid_size=room.grid_size)
    with Image.open(path) as im:
        img = np.asarray(im.convert("RGB"))
    assert img.shape[1] == 700 and img.shape[0] >= 250  # 7 in wide at 100 dpi
    assert _has_colour(img, plots.AGENT_COLOUR) and _has_colour(img, plots.TARGET_COLOUR)
    # Without paths there is no blue: the colour comes from the drawing, not the map.
    empty = plots.trajectory_figure(room.top_down_map, room.map_extent, agent[:1], target[:1], "x")
    empty.axes[0].lines[0].set_data([], [])
    empty.axes[0].lines[1].set_data([], [])
    for line in empty.axes[0].lines[2:]:
        line.set_data([], [])
    empty.axes[0].get_legend().remove()
    assert not _has_colour(plots._canvas_rgb(empty), plots.AGENT_COLOUR)


def test_episode_frames_and_gif_round_trip(room, tmp_path):
    steps = 6
    agent = _walk(room, [0, 1, 2, 2, 3, 4, 4])
    target = _walk(room, [14, 14, 13, 13, 13, 12, 12])
    heading = np.array([0, 0, 0, 1, 0, 0, 0])
    rgb = np.asarray(room.rgb)[np.array([0, 1, 2, 2, 3, 4, 4]), 0]
    depth = np.asarray(room.depth)[np.array([0, 1, 2, 2, 3, 4, 4]), 0, ..., 0]
    rng = np.random.default_rng(0)
    spec = rng.random((steps + 1, 65, 26, 2)).astype(np.float32)
    actions = np.array([1, 1, 2, 3, 1, 0])
    frames = plots.episode_frames(room.top_down_map, room.map_extent, agent, heading, target, rgb, depth, spec,
                                  actions, "episode", grid_size=room.grid_size)
    assert frames.shape == (steps + 1,) + plots.FRAME_SHAPE and frames.dtype == np.uint8
    assert plots.FRAME_SHAPE == (360, 1280, 3)
    assert all(not np.array_equal(frames[i], frames[i + 1]) for i in range(steps))
    path = plots.write_gif(str(tmp_path / "e.gif"), frames, fps=4)
    back = plots.read_gif(path)
    assert back.shape == frames.shape
    # A 255-colour palette changes the pixels a little, not the picture.
    assert np.abs(back.astype(int) - frames.astype(int)).mean() < 4.0
    # Blind or depth-only episodes: the missing panels are drawn empty, the frame size is unchanged.
    blind = plots.episode_frames(room.top_down_map, room.map_extent, agent, heading, target, None, None, spec,
                                 actions, "blind", grid_size=room.grid_size)
    assert blind.shape == frames.shape
    with pytest.raises(ValueError, match="u8"):
        plots.write_gif(str(tmp_path / "bad.gif"), frames.astype(np.float32))


def test_evaluate_render_writes_a_picture_and_a_video_per_episode(tmp_path):
    """``evaluate_run(render=2)`` on an untrained tiny run: one PNG and one GIF with num_actions + 1
    frames of 1280 x 360 for each of the first two episodes of trial 0."""
    from test_evaluate import evaluate, make_run

    run_dir = make_run(tmp_path, "fsa")
    out = tmp_path / "eval"
    evaluate(run_dir, out, render=2)
    records = {(r["trial"], r["episode"]): r for r in map(json.loads, open(out / "episodes.jsonl"))}
    for e in range(2):
        png, gif = out / "render" / f"trial0_ep{e:04d}.png", out / "render" / f"trial0_ep{e:04d}.gif"
        with Image.open(png) as im:
            assert im.size[0] == 700
        frames = plots.read_gif(str(gif))
        assert frames.shape == (records[(0, e)]["num_actions"] + 1, 360, 1280, 3)
    assert not os.path.exists(out / "render" / "trial0_ep0002.png")


def test_learning_curves_add_up_the_attempts_of_a_resumed_run(experiment):
    """A metrics.csv whose clock restarted at each resume (files written before train.py continued
    it) is read with its attempts added up; a continuous clock is unchanged."""
    pl = experiment("plot_learning")
    np.testing.assert_allclose(pl.added_up([10, 20, 5, 15, 3, 4]), [10, 20, 25, 35, 38, 39])
    np.testing.assert_allclose(pl.added_up([1, 2, 3]), [1, 2, 3])


def test_learning_curves_of_a_short_run(tmp_path, experiment):
    """A run with fewer logged chunks than the smoothing window (a learning check's 10 rows at the
    default window of 10) keeps its length; values are the centred means, NaN chunks skipped."""
    pl = experiment("plot_learning")
    y = np.array([1.0, np.nan, 3.0, 5.0])
    np.testing.assert_allclose(pl.smooth(y, 3), [1.0, 2.0, 4.0, 4.0])
    # window 10 on 4 points: cut to 4, centred as np.convolve's "same" centres an even window
    # (points i-2..i+1): {1}, {1, 3}, {1, 3, 5}, {3, 5}
    np.testing.assert_allclose(pl.smooth(y, 10), [1.0, 2.0, 3.0, 4.0])
    rows = ["seed,update,env_steps,wall_s,SRT,SPLT,R_mean"]
    rows += [f"0,{u},{u * 512},{u * 50.0},{0.1 * u},{0.05 * u},{u - 1.0}" for u in range(1, 4)]
    (tmp_path / "metrics.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "curves.png"
    pl.plot([str(tmp_path)], ["run"], str(out), window=10)
    assert Image.open(out).size[0] > 100
