"""Precomputed spectrogram tables of procedural scenes (fsaavn_jax/audio/procedural_table.py, the
``--audio table`` of training) against the TapBank's per-step render of the same observations."""

from __future__ import annotations

import dataclasses
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax import config_check, process_claim, runs, train
from fsaavn_jax.audio import procedural_table as pt
from fsaavn_jax.audio.spectrogram_table import NUM_HEADINGS, SpectrogramTable, build_scene_table
from fsaavn_jax.audio.tap_bank import procedural_tap_bank, split_clips
from fsaavn_jax.cli_errors import UsageError
from fsaavn_jax.envs import AVNavEnv, EnvConfig
from fsaavn_jax.envs.avnav import sample_draws
from fsaavn_jax.scenes import SceneBank, sets
from fsaavn_jax.data import soundspaces as ss
from fsaavn_jax.data import sources as data_sources

IMG = 16
SPLIT, SUBSET = "unheard", "val"  # 11 sounds: several, so the sound axis is checked, and cheap


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """An 8-node piece of procedural mp3d scene 0 (16 kHz keeps it cheap), its bank and TapBank,
    and the TapBank's render of every (sound, receiver, heading, source): f32[M,N,4,N,65,F,2]."""
    ps = ss.subscene(sets.load_procedural("mp3d", "train", image_size=IMG, indices=[0])[0], 8)
    bank = SceneBank.stack([ps.scene])
    taps = procedural_tap_bank([ps], bank, SPLIT, SUBSET)
    n, m = ps.scene.num_nodes, taps.num_sounds
    snd, r, h, s = (a.reshape(-1) for a in np.meshgrid(np.arange(m), np.arange(n), np.arange(NUM_HEADINGS),
                                                          np.arange(n), indexing="ij"))
    render = jax.jit(jax.vmap(taps.spectrogram))(jnp.zeros_like(r), r, h, s, snd)
    render = np.asarray(render).reshape(m, n, NUM_HEADINGS, n, *render.shape[1:])
    return ps, bank, taps, render, tmp_path_factory.mktemp("tables")


def bound(render: np.ndarray, dtype: str, scale: float) -> float:
    """The documented error bound of a table of ``dtype`` (spectrogram_table.py) plus the TapBank's
    own 1e-4 agreement with the scipy + librosa reference (tests/test_tap_bank.py)."""
    top = float(render.max())
    quant = {"float32": 0.0, "float16": top / 2048, "uint8": scale / 2 + top / 2048}[dtype]
    return quant + 1e-4 * max(1.0, top)


@pytest.mark.parametrize("dtype", ["float32", "float16", "uint8"])
def test_every_table_entry_is_the_tapbank_render(small, dtype):
    ps, bank, taps, render, root = small
    tables, names, report = pt.scene_tables([ps], SPLIT, SUBSET, dtype=dtype, cache_dir=root / dtype)
    assert names == taps.sound_names and report.built == len(names) and report.cache_hits == 0
    (t,) = tables
    assert t.values.dtype == np.dtype(dtype) and t.values.shape == render.shape
    got = t.values.astype(np.float32) * t.scale[:, None, None, None, None, None, None]
    for j in range(len(names)):  # one scale per sound, so one bound per sound
        err = np.abs(got[j] - render[j]).max()
        assert err <= bound(render[j], dtype, float(t.scale[j])), (names[j], err)
    if dtype == "float32":
        assert np.abs(got - render).max() < 1e-4 * max(1.0, render.max())
    # The audio sources serve those values: the host table and the device SpectrogramTable agree exactly.
    host = pt.HostSpectrogramTable.from_tables(tables, names, ps.scene.sample_rate)
    dev = SpectrogramTable.stack(tables, [ps.scene.rir_mask], names, ps.scene.sample_rate)
    host.check_matches(bank)
    dev.check_matches(bank)
    rng = np.random.default_rng(0)
    idx = [jnp.zeros(64, jnp.int32)] + [jnp.asarray(rng.integers(0, k, 64), jnp.int32)
                                        for k in (8, NUM_HEADINGS, 8, len(names))]
    a = np.asarray(jax.jit(jax.vmap(host.spectrogram))(*idx))
    b = np.asarray(jax.jit(jax.vmap(dev.spectrogram))(*idx))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[0], got[int(idx[4][0]), int(idx[1][0]), int(idx[2][0]), int(idx[3][0])])


@pytest.mark.parametrize("pairs,batch", [(1, 1), (32, 32), (64, 64), (65, 33), (200, 50), (4 * 83, 56)])
def test_even_batch_renders_the_fewest_calls_with_the_least_padding(pairs, batch):
    assert pt.even_batch(pairs) == batch
    calls = -(-pairs // 64)
    assert -(-pairs // batch) == calls and calls * batch - pairs < calls


def test_table_matches_one_built_from_independent_numpy_rirs(small):
    """The builder renders with the TapBank; the independent path convolves each clip with the
    pair's numpy + scipy RIR (``soundspaces._procedural_rir_fn``) in ``build_scene_table``."""
    ps, _, taps, render, root = small
    n, t = ps.scene.num_nodes, taps.num_samples
    rir = ss._procedural_rir_fn(ps, t)

    def rows(r):
        return np.stack([np.stack([rir(r, h, s).T for s in range(n)]) for h in range(NUM_HEADINGS)])

    _, clips = split_clips(SPLIT, SUBSET, ps.scene.sample_rate)
    ref, ref_scale = build_scene_table(rows, n, clips[:3], ps.scene.sample_rate, dtype="float32")
    got, scale = pt.render_scene_table(taps, n, dtype="float32", batch=12)
    assert got.shape == (taps.num_sounds, n, NUM_HEADINGS, n, *render.shape[-3:])
    np.testing.assert_array_equal(scale, np.ones(taps.num_sounds, np.float32))
    np.testing.assert_array_equal(got, render)  # the builder is the render, entry for entry
    top = float(ref[:3].max())
    np.testing.assert_allclose(got[:3], ref * ref_scale[:, None, None, None, None, None, None], atol=1e-4 * top,
                               rtol=0)


def test_env_served_by_the_table_sees_what_the_render_gives(small):
    ps, bank, taps, render, root = small
    host = pt.procedural_host_table([ps], bank, SPLIT, SUBSET, cache_dir=root / "uint8")
    env = AVNavEnv(bank, EnvConfig(modality="depth", reward="soundspaces"))
    p_render = env.default_params.replace(audio=taps, max_steps=10)
    p_table = env.default_params.replace(audio=host, max_steps=10)
    tol = max(bound(render[j], "uint8", float(host.scale[0, j])) for j in range(host.num_sounds))
    # A batch of 4 environments, vmapped as training does (the callback's batched path), under fixed draws.
    reset = jax.jit(jax.vmap(env.reset_from_draws, in_axes=(0, None)))
    step = jax.jit(jax.vmap(env.step_from_draws, in_axes=(0, 0, 0, None)))
    obs_fn = jax.jit(jax.vmap(env.observe, in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(3), 25 * 4).reshape(25, 4, 2)
    draws = jax.vmap(jax.vmap(sample_draws))(keys)
    actions = jnp.asarray(np.random.default_rng(1).integers(1, 4, (24, 4)), jnp.int32)
    sa, sb = reset(draws[0], p_render), reset(draws[0], p_table)
    np.testing.assert_allclose(np.asarray(obs_fn(sa, p_table)["spectrogram"]),
                               np.asarray(obs_fn(sa, p_render)["spectrogram"]), atol=tol, rtol=0)
    sounds = set()
    for i in range(24):
        oa, sa, ra, da, _ = step(draws[i + 1], sa, actions[i], p_render)
        ob, sb, rb, db, _ = step(draws[i + 1], sb, actions[i], p_table)
        for f in ("agent_node", "target_node", "heading", "sound"):
            np.testing.assert_array_equal(np.asarray(getattr(sa, f)), np.asarray(getattr(sb, f)), err_msg=f)
        np.testing.assert_array_equal(np.asarray(ra), np.asarray(rb))
        np.testing.assert_allclose(np.asarray(ob["spectrogram"]), np.asarray(oa["spectrogram"]), atol=tol, rtol=0)
        np.testing.assert_array_equal(np.asarray(ob["depth"]), np.asarray(oa["depth"]))
        sounds.update(np.asarray(sa.sound).tolist())
    assert len(sounds) >= 2, "episodes drew several sounds"


def test_cache_is_reused_and_rebuilt_when_an_input_changes(small, tmp_path, monkeypatch):
    ps, _, _, _, _ = small
    names, clips = split_clips("telephone", "train", ps.scene.sample_rate)
    first = pt.BuildReport()
    a = pt.scene_table(ps, clips, names, cache_dir=tmp_path, report=first)
    assert (first.built, first.cache_hits) == (1, 0)
    files = sorted(tmp_path.rglob("*.npz"))
    assert len(files) == 1
    # The builder serves its table mapped from the file it wrote (store_table), as a reader does.
    assert isinstance(a.values, np.memmap)

    real_build = pt.render_scene_table

    def no_build(*args, **kw):
        raise AssertionError("the cached table should have been read")

    monkeypatch.setattr(pt, "render_scene_table", no_build)
    again = pt.BuildReport()
    b = pt.scene_table(ps, clips, names, cache_dir=tmp_path, report=again)
    assert (again.built, again.cache_hits) == (0, 1)
    np.testing.assert_array_equal(a.values, b.values)
    np.testing.assert_array_equal(a.scale, b.scale)
    monkeypatch.setattr(pt, "render_scene_table", real_build)

    # Another clip under the same name, another scene (a different piece of the same plan),
    # another dtype: each is a new key, built and written beside the first.
    for kw in (dict(clips=clips * 0.5), dict(ps=ss.subscene(ps, 7)), dict(dtype="float16")):
        rep = pt.BuildReport()
        args = {"ps": ps, "clips": clips, **kw}
        pt.scene_table(args.pop("ps"), args.pop("clips"), names, cache_dir=tmp_path, report=rep, **args)
        assert (rep.built, rep.cache_hits) == (1, 0), kw
    assert len(list(tmp_path.rglob("*.npz"))) == 4
    # The floor plan is in the key too: moving one wall changes it.
    plan = dataclasses.replace(ps.plan, box_hi=ps.plan.box_hi + np.float32(0.01))
    moved = sets.ProceduralScene(ps.scene, plan, ps.node_room)
    assert pt.scene_table_key(moved, clips[0], "uint8") != pt.scene_table_key(ps, clips[0], "uint8")

    # A damaged file is reported and rebuilt. (Damaged in place here, which this project never does:
    # its writes are atomic renames. A run that still mapped the file would crash on the lost pages
    # (SIGBUS), so the tables compared below are copied first; docs/audio.md.)
    a = pt.SceneTable(values=np.array(a.values), scale=a.scale)
    files[0].write_bytes(files[0].read_bytes()[:1000])
    rep = pt.BuildReport()
    with pytest.warns(UserWarning, match="rebuilding"):
        c = pt.scene_table(ps, clips, names, cache_dir=tmp_path, report=rep)
    assert (rep.built, rep.cache_hits) == (1, 0)
    np.testing.assert_array_equal(a.values, c.values)


def test_memory_estimate_and_refusal(small, monkeypatch):
    ps, bank, _, _, root = small
    # N * 4 * N * 65 * F * 2 values per scene and sound.
    assert pt.table_bytes(140, 1, 44100) == 140 * 4 * 140 * 65 * 69 * 2
    assert pt.table_bytes(8, 3, 16000, "float16") == 3 * 8 * 4 * 8 * 65 * 26 * 2 * 2
    est = pt.estimate([71, 140], 1, 44100)
    assert est.resident == pt.table_bytes(71, 1, 44100) + pt.table_bytes(140, 1, 44100)
    assert est.padded == 2 * pt.table_bytes(140, 1, 44100)
    lines = []
    monkeypatch.setattr(pt, "available_memory", lambda: 10_000)
    with pytest.raises(UsageError, match=r"^--audio table: the spectrogram tables need .* GB .* available") as e:
        pt.procedural_host_table([ps], bank, SPLIT, SUBSET, cache_dir=root / "uint8", log=lines.append)
    assert "\n" not in str(e.value)
    assert lines and lines[0].startswith("--audio table: spectrogram tables of 1 scene(s) x 11 sound(s), uint8")


def _config(**kw):
    return runs.resolve(runs.TrainConfig(**{"preset": "smoke", **kw}))


@pytest.mark.parametrize("kw, what", [(dict(preset="tiny"), "--preset tiny"),
                                      (dict(scenes="builtin"), "--scenes builtin"),
                                      (dict(scenes="soundspaces", data_dir="/nonexistent"), "--scenes soundspaces")])
def test_flag_is_refused_where_the_scenes_have_their_own_audio(kw, what):
    found = config_check.problems(_config(audio="table", **kw))
    assert found and found[0][0] == "audio" and what in found[0][1]
    with pytest.raises(UsageError, match=r"^--audio table precomputes .*" + what):
        config_check.check(_config(audio="table", **kw))
    assert not [f for f, _ in config_check.problems(_config(**kw)) if f == "audio"]
    assert not config_check.problems(_config(audio="table", scenes="procedural"))


def test_flag_is_refused_when_auto_finds_soundspaces_data(monkeypatch):
    monkeypatch.setattr(data_sources, "soundspaces_dir", lambda data_dir, source: "/some/soundspaces")
    with pytest.raises(UsageError, match="^--audio table applies to procedural scenes"):
        runs.build_env(_config(audio="table"))


def test_command_line_flag():
    assert train.parse_args([]).audio == "render"
    assert train.parse_args(["--audio", "table"]).audio == "table"
    with pytest.raises(SystemExit):
        train.parse_args(["--audio", "lookup"])


def test_waypoint_agents_hear_the_table_inside_their_macro_steps(small):
    """AV-WaN's macro step is a bounded loop of low-level steps; the host table's callback runs
    inside it, under vmap, and serves what the render gives (the cpu protocol's table rows)."""
    from fsaavn_jax import agents

    ps, bank, taps, render, root = small
    host = pt.procedural_host_table([ps], bank, SPLIT, SUBSET, cache_dir=root / "float32", dtype="float32")
    env = AVNavEnv(bank, EnvConfig(modality="depth", reward="soundspaces"))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    out = {}
    for name, audio in (("render", taps), ("table", host)):
        wenv, wp = agents.wrap_env("avwan", "mp3d", env, env.default_params.replace(audio=audio))
        obs, st = jax.jit(jax.vmap(wenv.reset, in_axes=(0, None)))(keys, wp)
        step = jax.jit(jax.vmap(wenv.step, in_axes=(0, 0, 0, None)))
        seen = []
        for i in range(3):
            obs, st, reward, _, info = step(jax.random.split(jax.random.PRNGKey(i + 1), 3), st,
                                            jnp.array([3, 10, 50]), wp)
            seen.append((np.asarray(obs["spectrogram"]), np.asarray(reward), np.asarray(info["num_low_level_steps"])))
        out[name] = seen
    for (sa, ra, na), (sb, rb, nb) in zip(out["render"], out["table"]):
        np.testing.assert_allclose(sb, sa, atol=1e-4 * max(1.0, float(render.max())), rtol=0)
        np.testing.assert_array_equal(rb, ra)
        np.testing.assert_array_equal(nb, na)
    assert any((n > 1).any() for _, _, n in out["table"]), "some macro steps ran several low-level steps"


def test_processes_side_by_side_build_different_scenes(small, tmp_path, monkeypatch):
    """``scene_tables`` leaves a scene whose build a live process has claimed, builds the others,
    then waits and reads that one from the cache once the other process has written it; the
    tables come back in slot order. A claim left by a dead process is taken over."""
    ps = small[0]
    scenes = [ps, ss.subscene(ps, 7)]
    names, clips = split_clips("telephone", "train", ps.scene.sample_rate)
    kw = dict(dtype="float16", cache_dir=tmp_path)

    def build_claim(scene):
        return pt._build_claim(pt._cache_entries(scene, clips, names, "float16", tmp_path)[1])

    held = build_claim(scenes[0])
    assert isinstance(held, str) and held.endswith(".building")
    with open(held, "w") as fh:
        fh.write("1")  # pid 1 is alive on any machine: another process is building scene 0
    assert build_claim(scenes[0]) is False
    waits, logs = [], []

    def the_other_process_finishes(seconds):
        waits.append(seconds)
        pt.scene_table(scenes[0], clips, names, **kw)  # it writes its table to the cache ...
        process_claim.release(held)  # ... and releases its claim

    monkeypatch.setattr(pt, "_wait", the_other_process_finishes)
    tables, _, report = pt.scene_tables(scenes, "telephone", "train", log=logs.append, **kw)
    assert waits == [pt.BUILD_POLL_S]  # scene 1 was built before waiting for scene 0
    assert (report.built, report.cache_hits) == (1, 1)
    assert any("being built by another process" in m for m in logs)
    for got, want in zip(tables, [pt.scene_table(p, clips, names, **kw) for p in scenes]):
        np.testing.assert_array_equal(got.values, want.values)
    assert not list(tmp_path.rglob("*.building"))
    assert build_claim(scenes[0]) is None  # cached: nothing to build

    def no_wait(seconds):
        raise AssertionError("a dead process's claim should have been taken over")

    monkeypatch.setattr(pt, "_wait", no_wait)
    for f in tmp_path.rglob("*.npz"):
        f.unlink()
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = build_claim(scenes[1])
    with open(stale, "w") as fh:
        fh.write(str(dead.pid))
    tables, _, report = pt.scene_tables(scenes, "telephone", "train", log=logs.append, **kw)
    assert (report.built, report.cache_hits) == (2, 0)
    assert not list(tmp_path.rglob("*.building"))
