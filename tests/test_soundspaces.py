"""SoundSpaces v1 layout: round trip of an exported procedural scene, the heading/azimuth conventions on
a hand-made graph in SoundSpaces coordinates, every error case, and partial RIR sets."""

import dataclasses
import gzip
import json
import pickle
import shutil
import sys
import types
import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest
import scipy.io.wavfile
import scipy.signal

from fsaavn_jax.audio import acoustics, sounds
from fsaavn_jax.audio.spectrogram import binaural_spectrogram
from fsaavn_jax.envs import AVNavEnv, EnvConfig
from fsaavn_jax.envs.avnav import NUM_DRAWS, EnvParams
from fsaavn_jax.scenes import SceneBank, sets
from fsaavn_jax.data import soundspaces as ss
from fsaavn_jax.data.soundspaces import SoundSpacesError, export_soundspaces, load_soundspaces

IMG = 16


# ------------------------------------------------------------------------ exported procedural
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """An 8-node piece of procedural mp3d scene 0 (16 kHz, keeps the RIR files small), exported."""
    root = tmp_path_factory.mktemp("ss-export")
    ps = ss.subscene(sets.load_procedural("mp3d", "train", image_size=IMG, indices=[0])[0], 8)
    info = export_soundspaces(ps, root / "data", "mp3d", sounds=("telephone",))
    assert info["rir_files"] == 8 * 8 * 4
    return ps, root


def load_exported(root, dtype="uint8", **kw):
    return load_soundspaces(root / "data", "mp3d", "train", image_size=IMG, cache_dir=root / f"cache-{dtype}",
                            dtype=dtype, **kw)


def test_round_trip_graph_and_views(exported):
    ps, root = exported
    bank, source, report = load_exported(root)
    orig = ps.scene
    assert report.scenes == ["home_00"] and report.nodes == [orig.num_nodes] and report.missing_rir_pairs == {"home_00": 0}
    for f in ("positions", "neighbors", "dist", "next_hop", "action_dist", "depth", "rgb", "rir_mask"):
        np.testing.assert_array_equal(np.asarray(getattr(bank, f))[0], getattr(orig, f), err_msg=f)
    assert source.sound_names == ("telephone",) and source.values.dtype == jnp.uint8


def test_episode_table_holds_the_dataset_episodes(exported):
    # Read the exported episode file directly (gzip + json) and check each row of the table against
    # it: the start and goal positions are those of the bank nodes, the heading is the quaternion's
    # yaw by hand, the geodesic the file's, and it equals the bank's own graph distance.
    import gzip
    import json

    ps, root = exported
    bank, _, report = load_exported(root)
    files = sorted((root / "data" / "datasets" / "audionav" / "mp3d" / "v1").glob("*/content/*.json.gz"))
    with gzip.open(files[0], "rt") as fh:
        eps = json.load(fh)["episodes"]
    table = report.episode_table
    assert table.num_episodes == len(eps) == 10 and report.episode_ids == [e["episode_id"] for e in eps]
    assert report.episodes_skipped == {"unreachable": 0, "sound not served": 0}
    pos = np.asarray(bank.positions)[0]
    grid = float(bank.grid_size[0])
    for k, ep in enumerate(eps):
        assert int(table.scene[k]) == 0 and int(table.sound[k]) == 0
        start, goal = int(table.start_node[k]), int(table.goal_node[k])
        # habitat (x, y, z) -> plane (x, -z)
        np.testing.assert_allclose(pos[start], [ep["start_position"][0], -ep["start_position"][2]], atol=1e-5)
        np.testing.assert_allclose(pos[goal], [ep["goals"][0]["position"][0], -ep["goals"][0]["position"][2]],
                                   atol=1e-5)
        _, y, _, w = ep["start_rotation"]
        yaw = int(round(np.degrees(2 * np.arctan2(y, w)))) % 360  # 0 faces -Z = north
        assert int(table.start_heading[k]) == (yaw // 90 + 1) % 4
        assert float(table.geodesic[k]) == pytest.approx(ep["info"]["geodesic_distance"])
        assert float(table.geodesic[k]) == pytest.approx(float(np.asarray(bank.dist)[0, start, goal]) * grid)
    table.check_matches(bank)
    # The exporter writes the graph's own distances, so the loader reports full agreement.
    assert report.geodesic_agreement == {"episodes": 10, "with_geodesic": 10, "ratio_median": pytest.approx(1.0),
                                         "ratio_p5": pytest.approx(1.0), "ratio_p95": pytest.approx(1.0),
                                         "within_one_step": 1.0}
    assert "grid-graph distance / dataset geodesic over 10 episodes: median 1.000" in report.summary()
    with pytest.raises(ValueError, match="does not fit the bank"):
        table.replace(start_node=table.start_node.at[0].set(bank.max_nodes)).check_matches(bank)


def reference_spectrograms(ps, clip):
    """f32[N,4,N,65,F,2] by the numpy renderer of the procedural acoustics (no file involved)."""
    sc = ps.scene
    ac = acoustics.scene_acoustics(ps.plan, sc)
    n = sc.num_nodes
    waves = np.stack([[[acoustics.render_binaural_np(**ac.pair(r, s), heading=h, clip=clip, sample_rate=sc.sample_rate)
                        for s in range(n)] for h in range(4)] for r in range(n)])
    return np.asarray(binaural_spectrogram(jnp.asarray(waves)))


def test_round_trip_spectrograms(exported):
    ps, root = exported
    clip = sounds.synthesize("telephone", 16000)
    ref = reference_spectrograms(ps, clip)
    n = ps.scene.num_nodes
    r, h, s = (a.reshape(-1) for a in np.meshgrid(np.arange(n), np.arange(4), np.arange(n), indexing="ij"))
    zero = jnp.zeros(r.size, jnp.int32)
    for dtype, tol in (("float32", 2e-5), ("uint8", None)):  # float16: tests/test_spectrogram_table.py
        _, source, _ = load_exported(root, dtype)
        got = jax.jit(jax.vmap(source.spectrogram))(zero, jnp.asarray(r), jnp.asarray(h), jnp.asarray(s), zero)
        got = np.asarray(got).reshape(ref.shape)
        top = ref.max()
        if tol is None:  # the stated storage bounds (spectrogram_table.py)
            tol = float(source.scale[0, 0]) / 2 + top * 2.0**-11 + 2e-5
        err = np.abs(got - ref).max()
        assert err <= tol, (dtype, err, tol)
        assert top > 0.5  # the scene is audible: the check compares real signals


def test_round_trip_rollout_under_fixed_draws(exported):
    ps, root = exported
    bank, source, _ = load_exported(root)
    orig = SceneBank.stack([ps.scene])
    env_a = AVNavEnv(orig, EnvConfig(modality="rgbd"))
    pa, pb = env_a.default_params, env_a.default_params.replace(bank=bank)
    keys = jax.random.split(jax.random.PRNGKey(3), 201)
    draws = jax.vmap(lambda k: jax.random.uniform(k, (NUM_DRAWS,)))(keys)
    actions = jax.random.randint(jax.random.PRNGKey(4), (200,), 0, 4)

    @jax.jit
    def rollout(params):  # one program for both banks (same shapes): the env reads the bank from params
        state = env_a.reset_from_draws(draws[0], params)

        def body(st, x):
            d, a = x
            obs, st, rew, done, _ = env_a.step_from_draws(d, st, a, params)
            return st, (st, obs["depth"], obs["rgb"], rew, done)

        return jax.lax.scan(body, state, (draws[1:], actions))[1]

    out_a, out_b = rollout(pa), rollout(pb)
    for x, y in zip(jax.tree_util.tree_leaves(out_a), jax.tree_util.tree_leaves(out_b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert int(np.asarray(out_a[-1]).sum()) > 0  # some episodes ended: resets were compared too


def test_table_serves_the_env(exported):
    if "audio" not in {f.name for f in dataclasses.fields(EnvParams)}:
        pytest.skip("EnvParams has no audio field yet")
    ps, root = exported
    bank, source, _ = load_exported(root, "float32")
    env = AVNavEnv(bank)
    params = env.default_params.replace(audio=source)
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    want = source.spectrogram(state.scene_idx, state.agent_node, state.heading, state.target_node, state.sound)
    np.testing.assert_array_equal(np.asarray(obs["spectrogram"]), np.asarray(want))
    assert float(jnp.abs(want).max()) > 0


def test_cache_is_reused_and_keyed_on_the_rir_files(exported, tmp_path):
    ps, root = exported
    data = tmp_path / "data"
    shutil.copytree(root / "data", data)
    kw = dict(image_size=IMG, cache_dir=tmp_path / "cache")
    _, a, r1 = load_soundspaces(data, "mp3d", "train", **kw)
    _, b, r2 = load_soundspaces(data, "mp3d", "train", **kw)
    assert (r1.table_cache_misses, r2.table_cache_hits, r2.table_cache_misses) == (1, 1, 0)
    np.testing.assert_array_equal(np.asarray(a.values), np.asarray(b.values))
    files = list((tmp_path / "cache").rglob("*"))
    assert not [f for f in files if f.name.endswith(".tmp")]
    # A changed RIR file changes the key: the table is rebuilt, never served stale.
    wav = data / "binaural_rirs" / "mp3d" / "home_00" / "0" / "0_1.wav"
    rate, x = scipy.io.wavfile.read(wav)
    scipy.io.wavfile.write(wav, rate, np.concatenate([x, x[:10]]))
    _, _, r3 = load_soundspaces(data, "mp3d", "train", **kw)
    assert r3.table_cache_misses == 1
    # A corrupt cache file is reported and rebuilt.
    cache_file = max((tmp_path / "cache").rglob("*.npz"), key=lambda p: p.stat().st_mtime_ns)  # the current key
    cache_file.write_bytes(cache_file.read_bytes()[:1000])
    with pytest.warns(UserWarning, match="unreadable or truncated"):
        _, _, r4 = load_soundspaces(data, "mp3d", "train", **kw)
    assert r4.table_cache_misses == 1


# ---------------------------------------------------------------- hand-made SoundSpaces data
# Replica frame: habitat points (X, Y, Z); 0.5 m grid with a sub-grid offset and a floor height.
OFF_X, OFF_Z, FLOOR = 0.13, -0.21, -0.07
# Cells (col, row) in the plane: col along +X, row along -Z (north). Node ids are not 0..N-1.
CELLS = {3: (0, 0), 7: (1, 0), 8: (2, 0), 11: (1, 1), 12: (1, 2), 20: (2, 2)}
EDGES = [(3, 7), (7, 8), (7, 11), (11, 12), (12, 20), (8, 11)]  # (8, 11) is diagonal: MoveForward can't use it
SR = 44100
RIR_LEN = 64


def habitat_point(k):
    c, r = CELLS[k]
    return (OFF_X + 0.5 * c, FLOOR, OFF_Z - 0.5 * r)


def rir_for(azimuth, r, s):
    """A distinct short binaural RIR per file: impulses whose delays encode azimuth, receiver, source."""
    x = np.zeros((RIR_LEN, 2), np.float32)
    x[1 + azimuth // 90, 0] = 1.0
    x[10 + (r + s) % 20, 1] = 0.5 + 0.01 * r
    x[40 + s % 20, 0] += 0.25
    return x


def write_json_gz(path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt") as f:
        json.dump(obj, f)


def make_dataset(root, numpy_points=True, observations_class=None):
    """Write a SoundSpaces-format replica scene 'hand' by hand (networkx, pickle, scipy, gzip json)."""
    meta = root / "metadata" / "replica" / "hand"
    meta.mkdir(parents=True)
    rows = []
    for k in range(max(CELLS) + 1):  # every id has a row; ids absent from the graph are "unnavigable"
        X, Y, Z = habitat_point(k) if k in CELLS else (9.0 + k, FLOOR, 9.0)
        rows.append((k, X, -Z, Y + 1.5528907))  # mesh (x, y, z), inverse of load_metadata
    np.savetxt(meta / "points.txt", np.array(rows), delimiter="\t", fmt=["%d", "%.7f", "%.7f", "%.7f"])
    g = nx.Graph()
    for k in CELLS:
        p = np.array(habitat_point(k), np.float64)
        g.add_node(k, point=tuple(p) if numpy_points else tuple(map(float, p)))  # numpy float64s, like SoundSpaces'
    g.add_edges_from(EDGES)
    with open(meta / "graph.pkl", "wb") as f:
        pickle.dump(g, f, protocol=2)
    frames = {}
    for k in CELLS:
        for angle in ss.ROTATIONS:
            rgb = np.zeros((2 * IMG, 2 * IMG, 3), np.uint8)
            rgb[..., 0], rgb[..., 1], rgb[..., 2] = k, angle // 90, 7
            depth = np.full((2 * IMG, 2 * IMG, 1), (k + angle / 360) / 30, np.float32)
            obs = {"rgb": rgb, "depth": depth}
            frames[(k, angle)] = observations_class(obs) if observations_class else obs
    (root / "scene_observations" / "replica").mkdir(parents=True)
    with open(root / "scene_observations" / "replica" / "hand.pkl", "wb") as f:
        pickle.dump(frames, f, protocol=2)
    for az in (0, 90, 180, 270):
        d = root / "binaural_rirs" / "replica" / "hand" / str(az)
        d.mkdir(parents=True)
        for r in CELLS:
            for s in CELLS:
                scipy.io.wavfile.write(d / f"{r}_{s}.wav", SR, rir_for(az, r, s))
    (root / "sounds" / "1s_all").mkdir(parents=True)
    scipy.io.wavfile.write(root / "sounds" / "1s_all" / "telephone.wav", SR, sounds.synthesize("telephone"))
    ep = {"episode_id": "0", "scene_id": "replica/hand/habitat/mesh_semantic.ply",
          "start_position": list(habitat_point(3)), "start_rotation": [0.0, 0.7071068, 0.0, 0.7071068],
          "info": {"sound": "telephone"}, "goals": [{"position": list(habitat_point(20)), "radius": 1e-5}]}
    base = root / "datasets" / "audionav" / "replica" / "v1" / "train_telephone"
    write_json_gz(base / "train_telephone.json.gz", {"episodes": []})
    write_json_gz(base / "content" / "hand.json.gz", {"episodes": [ep]})
    return root


def load_hand(root, **kw):
    kw.setdefault("dtype", "float32")
    return load_soundspaces(root, "replica", "train", image_size=IMG, cache_dir=root / "cache", **kw)


def heading_of_facing(theta):
    """Heading index of the direction SoundSpaces' agent faces at rotation theta, from first principles:
    habitat's agent faces -Z; a rotation by theta about +Y maps (0, 0, -1) to (-sin, 0, -cos); the
    plane is (x, y) = (X, -Z)."""
    t = np.deg2rad(theta)
    fx, fy = -np.sin(t), np.cos(t)
    return int(np.round(np.arctan2(fy, fx) / (np.pi / 2))) % 4


def soundspaces_forward(k, theta):
    """SoundSpacesSim.step's MoveForward, restated: the neighbour at direction (270 - theta) mod 360."""
    orientation = (270 - theta) % 360
    p1 = habitat_point(k)
    for v in [b for a, b in EDGES if a == k] + [a for a, b in EDGES if b == k]:
        p2 = habitat_point(v)
        if int(np.around(np.rad2deg(np.arctan2(p2[2] - p1[2], p2[0] - p1[0])))) % 360 == orientation:
            return v
    return k  # collision


def test_heading_conventions_on_a_hand_made_graph(tmp_path):
    root = make_dataset(tmp_path)
    bank, source, report = load_hand(root)
    node_ids = [int(k) for k in report.node_ids["hand"]]  # SoundSpaces id of each bank node
    assert sorted(node_ids) == sorted(CELLS) and int(np.asarray(bank.num_nodes)[0]) == len(CELLS)
    assert report.dropped_edges == {"hand": 1}  # the diagonal edge
    index = {k: i for i, k in enumerate(node_ids)}
    nb = np.asarray(bank.neighbors[0])
    for k in CELLS:
        for theta in ss.ROTATIONS:
            h = heading_of_facing(theta)
            assert ss.heading_of_rotation(theta) == h
            # FORWARD
            want = soundspaces_forward(k, theta)
            got = nb[index[k], h]
            assert (node_ids[got] if got >= 0 else k) == want, (k, theta)
            # LEFT (theta + 90) and RIGHT (theta - 90) are +1 and -1 on the project's heading
            assert heading_of_facing((theta + 90) % 360) == (h + 1) % 4
            assert heading_of_facing((theta - 90) % 360) == (h - 1) % 4
            # Observations: the view stored under (node, theta).
            rgb = np.asarray(bank.rgb[0, index[k], h])
            assert rgb.shape == (IMG, IMG, 3) and (rgb[..., 0] == k).all() and (rgb[..., 1] == theta // 90).all()
            np.testing.assert_allclose(np.asarray(bank.depth[0, index[k], h]), (k + theta / 360) / 30, rtol=1e-6)
    # Positions: the plane is (X, -Z) less the sub-grid offset.
    pos = np.asarray(bank.positions[0])
    for k in CELLS:
        c, r = CELLS[k]
        np.testing.assert_allclose(pos[index[k]], [0.5 * c, 0.5 * r], atol=1e-6)
    # Audio: heading h hears the RIR from the folder SoundSpaces reads, azimuth = -theta mod 360.
    clip = sounds.synthesize("telephone")
    for theta in ss.ROTATIONS:
        az = (-theta) % 360
        h = heading_of_facing(theta)
        assert ss.azimuth_of_heading(h) == az
        for r, s in ((3, 20), (11, 7), (8, 8)):
            rir = rir_for(az, r, s)
            want = binaural_spectrogram(np.stack([scipy.signal.fftconvolve(clip, rir[:, e])[:SR] for e in range(2)]))
            got = source.spectrogram(0, index[r], h, index[s], 0)
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-5)


def test_reads_habitat_observation_objects_without_habitat(tmp_path):
    """cache_observations.py pickles habitat ``Observations`` (a dict subclass) and numpy-float points."""
    mod = types.ModuleType("habitat.core.simulator")

    class Observations(dict):
        pass

    Observations.__module__ = "habitat.core.simulator"
    Observations.__qualname__ = "Observations"
    mod.Observations = Observations
    for name in ("habitat", "habitat.core"):
        sys.modules.setdefault(name, types.ModuleType(name))
    sys.modules["habitat.core.simulator"] = mod
    try:
        root = make_dataset(tmp_path, observations_class=Observations)
    finally:
        for name in ("habitat.core.simulator", "habitat.core", "habitat"):
            sys.modules.pop(name, None)
    bank, _, _ = load_hand(root)
    assert bank.rgb.shape[1] == len(CELLS)


def test_partial_rir_set_is_masked_and_counted(tmp_path, capsys):
    root = make_dataset(tmp_path)
    rirs = root / "binaural_rirs" / "replica" / "hand"
    (rirs / "90" / "3_7.wav").unlink()  # one heading of (3, 7) missing
    for az in (0, 90, 180, 270):
        (rirs / str(az) / "20_11.wav").unlink()  # every heading of (20, 11)
    (rirs / "180" / "12_8.wav").write_bytes(b"")  # empty file: SoundSpaces would play silence
    bank, source, report = load_hand(root)
    ids = report.node_ids["hand"]
    index = {int(k): i for i, k in enumerate(ids)}
    mask = np.asarray(bank.rir_mask[0])
    masked = {(int(ids[i]), int(ids[j])) for i, j in zip(*np.nonzero(~mask[:len(CELLS), :len(CELLS)]))}
    assert masked == {(3, 7), (20, 11), (12, 8)}
    a = report.audio["hand"]
    assert (a.missing_pairs, a.total_pairs, a.missing_files, a.empty_files) == (3, 36, 5, 1)
    assert "RIR pairs missing 3/36" in capsys.readouterr().err
    np.testing.assert_array_equal(np.asarray(source.rir_mask[0]), mask)
    for r, s in masked:  # served as zeros, and the mask says so
        assert float(jnp.abs(source.spectrogram(0, index[r], 1, index[s], 0)).max()) == 0.0
        assert not bool(source.valid(0, index[r], index[s]))
    assert float(jnp.abs(source.spectrogram(0, index[3], 1, index[20], 0)).max()) > 0
    assert float(np.asarray(bank.binaural_gain[0, index[20], :, index[11]]).max()) == 0.0


# ------------------------------------------------------------------------------------ errors
def test_missing_directories(tmp_path):
    with pytest.raises(SoundSpacesError, match="nowhere.*data directory is missing"):
        load_soundspaces(tmp_path / "nowhere", "replica", "train")
    root = make_dataset(tmp_path / "a")
    shutil.rmtree(root / "metadata" / "replica" / "hand")
    with pytest.raises(SoundSpacesError, match=r"metadata/replica/hand: metadata directory .* missing"):
        load_hand(root)
    root = make_dataset(tmp_path / "b")
    (root / "scene_observations" / "replica" / "hand.pkl").unlink()
    with pytest.raises(SoundSpacesError, match=r"hand\.pkl: scene observations is missing"):
        load_hand(root)
    root = make_dataset(tmp_path / "c")
    shutil.rmtree(root / "datasets")
    with pytest.raises(SoundSpacesError, match=r"datasets/audionav/replica/v1: no episode folder"):
        load_hand(root)


def test_truncated_pickles(tmp_path):
    for rel, what in (("metadata/replica/hand/graph.pkl", "graph.pkl"),
                      ("scene_observations/replica/hand.pkl", "scene observations")):
        root = make_dataset(tmp_path / what.replace(" ", "_"))
        f = root / rel
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
        with pytest.raises(SoundSpacesError, match=rf"{rel}: {what} is truncated or corrupt"):
            load_hand(root)


def test_unreadable_wav_raises_or_is_masked(tmp_path):
    root = make_dataset(tmp_path)
    bad = root / "binaural_rirs" / "replica" / "hand" / "270" / "11_12.wav"
    bad.write_bytes(b"RIFF\x00\x00garbage that is no WAV")
    with pytest.raises(SoundSpacesError, match=r"270/11_12\.wav: unreadable WAV"):
        load_hand(root)
    _, source, report = load_hand(root, on_bad_rir="mask", use_cache=False, verbose=False)
    assert report.audio["hand"].unreadable_files == 1 and report.audio["hand"].missing_pairs == 1
    assert int((~np.asarray(source.rir_mask[0, :6, :6])).sum()) == 1


def test_wrong_sample_rate(tmp_path):
    root = make_dataset(tmp_path)
    f = root / "binaural_rirs" / "replica" / "hand" / "0" / "7_8.wav"
    scipy.io.wavfile.write(f, 16000, rir_for(0, 7, 8))
    with pytest.raises(SoundSpacesError, match=r"0/7_8\.wav: sample rate 16000 Hz, expected 44100"):
        load_hand(root)
    root = make_dataset(tmp_path / "mono")
    f = root / "binaural_rirs" / "replica" / "hand" / "0" / "7_8.wav"
    scipy.io.wavfile.write(f, SR, rir_for(0, 7, 8)[:, 0])
    with pytest.raises(SoundSpacesError, match=r"7_8\.wav: expected a stereo"):
        load_hand(root)


def _rewrite_graph(root, edit):
    path = root / "metadata" / "replica" / "hand" / "graph.pkl"
    with open(path, "rb") as f:
        g = pickle.load(f)
    edit(g)
    with open(path, "wb") as f:
        pickle.dump(g, f)


def test_graph_node_with_no_position(tmp_path):
    root = make_dataset(tmp_path)
    _rewrite_graph(root, lambda g: g.add_node(5))  # no 'point'
    with pytest.raises(SoundSpacesError, match=r"graph\.pkl: graph node 5 has no position"):
        load_hand(root)
    root = make_dataset(tmp_path / "rows")
    _rewrite_graph(root, lambda g: g.add_node(99, point=(0.0, 0.0, 0.0)))  # points.txt has 21 rows
    with pytest.raises(SoundSpacesError, match=r"graph node 99 has no position: .*points\.txt has only 21 rows"):
        load_hand(root)


def test_position_misalignment(tmp_path):
    root = make_dataset(tmp_path)
    path = root / "datasets/audionav/replica/v1/train_telephone/content/hand.json.gz"
    with gzip.open(path, "rt") as f:
        data = json.load(f)
    data["episodes"][0]["goals"][0]["position"] = [5.0, 0.0, 5.0]
    write_json_gz(path, data)
    with pytest.raises(SoundSpacesError, match=r"hand\.json\.gz: position misalignment: episode 0 goals\[0\]"):
        load_hand(root)
    root = make_dataset(tmp_path / "points")
    pts = root / "metadata" / "replica" / "hand" / "points.txt"
    rows = np.loadtxt(pts, delimiter="\t")
    rows[11, 1] += 0.3
    np.savetxt(pts, rows, delimiter="\t")
    with pytest.raises(SoundSpacesError, match=r"graph\.pkl: position misalignment: node 11 .* row 11 of .*points\.txt"):
        load_hand(root)


def test_missing_sound_clip_names_the_file(tmp_path):
    root = make_dataset(tmp_path)
    (root / "sounds" / "1s_all" / "telephone.wav").unlink()
    with pytest.raises(SoundSpacesError, match=r"1s_all/telephone\.wav"):
        load_hand(root)


# ------------------------------------------------------------------------------- conventions
def test_convention_helpers_are_inverse():
    for h in range(4):
        assert ss.heading_of_rotation(ss.rotation_of_heading(h)) == h
        assert ss.rotation_of_quaternion(ss.quaternion_of_rotation(ss.rotation_of_heading(h))) == ss.rotation_of_heading(h)
    assert [ss.azimuth_of_heading(h) for h in range(4)] == [90, 0, 270, 180]
    xy = np.array([[1.25, -3.5], [0.0, 2.0]])
    np.testing.assert_array_equal(ss.plane_from_habitat(ss.habitat_from_plane(xy, 0.3)), xy)
    with pytest.raises(ValueError, match="multiples of 90"):
        ss.heading_of_rotation(45)


def test_export_refuses_a_scene_of_another_dataset(tmp_path):
    from fsaavn_jax.scenes.ascii import from_ascii

    scene = from_ascii("...\n.#.\n...", grid_size=0.5, image_size=4)
    with pytest.raises(ValueError, match="mp3d needs 1.0 m and 16000 Hz"):
        export_soundspaces(scene, tmp_path, "mp3d")
    # A plain Scene without RIRs exports and loads with every pair masked (never as silent audio).
    info = export_soundspaces(scene, tmp_path, "replica", episodes_per_scene=3)
    assert info["rir_files"] == 0
    bank, source, report = load_soundspaces(tmp_path, "replica", "train", image_size=4, cache_dir=tmp_path / "c",
                                            verbose=False)
    assert report.missing_rir_pairs == {"ascii": scene.num_nodes ** 2}
    assert not np.asarray(bank.rir_mask).any()
    np.testing.assert_array_equal(np.asarray(bank.neighbors[0]), scene.neighbors)
