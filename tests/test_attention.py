"""analysis.attention: the distance of each FSA reading's attention from uniform, against numpy
computations written from Eq. 1 and the definitions; and experiments/attention_uniformity.py."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax.analysis.attention import (
    STATS,
    fusion_uniformity,
    policy_uniformity,
    summary,
    token_count,
    uniformity_from_attention,
)
from fsaavn_jax.models.fusion import ATTENTION_FUSIONS, Attention, make_fusion
from fsaavn_jax.models.policy import ActorCritic, PolicyConfig

B = 3


def features(seed, shape=(B, 512)):
    return jnp.asarray(np.maximum(np.random.default_rng(seed).normal(size=shape), 0.0), jnp.float32)


def numpy_stats(tokens, logits):
    """The statistics from their definitions, float64, one sample at a time, row by row."""
    out = {k: [] for k in STATS}
    for x, s in zip(np.asarray(tokens, np.float64), np.asarray(logits, np.float64)):
        n = s.shape[0]
        rows_h, rows_r = [], []
        a = np.empty_like(s)
        for i in range(n):
            w = np.exp(s[i] - s[i].max())
            a[i] = w / w.sum()
            rows_h.append(-np.sum(a[i] * np.log(a[i])))
            rows_r.append(a[i].max() / a[i].min())
        h = np.array(rows_h) / (np.log(n) if n > 1 else np.nan)
        out["entropy"].append(h.mean() if n > 1 else 1.0)
        out["entropy_min"].append(h.min() if n > 1 else 1.0)
        out["ratio"].append(max(rows_r))
        out["log_ratio"].append(np.log(max(rows_r)))
        mean = x.mean(0)
        dev = np.abs(a @ x - mean).max()
        out["dev"].append(dev)
        spread = np.abs(x - mean).max()
        out["dev_rel"].append(dev / spread if spread > 0 else 0.0)
    return {k: np.array(v) for k, v in out.items()}


def assert_stats_close(u, ref, rtol=1e-5, atol=1e-7):
    big = ref["ratio"] > np.finfo(np.float32).max  # overflows f32: inf, and log_ratio stays finite
    assert np.all(np.isinf(np.asarray(u.ratio)[big]))
    ref = {**ref, "ratio": np.where(big, np.inf, ref["ratio"])}
    for k in STATS:
        np.testing.assert_allclose(np.asarray(getattr(u, k), np.float64), ref[k], rtol=rtol, atol=atol, err_msg=k)


@pytest.mark.parametrize("n, w, scale", [(1, 5, 1.0), (4, 8, 0.1), (8, 3, 5.0), (64, 1, 30.0)])
def test_uniformity_from_attention_matches_numpy(n, w, scale):
    rng = np.random.default_rng(n)
    tokens = rng.normal(size=(B, n, w))
    logits = scale * rng.normal(size=(B, n, n))
    u = jax.jit(uniformity_from_attention)(Attention(jnp.asarray(tokens, jnp.float32), jnp.asarray(logits, jnp.float32)))
    ref = numpy_stats(tokens.astype(np.float32), logits.astype(np.float32))
    assert_stats_close(u, ref, rtol=1e-4 if scale == 30.0 else 1e-5, atol=1e-6)
    assert np.all((np.asarray(u.dev_rel) >= 0) & (np.asarray(u.dev_rel) <= 1 + 1e-6))


def test_uniform_and_one_hot_limits():
    tokens = jnp.asarray(np.random.default_rng(0).normal(size=(B, 4, 6)), jnp.float32)
    flat = uniformity_from_attention(Attention(tokens, jnp.full((B, 4, 4), 2.5)))
    np.testing.assert_allclose(flat.entropy, 1.0, rtol=1e-6)
    np.testing.assert_allclose(flat.ratio, 1.0)
    np.testing.assert_allclose(flat.dev, 0.0, atol=1e-6)
    # A = I (a huge diagonal): entropy 0, A X = X, so dev_rel = 1.
    eye = uniformity_from_attention(Attention(tokens, jnp.broadcast_to(60.0 * jnp.eye(4), (B, 4, 4))))
    np.testing.assert_allclose(eye.entropy, 0.0, atol=1e-6)
    np.testing.assert_allclose(eye.dev_rel, 1.0, rtol=1e-5)
    np.testing.assert_allclose(eye.log_ratio, 60.0)


def numpy_readings(fusion, p, audio, visual, d=256):
    """(tokens, logits) of each reading written from Eq. 1 and docs/fusion.md, float64."""
    sig = lambda z: 1 / (1 + np.exp(-z))  # noqa: E731
    w1, w2 = (np.asarray(p[k]["kernel"], np.float64) for k in ("W1", "W2"))
    a, v = np.asarray(audio, np.float64), None if visual is None else np.asarray(visual, np.float64)
    e = a if v is None else np.concatenate([v, a], -1)
    if fusion in ("fsa", "fsa-cat"):  # each feature a scalar token
        return e[..., None], sig(e @ w1)[:, :, None] * sig(e @ w2)[:, None, :] / np.sqrt(d)
    if fusion == "fsa2":
        x = a[:, None] if v is None else np.stack([v, a], 1)
    else:
        x = e.reshape(e.shape[0], {"fsa4": 4, "fsa8": 8}[fusion], -1)
    return x, np.einsum("bid,bjd->bij", sig(x @ w1), sig(x @ w2)) / np.sqrt(d)


@pytest.mark.parametrize("fusion", ATTENTION_FUSIONS)
def test_fusion_uniformity_matches_numpy_from_the_weights(fusion):
    audio, visual = features(1), features(2)
    for vis in (visual, None):
        p = make_fusion(fusion).init(jax.random.key(3, impl="rbg"), audio, vis)["params"]
        # Larger weights than at initialisation, so the token readings are visibly non-uniform.
        p = jax.tree_util.tree_map(lambda w: 4.0 * w, p)
        u = jax.jit(lambda p, a, v: fusion_uniformity(fusion, p, a, v, batch_size=2))(p, audio, vis)
        ref = numpy_stats(*numpy_readings(fusion, p, audio, vis))
        assert_stats_close(u, ref, rtol=2e-4, atol=1e-6)
        assert u.entropy.shape == (B,)
        if fusion in ("fsa", "fsa-cat"):  # logits in [0, 1/16] whatever the weights (docs/fusion.md):
            assert np.all(np.asarray(u.ratio) <= np.exp(1 / 16) * (1 + 1e-6))
            # |A e - mean(e)| <= (e^(1/16) - 1) mean|e - mean(e)|, so dev_rel <= e^(1/16) - 1 too.
            e = np.asarray(audio if vis is None else np.concatenate([vis, audio], -1), np.float64)
            spread = np.abs(e - e.mean(-1, keepdims=True)).mean(-1)
            assert np.all(np.asarray(u.dev) <= (np.exp(1 / 16) - 1) * spread * (1 + 1e-4))
            assert np.all(np.asarray(u.dev_rel) <= np.exp(1 / 16) - 1)
    assert token_count(fusion) == {"fsa": 1024, "fsa-cat": 1024, "fsa2": 2, "fsa4": 4, "fsa8": 8}[fusion]
    assert token_count(fusion, 512, None) == {"fsa": 512, "fsa-cat": 512, "fsa2": 1, "fsa4": 4, "fsa8": 8}[fusion]


def test_policy_uniformity_picks_the_fusion_and_refuses_what_has_no_attention():
    audio, visual = features(4, (B, 16)), features(5, (B, 16))
    small = dict(modality="depth", audio_shape=(65, 26, 2), visual_shape=(36, 36), hidden_size=16)
    p4 = make_fusion("fsa4").init(jax.random.key(6, impl="rbg"), audio, visual)["params"]
    want = fusion_uniformity("fsa4", p4, audio, visual)
    got = policy_uniformity(ActorCritic(PolicyConfig(fusion="fsa4", **small)), {"fusion": p4}, audio, visual)
    switch = ActorCritic(PolicyConfig(fusion="switch", fusions=("concat", "fsa4"), **small))
    got_sw = policy_uniformity(switch, {"fusion": {"fsa4": p4}}, audio, visual, fusion="fsa4")
    for k in STATS:
        np.testing.assert_array_equal(getattr(got, k), getattr(want, k))
        np.testing.assert_array_equal(getattr(got_sw, k), getattr(want, k))
    with pytest.raises(ValueError, match="no attention"):
        policy_uniformity(ActorCritic(PolicyConfig(fusion="concat", **small)), {}, audio, visual)
    with pytest.raises(ValueError, match="needs fusion="):
        policy_uniformity(switch, {"fusion": {"fsa4": p4}}, audio, visual)
    with pytest.raises(ValueError, match="not 'fsa'"):
        policy_uniformity(ActorCritic(PolicyConfig(fusion="fsa4", **small)), {"fusion": p4}, audio, visual,
                          fusion="fsa")
    s = summary(want)
    assert set(s) == set(STATS) and s["entropy"]["min"] <= s["entropy"]["median"] <= s["entropy"]["max"]


# ------------------------------------------------------------------------ the experiments script


@pytest.mark.slow  # builds an env, a trainer and rollouts for each reading: about a minute on 2 cores
def test_script_at_init_and_on_a_run(tmp_path, experiment, untrained_run):
    script = experiment("attention_uniformity")
    from fsaavn_jax.runs import TrainConfig, resolve

    out = tmp_path / "init.json"
    script.main(["--scenes", "builtin", "--image-size", "36", "--hidden-size", "16", "--num-envs", "2",
                 "--num-steps", "4", "--json", str(out)])
    init = json.loads(out.read_text())
    assert [r["fusion"] for r in init["readings"]] == list(ATTENTION_FUSIONS)
    for r in init["readings"]:
        s = r["stats"]
        assert r["samples"] == 8 and 0.99 < s["entropy"]["mean"] <= 1 + 1e-6 and s["ratio"]["min"] >= 1
    # An untrained tiny-preset run directory (config.json and the checkpoint of update 0), fsa4.
    config = resolve(TrainConfig(preset="tiny", out=str(tmp_path), name="fsa4", num_envs=2, num_steps=4,
                                 num_updates=1, modality="blind", fusion="fsa4"))
    run_dir = untrained_run(config)
    out = tmp_path / "run.json"
    script.main(["--run", run_dir, "--num-envs", "2", "--num-steps", "3", "--json", str(out)])
    got = json.loads(out.read_text())
    (row,) = got["readings"]
    assert row["fusion"] == "fsa4" and row["tokens"] == 4 and row["samples"] == 6
    assert got["setup"]["update"] == 0
    with pytest.raises(SystemExit):  # concat has no attention
        config = dataclasses.replace(config, name="concat", fusion="concat")
        concat_dir = untrained_run(config)
        script.main(["--run", concat_dir, "--num-envs", "2", "--num-steps", "3"])
