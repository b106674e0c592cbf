"""EpisodeTable: its checks against a bank, and how its geodesics agree with the bank's graph."""

import math

import numpy as np
import pytest

from fsaavn_jax.scenes import SceneBank, from_ascii
from fsaavn_jax.scenes.episodes import EpisodeTable


@pytest.fixture(scope="module")
def corridor_and_room():
    # Slot 0: a 5-cell corridor on a 1 m grid (nodes 0..4 west to east). Slot 1: a 3x3 room on a
    # 0.5 m grid, where the 4-connected path between opposite corners is 4 hops = 2 m against a
    # straight-line navmesh geodesic of sqrt(2) m.
    corridor = from_ascii("#######\n#.....#\n#######", grid_size=1.0, image_size=4)
    room = from_ascii("#####\n#...#\n#...#\n#...#\n#####", grid_size=0.5, image_size=4)
    return SceneBank.stack([corridor, room]), corridor, room


def _rows(*episodes):
    return [dict(scene=s, start_node=a, start_heading=0, goal_node=g, sound=0, geodesic=d) for s, a, g, d in episodes]


def test_geodesic_agreement_by_hand(corridor_and_room):
    bank, corridor, room = corridor_and_room
    far = int(np.argmax(room.dist[0]))  # the corner opposite node 0
    assert room.dist[0, far] == 4
    table = EpisodeTable.from_rows(_rows(
        (0, 0, 4, 4.0),            # graph 4 m, file 4 m: ratio 1, within a step
        (0, 1, 3, 2.5),            # graph 2 m: ratio 0.8, off by 0.5 m <= 1 m step
        (1, 0, far, math.sqrt(2)),  # graph 2 m: ratio sqrt(2), off by 0.59 m > 0.5 m step
        (0, 0, 2, float("nan")),   # no geodesic in the file: left out
        (0, 0, 1, 0.0),            # zero geodesic: left out (no ratio)
    ))
    got = table.geodesic_agreement(bank)
    ratios = np.array([1.0, 0.8, 2.0 / math.sqrt(2)])
    assert got["episodes"] == 5 and got["with_geodesic"] == 3
    assert got["ratio_median"] == pytest.approx(1.0)
    assert got["ratio_p5"] == pytest.approx(np.percentile(ratios, 5))
    assert got["ratio_p95"] == pytest.approx(np.percentile(ratios, 95))
    assert got["within_one_step"] == pytest.approx(2 / 3)


def test_geodesic_agreement_without_geodesics_is_nan(corridor_and_room):
    bank = corridor_and_room[0]
    got = EpisodeTable.from_rows(_rows((0, 0, 4, float("nan")))).geodesic_agreement(bank)
    assert got["with_geodesic"] == 0 and math.isnan(got["ratio_median"]) and math.isnan(got["within_one_step"])


def test_check_matches_names_the_bad_episode(corridor_and_room):
    bank = corridor_and_room[0]
    EpisodeTable.from_rows(_rows((0, 0, 4, 4.0), (1, 0, 8, 1.0))).check_matches(bank)
    with pytest.raises(ValueError, match="episode 1 does not fit the bank"):
        EpisodeTable.from_rows(_rows((0, 0, 4, 4.0), (0, 0, 5, 1.0))).check_matches(bank)
    with pytest.raises(ValueError, match="episode 0: scene slot out of range"):
        EpisodeTable.from_rows(_rows((2, 0, 1, 1.0))).check_matches(bank)
