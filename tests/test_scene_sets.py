"""Scene sets: splits, kinds, determinism, the disk cache (atomic, checksummed), and the env on a bank."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax.data import load as load_data
from fsaavn_jax.envs import FORWARD, LEFT, AVNavEnv, EnvConfig
from fsaavn_jax.scenes import SceneBank, sets
from fsaavn_jax.scenes.procedural import GENERATOR_VERSION

IMG = 16


def test_split_sizes_kinds_and_seeds():
    assert [len(sets.split_indices("replica", s)) for s in sets.SPLITS] == [9, 4, 5]
    assert [len(sets.split_indices("mp3d", s)) for s in sets.SPLITS] == [59, 10, 16]
    for env in sets.ENVS:
        every = sum((sets.split_indices(env, s) for s in sets.SPLITS), [])
        assert every == sets.split_indices(env, "all") == list(range(len(every)))
        kinds = sets.SCENE_KINDS[env]
        assert {k: kinds.count(k) for k in set(kinds)} == sets.KIND_COUNTS[env]
        seeds = [sets.scene_seed(env, i) for i in every]
        assert len(set(seeds)) == len(seeds)
        names = [sets.scene_name(env, i) for i in every]
        assert len(set(names)) == len(names) and all(n.startswith(env + "/") for n in names)
    # Every split of mp3d holds homes and at least one other kind.
    for s in sets.SPLITS:
        ks = {sets.SCENE_KINDS["mp3d"][i] for i in sets.split_indices("mp3d", s)}
        assert "home" in ks and len(ks) >= 2
    assert sets.split_of("replica", 9) == "val"
    with pytest.raises(ValueError, match="unknown split"):
        sets.split_indices("replica", "dev")
    with pytest.raises(ValueError, match="unknown env"):
        load_data("gibson", "train")


def test_generated_scene_is_deterministic_and_sized_like_its_family():
    a = sets.generate_scene("replica", 3, image_size=8)
    b = sets.generate_scene("replica", 3, image_size=8)
    for field in ("positions", "neighbors", "depth", "rgb", "top_down_map"):
        np.testing.assert_array_equal(getattr(a.scene, field), getattr(b.scene, field), err_msg=field)
    s = a.scene
    assert s.grid_size == 0.5 and s.sample_rate == 44100 and 40 <= s.num_nodes <= 160
    assert s.depth.shape == (s.num_nodes, 4, 8, 8, 1) and s.depth.dtype == np.float32
    assert s.rgb.shape == (s.num_nodes, 4, 8, 8, 3) and s.rgb.dtype == np.uint8
    assert a.node_room.shape == (s.num_nodes,) and a.node_room.min() >= 0
    m = sets.generate_scene("mp3d", 0, image_size=4)
    assert m.scene.grid_size == 1.0 and m.scene.sample_rate == 16000 and 60 <= m.scene.num_nodes <= 320


def test_cache_round_trip_and_key(tmp_path):
    first = sets.load_procedural("replica", "val", image_size=IMG, num_scenes=1, cache_dir=tmp_path)[0]
    path = sets.cache_path(tmp_path, "replica", sets.split_indices("replica", "val")[0], IMG)
    assert path.exists()
    assert f"procedural-v{GENERATOR_VERSION}" in str(path) and f"seed{sets.scene_seed('replica', 9)}" in path.name
    assert not list(path.parent.glob("*.tmp")), "no temporary files are left behind"
    again = sets.read_cached_scene(path)
    for field in ("positions", "neighbors", "dist", "next_hop", "action_dist", "depth", "rgb", "binaural_gain",
                  "top_down_map", "map_extent", "node_ids"):
        np.testing.assert_array_equal(getattr(first.scene, field), getattr(again.scene, field), err_msg=field)
    assert again.scene.name == first.scene.name and again.scene.sample_rate == 44100
    np.testing.assert_array_equal(first.plan.box_lo, again.plan.box_lo)
    np.testing.assert_array_equal(first.node_room, again.node_room)
    assert sets.cache_path(tmp_path, "replica", 9, 32) != path, "the image size is part of the key"


def _flip_byte(path, where=0.5):
    data = bytearray(path.read_bytes())
    k = int(len(data) * where)
    data[k] ^= 0xFF
    path.write_bytes(bytes(data))


def test_cache_corruption_is_detected_named_and_regenerated(tmp_path):
    sets.load_procedural("replica", "test", image_size=8, num_scenes=1, cache_dir=tmp_path)
    path = sets.cache_path(tmp_path, "replica", sets.split_indices("replica", "test")[0], 8)
    good = path.read_bytes()
    _flip_byte(path)
    with pytest.raises(sets.CacheError, match=str(path)):
        sets.read_cached_scene(path)
    with pytest.raises(sets.CacheError):
        sets.load_procedural("replica", "test", image_size=8, num_scenes=1, cache_dir=tmp_path, on_corrupt="raise")
    with pytest.warns(UserWarning, match="regenerating"):
        again = sets.load_procedural("replica", "test", image_size=8, num_scenes=1, cache_dir=tmp_path)[0]
    assert path.read_bytes() == good, "the regenerated file is the same as the original"
    assert again.scene.num_nodes > 0
    # A truncated file (an interrupted copy) is reported too.
    path.write_bytes(good[: len(good) // 3])
    with pytest.raises(sets.CacheError, match="unreadable or truncated"):
        sets.read_cached_scene(path)


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    ps = sets.generate_scene("replica", 0, image_size=4)
    path = tmp_path / "x" / "scene.npz"

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        sets.write_cached_scene(path, ps)
    assert not path.exists() and not list(path.parent.iterdir())


def test_default_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("FSAAVN_CACHE", str(tmp_path / "c"))
    assert sets.default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("FSAAVN_CACHE")
    assert sets.default_cache_dir().name == "fsaavn_jax"


def test_auto_source_says_which(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SOUNDSPACES_DATA", raising=False)
    data = load_data("replica", "val", "auto", cache_dir=tmp_path, image_size=4, indices=[1], audio="placeholder")
    assert "procedural" in capsys.readouterr().err
    assert data.source == "procedural" and data.bank.num_slots == 1
    with pytest.raises(FileNotFoundError, match="--data-dir"):
        load_data("replica", "val", "soundspaces", cache_dir=tmp_path)


def test_env_runs_on_a_procedural_bank(tmp_path):
    bank = load_data("replica", "train", "procedural", cache_dir=tmp_path, image_size=IMG, indices=[0, 2],
                     audio="placeholder").bank
    assert isinstance(bank, SceneBank) and bank.num_slots == 2 and bank.image_shape == (IMG, IMG)
    env = AVNavEnv(bank, EnvConfig(modality="rgbd"))
    params = env.default_params
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    assert obs["depth"].shape == (IMG, IMG, 1) and obs["rgb"].dtype == jnp.uint8
    assert obs["spectrogram"].shape == (65, 69, 2)
    obs, state, reward, done, info = env.step(jax.random.PRNGKey(1), state, FORWARD, params)
    assert np.isfinite(float(reward))

    # Many environments, jitted, for a few dozen steps.
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    keys = jax.random.split(jax.random.PRNGKey(2), 8)
    _, states = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
    moved = 0
    for t in range(30):
        acts = jnp.where(jnp.arange(8) % 3 == 0, LEFT, FORWARD)
        before = states.agent_node
        obs, states, r, d, info = step(jax.random.split(jax.random.PRNGKey(10 + t), 8), states, acts, params)
        moved += int(jnp.sum(states.agent_node != before))
        assert np.all(np.asarray(obs["depth"]) <= 1.0)
    assert moved > 0
    assert set(np.asarray(states.scene_idx).tolist()) <= {0, 1}
