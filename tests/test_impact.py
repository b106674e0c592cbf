"""Impact scores (paper section 5.4): properties, constructed policies, and the per-step replay."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax.analysis import impact
from fsaavn_jax.envs import AVNavEnv, EnvConfig
from fsaavn_jax.models.policy import ActorCritic, PolicyConfig, init_policy
from fsaavn_jax.scenes import SceneBank, from_ascii

ROOM = """
######
#....#
#....#
#....#
######
"""
T, E = 10, 3
K = 2  # noise draws per step; one value everywhere, so the scoring program compiles once


def key(i):
    # rbg: the same maths, a much faster XLA compile on the CPU than threefry.
    return jax.random.key(i, impl="rbg")


def random_params(policy, seed=0):
    """A constructed policy: every weight N(0, 1/fan_in), biases N(0, 0.1^2), drawn with numpy.

    (The SoundSpaces initialisers take longer to compile than everything else these tests run, and
    these tests need a policy whose outputs depend on its inputs, not that initialisation.)
    """
    shapes = jax.eval_shape(lambda: init_policy(policy, key(0), 1))["params"]
    rng = np.random.default_rng(seed)

    def draw(s):
        scale = 0.1 if len(s.shape) == 1 else 1.0 / np.sqrt(np.prod(s.shape[:-1]))
        return jnp.asarray(rng.normal(size=s.shape) * scale, jnp.float32)

    return jax.tree_util.tree_map(draw, shapes)


@pytest.fixture(scope="module")
def setup():
    scene = from_ascii(ROOM, grid_size=1.0, name="impact_room", sample_rate=44100, image_size=64)
    env = AVNavEnv(SceneBank.stack([scene]), EnvConfig(modality="rgb"))
    env_params = env.default_params.replace(max_steps=6)  # several whole episodes in T steps
    space = env.observation_space().spaces
    policy = ActorCritic(PolicyConfig(fusion="concat", modality="rgb", audio_shape=space["spectrogram"].shape,
                                      visual_shape=env.bank.image_shape, hidden_size=32))
    params = random_params(policy)
    run = jax.jit(functools.partial(impact.rollout, policy, env=env, num_envs=E, num_steps=T))
    traj = run(params, env_params=env_params, key=key(1))
    score = jax.jit(impact.impact_scores, static_argnames=("policy", "num_noise"))
    # The whole recorded sequence in one time-major pass from zero carries: f32[T,E,4] logits.
    replay = jax.jit(lambda p, obs, first: policy.apply({"params": p}, policy.initialize_carry(E, 32),
                                                        (obs, first))[1])
    return {"env": env, "env_params": env_params, "policy": policy, "params": params, "traj": traj,
            "score": score, "replay": replay}


def scaled(params, part, factor):
    """``params`` with the output layer (``linear``) of encoder ``part`` multiplied by ``factor``."""
    enc = dict(params[part])
    enc["linear"] = jax.tree_util.tree_map(lambda x: x * factor, enc["linear"])
    return {**params, part: enc}


def test_rollout_records_what_the_policy_saw(setup):
    traj, params = setup["traj"], setup["params"]
    assert traj.first.shape == (T, E) and traj.hidden.shape == (T, E, 32) and traj.logits.shape == (T, E, 4)
    assert traj.obs["rgb"].shape == (T, E, 64, 64, 3) and traj.obs["rgb"].dtype == jnp.uint8
    assert bool(traj.first[0].all())
    # The env auto-resets: the observation after a done is an episode's first.
    np.testing.assert_array_equal(np.asarray(traj.first[1:]), np.asarray(traj.done[:-1]))
    assert int(traj.done.sum()) >= E  # max_steps=6 over 10 steps: every env finished an episode
    # One time-major pass over the whole recorded sequence from zero carries gives the same logits
    # and GRU outputs: the stored per-step carries are the intact ones.
    logits = setup["replay"](params, traj.obs, traj.first)
    np.testing.assert_allclose(np.asarray(logits), np.asarray(traj.logits), atol=2e-5)
    np.testing.assert_allclose(np.asarray(traj.state[:-1]), np.asarray(traj.hidden[1:]), atol=0)
    # Where the agent was matches the view it saw.
    bank = setup["env"].bank
    views = np.asarray(bank.rgb)[np.asarray(traj.scene), np.asarray(traj.node), np.asarray(traj.heading)]
    np.testing.assert_array_equal(views, np.asarray(traj.obs["rgb"]))


def test_scores_are_finite_non_negative_and_normalised(setup):
    s = setup["score"](setup["policy"], setup["params"], setup["traj"], key(2), num_noise=K)
    for name, x in s._asdict().items():
        x = np.asarray(x)
        assert x.shape == (T, E), name
        assert np.isfinite(x).all() and (x >= 0).all(), name
    assert (np.asarray(s.visual_raw) > 1e-4).all() and (np.asarray(s.audio_raw) > 1e-4).all()
    np.testing.assert_allclose(np.asarray(s.visual + s.audio), 1.0, rtol=1e-6)


def test_noise_is_seeded(setup):
    score = functools.partial(setup["score"], setup["policy"], setup["params"], setup["traj"])
    a, b, c = score(key(3), num_noise=K), score(key(3), num_noise=K), score(key(4), num_noise=K)
    np.testing.assert_array_equal(np.asarray(a.visual_raw), np.asarray(b.visual_raw))
    assert not np.allclose(np.asarray(a.visual_raw), np.asarray(c.visual_raw))
    assert not np.allclose(np.asarray(a.audio_raw), np.asarray(c.audio_raw))


def test_score_equals_replaying_the_episode_with_one_corrupted_step(setup):
    """The per-step score from the stored carry h_{t-1} equals a full re-run of the episode from its
    start in which only step t's visual input is replaced by the same noise."""
    traj, policy, params = setup["traj"], setup["policy"], setup["params"]
    t, e = 7, 1
    obs_t = jax.tree_util.tree_map(lambda x: x[t], traj.obs)
    noisy_t = impact.visual_noise(key(5), obs_t)
    noisy_seq = jax.tree_util.tree_map(lambda full, n: full.at[t].set(n), traj.obs, noisy_t)
    logits = setup["replay"](params, noisy_seq, traj.first)
    replayed = jax.nn.log_softmax(logits[t])
    from_carry = jax.jit(impact._log_probs, static_argnums=0)(policy, params, traj.hidden[t], noisy_t,
                                                              traj.first[t])
    np.testing.assert_allclose(np.asarray(from_carry[e]), np.asarray(replayed[e]), atol=2e-5)
    # ... and both differ from the intact log-probabilities, by the raw visual score's definition.
    intact = jax.nn.log_softmax(traj.logits[t])
    d = float(jnp.abs(replayed[e] - intact[e]).sum())
    assert d > 1e-4


def test_ignored_visual_input_scores_zero(setup):
    """Zero the visual encoder's output layer: its features are relu(0) = 0 whatever the image,
    so replacing the image by noise cannot change the action probabilities."""
    params = scaled(setup["params"], "visual_encoder", 0.0)
    s = setup["score"](setup["policy"], params, setup["traj"], key(6), num_noise=K)
    assert float(jnp.max(s.visual_raw)) < 1e-6
    assert float(jnp.min(s.audio_raw)) > 1e-4
    np.testing.assert_allclose(np.asarray(s.audio), 1.0, rtol=1e-6)


def test_ignored_audio_input_scores_zero(setup):
    params = scaled(setup["params"], "audio_encoder", 0.0)
    s = setup["score"](setup["policy"], params, setup["traj"], key(7), num_noise=K)
    assert float(jnp.max(s.audio_raw)) < 1e-6
    np.testing.assert_allclose(np.asarray(s.visual), 1.0, rtol=1e-6)


def test_policy_that_mostly_uses_audio_has_audio_impact_far_above_visual(setup):
    """Shrink the visual features 1000-fold (the policy still sees, barely): every step's audio
    share dominates, and the raw visual score is orders of magnitude below the audio one."""
    params = scaled(setup["params"], "visual_encoder", 1e-3)
    s = setup["score"](setup["policy"], params, setup["traj"], key(8), num_noise=K)
    assert float(jnp.min(s.visual_raw)) > 0  # not exactly ignored
    assert float(jnp.min(s.audio)) > 0.95
    assert float(jnp.mean(s.audio_raw)) > 100 * float(jnp.mean(s.visual_raw))


def test_blind_policy_has_no_visual_impact():
    policy = ActorCritic(PolicyConfig(fusion="concat", modality="blind", audio_shape=(65, 69, 2),
                                      visual_shape=(64, 64), hidden_size=16))
    params = random_params(policy)
    obs = {"spectrogram": jnp.asarray(np.random.default_rng(0).uniform(0, 3, (4, 65, 69, 2)), jnp.float32)}
    d_v, d_a = jax.jit(impact.step_impact, static_argnums=0)(
        policy, params, jnp.zeros((4, 16)), obs, jnp.ones(4, bool), key(2))
    assert float(jnp.max(d_v)) == 0.0 and float(jnp.min(d_a)) > 1e-4


def test_noise_ranges():
    k = key(0)
    obs = {"depth": jnp.zeros((5, 8, 8, 1)), "rgb": jnp.zeros((5, 8, 8, 3), jnp.uint8),
           "spectrogram": jnp.arange(5.0)[:, None, None, None] * jnp.ones((5, 65, 4, 2))}
    v = impact.visual_noise(k, obs)
    assert v["rgb"].dtype == jnp.uint8 and int(v["rgb"].max()) > 200 and int(v["rgb"].min()) < 50
    assert 0 <= float(v["depth"].min()) and float(v["depth"].max()) < 1 and float(v["depth"].std()) > 0.2
    assert v["spectrogram"] is obs["spectrogram"]
    a = impact.audio_noise(k, obs)
    top = np.asarray(a["spectrogram"]).reshape(5, -1).max(1)
    assert top[0] == 0 and np.all(top[1:] < np.arange(1, 5)) and np.all(top[1:] > 0.99 * np.arange(1, 5))
    assert a["rgb"] is obs["rgb"]


def test_episodes_cuts_complete_episodes():
    first = np.zeros((6, 2), bool)
    done = np.zeros((6, 2), bool)
    first[0] = True
    done[2, 0], first[3, 0] = True, True  # env 0: 0..2, then 3.. unfinished
    done[5, 1] = True  # env 1: 0..5
    assert impact.episodes(first, done) == [(0, 0, 3), (1, 0, 6)]


def test_scores_in_step_batches_equal_the_whole_vmap(setup):
    """``batch_steps`` bounds the memory only: 4 steps at a time (10 = 4 + 4 + 2) give the same scores.

    With a threefry key, whose draws do not depend on how they are batched (the rbg keys of the
    other tests are faster to compile but draw other bits under another vmap batch shape)."""
    score = jax.jit(impact.impact_scores, static_argnames=("policy", "num_noise", "batch_steps"))
    k = jax.random.key(9, impl="threefry2x32")
    whole = score(setup["policy"], setup["params"], setup["traj"], k, num_noise=K)
    parts = score(setup["policy"], setup["params"], setup["traj"], k, num_noise=K, batch_steps=4)
    for name in whole._fields:
        np.testing.assert_allclose(np.asarray(getattr(parts, name)), np.asarray(getattr(whole, name)),
                                   rtol=1e-5, atol=1e-6, err_msg=name)


def test_summarize_against_a_hand_computed_rollout():
    """Two envs, 5 steps: env 0 has episodes 0..1 and 2..4, env 1 one unfinished episode; step (4, 1)
    has no impact at all (D_V = D_A = 0) and is left out of every figure."""
    first = np.array([[1, 1], [0, 0], [1, 0], [0, 0], [0, 0]], bool)
    done = np.array([[0, 0], [1, 0], [0, 0], [0, 0], [1, 0]], bool)
    action = np.array([[1, 2], [1, 1], [3, 1], [1, 0], [0, 0]], np.int32)
    d_a = np.array([[3, 1], [1, 1], [2, 1], [2, 3], [1, 0]], np.float32)
    d_v = np.array([[1, 1], [1, 3], [2, 3], [6, 1], [3, 0]], np.float32)
    audio = np.where(d_a + d_v > 0, d_a / np.maximum(d_a + d_v, 1), 0)
    traj = impact.Rollout(obs={}, first=first, hidden=None, state=None, logits=None, action=action, done=done,
                          reward=None, scene=None, node=None, heading=None, target=None)
    scores = impact.ImpactScores(visual=1 - audio, audio=audio, visual_raw=d_v, audio_raw=d_a)
    s = impact.summarize(traj, scores)
    # Shares: env 0 0.75, 0.5 | 0.5, 0.25, 0.25; env 1 0.5, 0.25, 0.25, 0.75, (none).
    assert (s["steps"], s["scored_steps"], s["episodes"]) == (10, 9, 2)
    np.testing.assert_allclose(s["audio_share"], (0.75 + 0.5 + 0.5 + 0.25 + 0.25 + 0.5 + 0.25 + 0.25 + 0.75) / 9)
    np.testing.assert_allclose(s["audio_dominant"], 2 / 9)
    # Complete episodes: [0.75, 0.5] (sd 0.125) and [0.5, 0.25, 0.25] (sd 0.1179).
    sd2 = np.std([0.5, 0.25, 0.25])
    np.testing.assert_allclose(s["within_episode_sd"], (0.125 + sd2) / 2)
    np.testing.assert_allclose(s["between_episode_sd"], np.std([0.625, 1 / 3]))
    np.testing.assert_allclose(s["audio_raw_median"], 1.0)  # D_A scored: five 1s, two 2s, two 3s
    np.testing.assert_allclose(s["visual_raw_median"], 2.0)  # D_V scored: 1 1 1 1 2 3 3 3 6
    by = s["audio_share_by_action"]
    np.testing.assert_allclose(by["FORWARD"], (0.75 + 0.5 + 0.25 + 0.25 + 0.25) / 5)
    np.testing.assert_allclose(by["STOP"], (0.25 + 0.75) / 2)  # step (4, 1) took STOP but is not scored
    np.testing.assert_allclose([by["LEFT"], by["RIGHT"]], [0.5, 0.5])


def test_analysis_config_plays_table_runs_on_the_render_off_their_training_env():
    from fsaavn_jax.runs import TrainConfig

    table = TrainConfig(audio="table", name="x")
    assert impact.analysis_config(table, None) is table
    played = impact.analysis_config(table, "test")
    assert played.audio == "render" and dataclasses.replace(played, audio="table") == table
    render = TrainConfig(audio="render", name="x")
    assert impact.analysis_config(render, "test") is render


@pytest.mark.slow  # builds two tiny-preset trainers and scores their rollouts: about a minute on 2 cores
def test_impact_table_script_on_two_runs(tmp_path, experiment, untrained_run):
    import json

    from fsaavn_jax.runs import TrainConfig, resolve

    script = experiment("impact_table")
    dirs = []
    for fusion in ("fsa", "concat"):
        config = resolve(TrainConfig(preset="tiny", out=str(tmp_path), name=fusion, num_envs=2, num_steps=4,
                                     num_updates=1, modality="rgb", fusion=fusion))
        dirs.append(untrained_run(config))
    out, md = tmp_path / "impact.json", tmp_path / "impact.md"
    script.main(["--runs", *dirs, "--scene-split", "test", "--num-envs", "3", "--num-steps", "7",
                 "--num-noise", "2", "--batch-steps", "3", "--json", str(out), "--md", str(md)])
    got = json.loads(out.read_text())
    assert [r["policy"].split("+")[0] for r in got["runs"]] == ["fsa", "concat"]
    for r in got["runs"]:
        assert r["steps"] == 21 and r["update"] == 0 and 0 <= r["audio_share"] <= 1
        assert set(r["audio_share_by_action"]) == {"STOP", "FORWARD", "LEFT", "RIGHT"}
    text = md.read_text()
    assert "| fsa+" in text and "| concat+" in text
    assert text.count(" - concat+") == 1  # the one pair that differs only in its fusion
    with pytest.raises(SystemExit):
        script.main(["--runs", str(tmp_path / "missing")])
    with pytest.raises(SystemExit, match="is not a run directory"):  # a folder, but no run in it
        script.main(["--runs", str(tmp_path)])
