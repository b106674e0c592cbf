"""The Scene contract: derived graph tables, validation errors, ASCII maps and the SceneBank."""

from collections import deque

import numpy as np
import pytest

from fsaavn_jax.scenes import Scene, SceneBank, SceneError, builtin_scenes, from_ascii, parse_ascii
from fsaavn_jax.scenes.scene import UNREACHABLE

# An L-shaped corridor: (0,0)-(1,0)-(2,0) and (2,0)-(2,1) in cells of 0.5 m.
L_POS = np.array([[0, 0], [0.5, 0], [1.0, 0], [1.0, 0.5]])
L_EDGES = np.array([[0, 1], [1, 2], [2, 3]])


def l_scene(**kw):
    return Scene.from_graph(L_POS, L_EDGES, 0.5, name="L", image_size=8, **kw)


def test_from_graph_derives_neighbors_dist_next_hop_by_hand():
    s = l_scene()
    # Headings: 0 east (+x), 1 north (+y), 2 west, 3 south.
    np.testing.assert_array_equal(
        s.neighbors, [[1, -1, -1, -1], [2, -1, 0, -1], [-1, 3, 1, -1], [-1, -1, -1, 2]]
    )
    np.testing.assert_array_equal(s.dist, [[0, 1, 2, 3], [1, 0, 1, 2], [2, 1, 0, 1], [3, 2, 1, 0]])
    np.testing.assert_array_equal(s.next_hop, [[0, 1, 1, 1], [0, 1, 2, 2], [1, 1, 2, 3], [2, 2, 2, 3]])
    # From node 0 facing east, reaching node 3 takes F, F, LEFT, F = 4 actions; facing west it
    # costs two extra turns first.
    assert s.action_dist[0, 0, 3] == 4
    assert s.action_dist[0, 2, 3] == 6
    assert s.action_dist[0, 1, 1] == 2  # RIGHT then FORWARD
    assert s.action_dist[2, 3, 2] == 0


def _bfs_actions(neighbors, node, heading, goal):
    """Independent breadth-first search over (node, heading) states."""
    seen = {(node, heading)}
    q = deque([(node, heading, 0)])
    while q:
        n, h, d = q.popleft()
        if n == goal:
            return d
        nxt = [(n, (h + 1) % 4), (n, (h - 1) % 4)]
        if neighbors[n, h] >= 0:
            nxt.append((int(neighbors[n, h]), h))
        for st in nxt:
            if st not in seen:
                seen.add(st)
                q.append((*st, d + 1))
    return None


def test_action_dist_matches_breadth_first_search():
    s = builtin_scenes("replica", image_size=8)[1]
    rng = np.random.default_rng(0)
    for _ in range(200):
        n, h, g = rng.integers(s.num_nodes), rng.integers(4), rng.integers(s.num_nodes)
        assert s.action_dist[n, h, g] == _bfs_actions(s.neighbors, n, h, g)


def test_next_hop_walks_shortest_paths():
    s = builtin_scenes("mp3d", image_size=8)[0]
    rng = np.random.default_rng(1)
    for _ in range(100):
        i, j = rng.integers(s.num_nodes, size=2)
        hops, cur = 0, i
        while cur != j:
            nxt = s.next_hop[cur, j]
            assert nxt in s.neighbors[cur]  # one edge at a time
            assert s.dist[nxt, j] == s.dist[cur, j] - 1
            cur, hops = nxt, hops + 1
        assert hops == s.dist[i, j]


def test_disconnected_graph_keeps_largest_component_and_warns():
    pos = np.concatenate([L_POS, [[5.0, 5.0], [5.5, 5.0]]])
    edges = np.concatenate([L_EDGES, [[4, 5]]])
    with pytest.warns(UserWarning, match="keeping the largest.*2 dropped"):
        s = Scene.from_graph(pos, edges, 0.5, image_size=8)
    assert s.num_nodes == 4
    np.testing.assert_array_equal(s.node_ids, [0, 1, 2, 3])


def test_tables_are_subset_to_the_kept_component():
    pos = np.concatenate([[[9.0, 9.0]], L_POS])  # an isolated node first
    edges = L_EDGES + 1
    n = len(pos)
    depth = np.linspace(0, 1, n * 4 * 4 * 4, dtype=np.float32).reshape(n, 4, 4, 4, 1)
    with pytest.warns(UserWarning):
        s = Scene.from_graph(pos, edges, 0.5, depth=depth, rgb=np.zeros((n, 4, 4, 4, 3), np.uint8))
    np.testing.assert_array_equal(s.depth, depth[1:])
    np.testing.assert_array_equal(s.node_ids, [1, 2, 3, 4])


@pytest.mark.parametrize(
    "pos, edges, grid, match",
    [
        (np.array([[0, 0], [np.nan, 0]]), [[0, 1]], 0.5, "NaN"),
        (np.array([[0, 0], [0.5, 0.5]]), [[0, 1]], 0.5, "not one 0.5 m grid step"),  # diagonal
        (np.array([[0, 0], [1.0, 0]]), [[0, 1]], 0.5, "not one 0.5 m grid step"),  # two cells
        (np.array([[0, 0], [0.3, 0]]), [[0, 1]], 0.5, "not on the 0.5 m grid"),
        (np.array([[0, 0], [0.5, 0]]), [[0, 2]], 0.5, r"edge endpoints must lie in \[0, 2\)"),
        (np.array([[0, 0], [0.5, 0]]), [[1, 1]], 0.5, "self-loop"),
        (np.array([[0, 0], [0, 0], [0.5, 0]]), [[0, 2]], 0.5, "more than one node"),
        (np.array([[0, 0, 0], [0.5, 0, 0]]), [[0, 1]], 0.5, r"shape \[N,2\]"),
        (np.array([[0, 0], [0.5, 0]]), [[0, 1, 2]], 0.5, r"shape \[E,2\]"),
        (np.array([[0, 0], [0.5, 0]]), [[0, 1]], 0.0, "grid_size must be a positive"),
        (np.array([[0, 0], [0.5, 0]]), np.zeros((0, 2), int), 0.5, "at least two connected nodes"),
        (np.array([[0, 0], [0.5, 0]]), [[0.0, 0.5]], 0.5, "integer node indices"),
    ],
)
def test_malformed_graphs_are_refused_with_a_clear_error(pos, edges, grid, match):
    with pytest.raises(SceneError, match=match):
        Scene.from_graph(pos, edges, grid, name="bad", image_size=8)


def test_malformed_tables_are_refused():
    n = len(L_POS)
    with pytest.raises(SceneError, match=r"depth must lie in \[0,1\]"):
        l_scene(depth=np.full((n, 4, 8, 8, 1), 2.0, np.float32))
    with pytest.raises(SceneError, match="depth contains NaN"):
        l_scene(depth=np.full((n, 4, 8, 8, 1), np.nan, np.float32))
    with pytest.raises(SceneError, match="rgb must have dtype uint8"):
        l_scene(rgb=np.zeros((n, 4, 8, 8, 3), np.float32))
    with pytest.raises(SceneError, match="rgb must have shape"):
        l_scene(rgb=np.zeros((n, 4, 8, 9, 3), np.uint8))
    with pytest.raises(SceneError, match="one entry per input node"):
        l_scene(depth=np.zeros((n - 1, 4, 8, 8, 1), np.float32))
    with pytest.raises(SceneError, match="binaural_gain must be finite"):
        l_scene(binaural_gain=np.full((n, 4, n, 2), -1.0, np.float32))


def test_validate_catches_inconsistent_tables_in_a_directly_built_scene():
    import dataclasses

    s = l_scene()
    bad_dist = s.dist.copy()
    bad_dist[0, 3] = 1
    with pytest.raises(SceneError, match="dist disagrees"):
        dataclasses.replace(s, dist=bad_dist).validate()
    bad_nb = s.neighbors.copy()
    bad_nb[0, 1] = 3  # north of node 0 is not node 3
    with pytest.raises(SceneError, match="one grid step"):
        dataclasses.replace(s, neighbors=bad_nb).validate()
    with pytest.raises(SceneError, match="next_hop must have dtype int32"):
        dataclasses.replace(s, next_hop=s.next_hop.astype(np.int64)).validate()


def test_from_ascii_layout_and_errors():
    s = from_ascii("#####\n#...#\n#.#.#\n#####", grid_size=1.0, image_size=8)
    # Free cells: row 1 (north) has three, row 2 has two; positions have y growing north.
    assert s.num_nodes == 5
    assert {tuple(p) for p in s.positions} == {(1, 2), (2, 2), (3, 2), (1, 1), (3, 1)}
    assert s.dist.max() == 4  # (1,1) -> (1,2) -> (2,2) -> (3,2) -> (3,1)
    with pytest.raises(SceneError, match="unknown characters"):
        parse_ascii("#.x#")
    with pytest.raises(SceneError, match="different lengths"):
        parse_ascii("###\n#..#")
    with pytest.raises(SceneError, match="empty"):
        parse_ascii("\n\n")


def test_placeholder_tables_have_contract_shapes_and_ranges():
    s = builtin_scenes("replica", image_size=16)[0]
    n = s.num_nodes
    assert s.depth.shape == (n, 4, 16, 16, 1) and s.depth.dtype == np.float32
    assert 0 <= s.depth.min() and s.depth.max() <= 1
    assert s.rgb.shape == (n, 4, 16, 16, 3) and s.rgb.dtype == np.uint8
    assert s.sample_rate == 44100 and builtin_scenes("mp3d", image_size=8)[0].sample_rate == 16000
    # Facing a wall one node ahead shows nearer depth at the image centre than facing a long run.
    run_ahead = np.array([_run(s.neighbors, i, h) for i in range(n) for h in range(4)]).reshape(n, 4)
    centre = s.depth[:, :, 8, 8, 0]
    short, long_ = np.unravel_index(run_ahead.argmin(), run_ahead.shape), np.unravel_index(
        run_ahead.argmax(), run_ahead.shape
    )
    assert centre[short] < centre[long_]
    # The ear facing the source is louder: a source straight to the left (heading east, source north).
    g = s.binaural_gain
    r = int(np.flatnonzero(s.neighbors[:, 1] >= 0)[0])
    src = s.neighbors[r, 1]
    assert g[r, 0, src, 0] > g[r, 0, src, 1]  # facing east, the source is on the left
    assert g[r, 2, src, 1] > g[r, 2, src, 0]  # facing west, it is on the right
    np.testing.assert_allclose(g[r, 1, src, 0], g[r, 1, src, 1])  # facing it, both ears equal


def _run(nb, n, h):
    k = 0
    while nb[n, h] >= 0:
        n, k = nb[n, h], k + 1
    return k


def test_scene_bank_pads_and_masks():
    scenes = builtin_scenes("replica", image_size=8)
    bank = SceneBank.stack(scenes, max_nodes=110, num_slots=3)
    n0, n1 = scenes[0].num_nodes, scenes[1].num_nodes
    assert bank.depth.shape == (3, 110, 4, 8, 8, 1)
    np.testing.assert_array_equal(np.asarray(bank.num_nodes), [n0, n1, 0])
    np.testing.assert_array_equal(np.asarray(bank.scene_mask), [True, True, False])
    assert np.asarray(bank.node_mask[1]).sum() == n1
    np.testing.assert_array_equal(np.asarray(bank.dist[1, :n1, :n1]), scenes[1].dist)
    assert np.all(np.asarray(bank.dist[1, n1:]) == UNREACHABLE)
    assert np.all(np.asarray(bank.neighbors[1, n1:]) == -1)
    # Padded next hops never leave the node they are asked about.
    nh = np.asarray(bank.next_hop[1])
    assert np.all(nh[n1:] == np.arange(n1, 110)[:, None])
    assert np.all(nh[:n1, n1:] == np.arange(n1)[:, None])


def test_scene_bank_refuses_mismatched_scenes():
    a = builtin_scenes("replica", image_size=8)
    with pytest.raises(SceneError, match="different image sizes"):
        SceneBank.stack([a[0], builtin_scenes("replica", image_size=16)[1]])
    with pytest.raises(SceneError, match="different sample rates"):
        SceneBank.stack([a[0], builtin_scenes("mp3d", image_size=8)[0]])
    with pytest.raises(SceneError, match="more than max_nodes"):
        SceneBank.stack(a, max_nodes=10)
    with pytest.raises(SceneError, match="do not fit"):
        SceneBank.stack(a, num_slots=1)
    with pytest.raises(SceneError, match="at least one scene"):
        SceneBank.stack([])
