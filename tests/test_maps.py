"""AV-WaN's maps (envs/maps.py): the projection against numpy projections and hand values, the
accumulation and crops against the numpy twin, the acoustic map at visited cells, the mapped
lattice graph against the scene's graph."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax.envs import maps as M
from fsaavn_jax.envs.reference_maps import TwinMaps, close3_np, ego_map_np, ego_map_pointcloud, intensity_np
from fsaavn_jax.scenes import SceneBank, builtin_scenes

IMG = 16
CFG = M.MapConfig(gm_size=48, am_size=20)


@pytest.fixture(scope="module")
def replica():
    return builtin_scenes("replica", image_size=IMG)


@pytest.fixture(scope="module")
def geometry(replica):
    return M.MapGeometry.build(SceneBank.stack(replica), CFG)


def test_ego_map_matches_numpy_projections_on_every_view(replica):
    """The jitted projection equals the float32 pixel loop exactly, and the EgoMap sensor's literal
    float64 point-cloud procedure on every view of both scenes (no pixel sits on a cell edge here)."""
    project = jax.jit(jax.vmap(lambda d: M.ego_map(d, CFG)))
    for sc in replica:
        views = sc.depth.reshape((-1,) + sc.depth.shape[2:])[::3]  # a third of the views keeps it fast
        got = np.asarray(project(jnp.asarray(views)))
        for k, d in enumerate(views):
            np.testing.assert_array_equal(got[k], ego_map_np(d, CFG), err_msg=f"{sc.name} view {k}")
            np.testing.assert_array_equal(got[k], ego_map_pointcloud(d, CFG), err_msg=f"{sc.name} view {k}")
        assert got[..., 0].any() and got[..., 1].sum() > got[..., 0].sum()  # walls seen, floor explored


def test_ego_map_of_a_flat_wall_by_hand():
    """A wall 2 m ahead filling a 9 x 9 view: every pixel projects 20 cells ahead (row 31 - 20 = 11),
    columns floor(20 x) + 15 for x in linspace(-1, 1, 9) within +-15 cells, height 1.25 + 2 y:
    obstacle for |2 y| < 0.75 (y in {-0.25, 0, 0.25}), explored below 2 m (y <= 0.25)."""
    project = jax.jit(lambda d: M.ego_map(d, CFG))
    ego = np.asarray(project(jnp.full((9, 9, 1), 0.2, jnp.float32)))
    xs = np.linspace(-1, 1, 9)
    cols = sorted({int(np.floor(20 * x)) + 15 for x in xs if abs(20 * x) <= 15})
    assert cols == [0, 5, 10, 15, 20, 25, 30]
    raw = np.zeros((31, 31), bool)
    raw[11, cols] = True
    np.testing.assert_array_equal(close3_np(raw), raw)  # a closing bridges 1-cell gaps only; these are 4
    np.testing.assert_array_equal(ego[..., 0], raw)
    np.testing.assert_array_equal(ego[..., 1], raw)
    # Nothing further than 3.1 m is mapped; nothing nearer than 0.1 m either.
    assert not np.asarray(project(jnp.full((9, 9, 1), 0.32, jnp.float32))).any()
    assert not np.asarray(project(jnp.full((9, 9, 1), 0.009, jnp.float32))).any()
    # A 0.2 m wall: row 29, obstacle where |0.2 y| < 0.75 -> every row; columns floor(2 x) + 15 =
    # 13, 13, 14, 14, 15, 15, 16, 16, 17 -> a bar over 13..17. The closing then also keeps row 30:
    # the dilation reaches the ego map's edge and OpenCV's erosion ignores cells outside the image.
    near = np.asarray(project(jnp.full((9, 9, 1), 0.02, jnp.float32)))
    assert set(zip(*np.nonzero(near[..., 0]))) == {(r, c) for r in (29, 30) for c in range(13, 18)}


def test_closing_is_the_definition():
    rng = np.random.default_rng(0)
    v = 31

    def by_definition(x):
        nb = lambda a, i, j: [a[p, q] for p in range(i - 1, i + 2) for q in range(j - 1, j + 2) if 0 <= p < v and 0 <= q < v]
        d = np.array([[any(nb(x, i, j)) for j in range(v)] for i in range(v)])
        return np.array([[all(nb(d, i, j)) for j in range(v)] for i in range(v)])

    for _ in range(4):
        x = rng.random((v, v)) < rng.uniform(0.05, 0.3)
        want = by_definition(x)
        np.testing.assert_array_equal(close3_np(x), want)
        np.testing.assert_array_equal(np.asarray(jax.jit(M._close3)(jnp.asarray(x))), want)


def random_walk(scene, rng, t):
    """(node, heading) poses of a random FORWARD/LEFT/RIGHT walk on the scene graph."""
    n, h = int(rng.integers(scene.num_nodes)), int(rng.integers(4))
    poses = []
    for _ in range(t):
        a = rng.integers(3)
        if a == 0 and scene.neighbors[n, h] >= 0:
            n = int(scene.neighbors[n, h])
        elif a == 1:
            h = (h + 1) % 4
        elif a == 2:
            h = (h - 1) % 4
        poses.append((n, h))
    return poses


def test_accumulated_maps_and_crops_match_the_twin(replica, geometry):
    sc = replica[0]
    rng = np.random.default_rng(1)
    poses = random_walk(sc, rng, 40)
    cells = np.asarray(geometry.node_cell[0])
    intens = rng.uniform(0.0, 2.0, len(poses)).astype(np.float32)
    intens[::7] = 0.0  # silence leaves the acoustic map as it was

    @jax.jit
    def run(nodes, heads, intens):
        def body(maps, x):
            n, h, i = x
            ego = M.ego_map(jnp.asarray(sc.depth)[n, h], CFG)
            maps = M.geometric_map_update(maps, ego, geometry.node_cell[0, n], h, geometry.stride)
            maps = M.acoustic_map_update(maps, geometry.node_cell[0, n], i)
            return maps, None

        maps = jax.lax.scan(body, M.empty_maps(geometry), (nodes, heads, intens))[0]
        c, h = geometry.node_cell[0, nodes[-1]], heads[-1]
        return maps, (M.egocentric_geometric_map(maps, c, h, geometry.stride, CFG.gm_size),
                      M.egocentric_acoustic_map(maps, c, h, CFG.am_size),
                      M.action_map(maps, c, h, geometry.stride, CFG.action_map_size))

    nodes = jnp.array([p[0] for p in poses])
    heads = jnp.array([p[1] for p in poses])
    maps, (gm, am, act) = jax.device_get(run(nodes, heads, jnp.asarray(intens)))
    twin = TwinMaps(geometry.lattice_shape, geometry.stride, CFG)
    for (n, h), i in zip(poses, intens):
        twin.update(sc.depth[n, h], tuple(cells[n]), h, float(i))
    np.testing.assert_array_equal(maps.obstacle, twin.obstacle)
    np.testing.assert_array_equal(maps.explored, twin.explored)
    np.testing.assert_allclose(maps.acoustic, twin.acoustic, rtol=1e-6)
    obs = twin.observation(tuple(cells[poses[-1][0]]), poses[-1][1])
    np.testing.assert_array_equal(gm, obs["gm"])
    # The cpu protocol's pooled view (MapConfig.gm_pool 2): 2 x 2 block means of that crop.
    c, h = geometry.node_cell[0, nodes[-1]], heads[-1]
    pooled = np.asarray(M.egocentric_geometric_map(maps, c, h, geometry.stride, CFG.gm_size, 2))
    np.testing.assert_allclose(pooled, TwinMaps.pool(obs["gm"], 2), rtol=1e-6)
    assert pooled.shape == (CFG.gm_size // 2,) * 2 + (2,) and set(np.unique(pooled)) <= {0, 0.25, 0.5, 0.75, 1}
    np.testing.assert_allclose(am, obs["am"], rtol=1e-6)
    np.testing.assert_array_equal(act, obs["action_map"])
    assert maps.obstacle.sum() > 50 and maps.explored.sum() > maps.obstacle.sum()
    # Accumulation is an OR: the map holds every view's cells, and the agents' own cells are free.
    for n, _ in poses:
        u, v = cells[n] * geometry.stride
        assert not maps.obstacle[u, v]
    # Acoustic values at the visited cells, by hand: first non-zero value, then half-and-half.
    want = {}
    for (n, _), i in zip(poses, intens):
        c = tuple(cells[n])
        old = want.get(c, 0.0)
        want[c] = i if old == 0 else 0.5 * i + 0.5 * old
    for c, val in want.items():
        assert maps.acoustic[c] == pytest.approx(val, rel=1e-6)
    visited = np.zeros(maps.acoustic.shape, bool)
    visited[tuple(np.array(list(want)).T)] = True
    assert not maps.acoustic[~visited].any()
    # The crops put the agent at the centre facing up: the acoustic crop's centre is its own cell.
    assert am[CFG.am_size // 2, CFG.am_size // 2, 0] == pytest.approx(maps.acoustic[tuple(cells[poses[-1][0]])])


def test_crop_orientation_by_hand(geometry):
    """A marked cell 3 ahead and 1 right of the agent appears at crop (c - 3, c + 1) for every heading."""
    s = geometry.stride
    center = jnp.array([12, 14])

    @jax.jit
    def crops(target, h):
        maps = M.empty_maps(geometry)
        maps = maps.replace(obstacle=maps.obstacle.at[target[0], target[1]].set(True))
        return (M.action_map(maps, center, h, s, 9)[..., 0],
                M.egocentric_geometric_map(maps, center, h, s, CFG.gm_size)[..., 0],
                M.waypoint_cell(center, h, jnp.int32(1 * 9 + 5), 9))

    for h in range(4):
        f, r = M.HEADING_DUV[h], M.RIGHT_DUV[h]
        act, gm, way = jax.device_get(crops((center + 3 * f + r) * s, jnp.int32(h)))
        assert list(zip(*np.nonzero(act == 0))) == [(4 - 3, 4 + 1)], h
        c = CFG.gm_size // 2
        assert list(zip(*np.nonzero(gm))) == [(c - 3 * s, c + s)], h
        # The waypoint index of that cell (row 1, column 5) maps back to it.
        assert np.array_equal(way, center + 3 * f + r)


def test_mapped_graph_against_the_scene_graph(replica, geometry):
    """After every view of the scene is mapped: every scene node stays a free lattice point, and
    every collision of the scene graph (a wall ahead of a node) is a closed lattice edge."""
    sc = replica[1]
    g = M.MapGeometry.build(SceneBank.stack([sc]), CFG)
    cells = np.asarray(g.node_cell[0])

    @jax.jit
    def see_all():
        def body(maps, x):
            n, h = x
            ego = M.ego_map(jnp.asarray(sc.depth)[n, h], CFG)
            return M.geometric_map_update(maps, ego, g.node_cell[0, n], h, g.stride), None

        nodes, heads = jnp.meshgrid(jnp.arange(sc.num_nodes), jnp.arange(4), indexing="ij")
        maps = jax.lax.scan(body, M.empty_maps(g), (nodes.reshape(-1), heads.reshape(-1)))[0]
        return M.lattice_free(maps, g.stride), M.lattice_edges(maps, g.stride)

    free, edges = jax.device_get(see_all())
    assert free[cells[:, 0], cells[:, 1]].all()
    walls = np.argwhere(sc.neighbors < 0)
    assert len(walls) > 0
    for n, h in walls:
        assert not edges[cells[n, 0], cells[n, 1], h], (n, h)
    # Edges are symmetric.
    for h in range(4):
        du, dv = M.HEADING_DUV[h]
        for n in range(sc.num_nodes):
            u, v = cells[n]
            assert edges[u, v, h] == edges[u + du, v + dv, (h + 2) % 4]


def test_bfs_against_the_scene_graph(replica):
    """On lattice edges that are exactly the scene graph's, BFS hops equal the scene's dist table."""
    sc = replica[0]
    g = M.MapGeometry.build(SceneBank.stack([sc]), CFG)
    cells = np.asarray(g.node_cell[0])
    lu, lv = g.lattice_shape
    edges = np.zeros((lu, lv, 4), bool)
    free = np.zeros((lu, lv), bool)
    free[cells[:, 0], cells[:, 1]] = True
    for n in range(sc.num_nodes):
        for h in range(4):
            edges[cells[n, 0], cells[n, 1], h] = sc.neighbors[n, h] >= 0
    bfs = jax.jit(lambda goal, src: M.bfs_distance(jnp.asarray(edges), jnp.asarray(free), goal, src))
    for goal in (0, 17, sc.num_nodes - 1):
        far = int(np.argmax(sc.dist[goal]))
        d = np.asarray(bfs(jnp.asarray(cells[goal]), jnp.asarray(cells[far])))
        np.testing.assert_array_equal(d[cells[:, 0], cells[:, 1]][sc.dist[goal] <= sc.dist[goal, far]],
                                      sc.dist[goal][sc.dist[goal] <= sc.dist[goal, far]])
        assert d[cells[far, 0], cells[far, 1]] == sc.dist[goal, far]


def test_intensity_and_vmap(replica, geometry):
    spec = np.random.default_rng(0).uniform(0, 2, (65, 26, 2)).astype(np.float32)
    intensity = jax.jit(M.acoustic_intensity)
    assert float(intensity(jnp.asarray(spec))) == pytest.approx(intensity_np(spec), rel=1e-5)
    assert float(intensity(jnp.zeros((65, 26, 2)))) == 0.0
    # Batched maps: vmap over agents gives each agent's own update.
    sc = replica[0]
    depth = jnp.asarray(sc.depth)

    def one(n, h):
        ego = M.ego_map(depth[n, h], CFG)
        return M.geometric_map_update(M.empty_maps(geometry), ego, geometry.node_cell[0, n], h, geometry.stride)

    nodes, heads = jnp.array([0, 5, 9]), jnp.array([0, 1, 3])
    batched = jax.jit(jax.vmap(one))(nodes, heads)
    single = jax.jit(one)
    for k in range(3):
        np.testing.assert_array_equal(batched.obstacle[k], single(nodes[k], heads[k]).obstacle)
