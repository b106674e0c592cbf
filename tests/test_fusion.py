"""Fusions: FSA (Eq. 1) fast moment form == direct O(N^2) form == float64 numpy; Concat/EMul/EM;
the other readings of Eq. 1 (fsa-cat, fsa4/fsa8) against numpy, their special cases, parameter
counts from the layer specs, their attention, the fusion switch and a PPO update with them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax.models.fusion import (
    ATTENTION_FUSIONS,
    EM,
    FSA,
    FUSIONS,
    Concat,
    EMul,
    FSATokens,
    FSATwoToken,
    FusionSwitch,
    fsa_attend_direct,
    fsa_attend_taylor,
    fused_dim,
    make_fusion,
)
from fsaavn_jax.models.policy import ActorCritic, PolicyConfig, init_policy, summarize

B, N = 3, 1024
SCALE = 1.0 / np.sqrt(256.0)  # d = 256


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


def features(seed, shape=(B, 512)):
    # Encoder outputs are ReLU'd: non-negative, roughly unit scale.
    return jnp.asarray(np.maximum(np.random.default_rng(seed).normal(size=shape), 0.0), jnp.float32)


def numpy_eq1(e, w1, w2, d=256):
    """Paper Eq. 1 in float64 numpy, written from the formula (rows are samples)."""
    e, w1, w2 = (np.asarray(v, np.float64) for v in (e, w1, w2))
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))  # noqa: E731
    q, k = sig(e @ w1), sig(e @ w2)  # flax Dense: y = x @ kernel
    logits = q[:, :, None] * k[:, None, :] / np.sqrt(d)  # [B, N, N], one scalar token per feature
    logits -= logits.max(-1, keepdims=True)
    att = np.exp(logits)
    att /= att.sum(-1, keepdims=True)
    return np.einsum("bij,bj->bi", att, e) + e


def attention_inputs(seed, spread=3.0):
    rng = np.random.default_rng(seed)
    e = np.abs(rng.normal(size=(B, N)))
    a = 1 / (1 + np.exp(-spread * rng.normal(size=(B, N))))
    b = 1 / (1 + np.exp(-spread * rng.normal(size=(B, N))))
    return [jnp.asarray(v, jnp.float32) for v in (e, a, b)]


@pytest.mark.parametrize("spread", [1.0, 3.0, 30.0])  # 30: sigmoids saturated at 0 and 1
def test_taylor_equals_direct_equals_float64(spread):
    e, a, b = attention_inputs(0, spread)
    en, an, bn = (np.asarray(v, np.float64) for v in (e, a, b))
    logits = SCALE * an[:, :, None] * bn[:, None, :]
    w = np.exp(logits - logits.max(-1, keepdims=True))
    ref = np.einsum("bij,bj->bi", w / w.sum(-1, keepdims=True), en)
    fast, direct = jax.jit(lambda e, a, b: (fsa_attend_taylor(e, a, b, SCALE),
                                            fsa_attend_direct(e, a, b, SCALE)))(e, a, b)
    # Measured here: ~2e-7 (taylor) and ~3e-7 (direct) against float64: both at float32 rounding.
    assert rel_err(fast, ref) < 1e-6
    assert rel_err(direct, ref) < 1e-6
    assert rel_err(fast, direct) < 1e-6
    # The attention's deviation from the plain mean (what FSA adds beyond e + mean(e)) agrees too.
    dev_ref = ref - en.mean(-1, keepdims=True)
    dev_fast = np.asarray(fast, np.float64) - en.mean(-1, keepdims=True)
    assert np.abs(dev_fast - dev_ref).max() < 1e-3 * np.abs(dev_ref).max() + 1e-6


def test_taylor_gradients_equal_direct():
    e, a, b = attention_inputs(1)
    ct = jnp.asarray(np.random.default_rng(2).normal(size=(B, N)), jnp.float32)

    def loss(f):
        return lambda e, a, b: jnp.sum(f(e, a, b, SCALE) * ct)

    gf, gd = jax.jit(lambda e, a, b: (jax.grad(loss(fsa_attend_taylor), (0, 1, 2))(e, a, b),
                                      jax.grad(loss(fsa_attend_direct), (0, 1, 2))(e, a, b)))(e, a, b)
    for x, y in zip(gf, gd):
        assert rel_err(x, y) < 1e-5


@pytest.fixture(scope="module")
def fsa_setup():
    audio, visual = features(3), features(4)
    fsa = FSA(impl="taylor")
    params = jax.jit(fsa.init)(jax.random.key(0, impl="rbg"), audio, visual)
    return audio, visual, params


def test_fsa_module_matches_numpy_eq1(fsa_setup):
    audio, visual, params = fsa_setup
    p = params["params"]
    # W1, W2: dense N x N "weight matrices" over the 1024 concatenated features, no bias.
    assert set(p) == {"W1", "W2"} and set(p["W1"]) == {"kernel"}
    assert p["W1"]["kernel"].shape == (1024, 1024)
    e = np.concatenate([visual, audio], -1)  # paper order e = [f_I, f_B]
    ref = numpy_eq1(e, p["W1"]["kernel"], p["W2"]["kernel"])
    fast = jax.jit(FSA(impl="taylor").apply)(params, audio, visual)
    direct = jax.jit(FSA(impl="direct").apply)(params, audio, visual)
    assert fast.shape == (B, 1024)
    assert rel_err(fast, ref) < 1e-6
    assert rel_err(direct, ref) < 1e-6


def test_fsa_module_param_grads_taylor_equal_direct(fsa_setup):
    audio, visual, params = fsa_setup
    ct = jnp.asarray(np.random.default_rng(5).normal(size=(B, 1024)), jnp.float32)

    def loss(impl):
        return lambda p, a, v: jnp.sum(FSA(impl=impl).apply(p, a, v) * ct)

    (gf, gd) = jax.jit(lambda p, a, v: (jax.grad(loss("taylor"), (0, 1, 2))(p, a, v),
                                        jax.grad(loss("direct"), (0, 1, 2))(p, a, v)))(
        params, audio, visual)
    for x, y in zip(jax.tree_util.tree_leaves(gf), jax.tree_util.tree_leaves(gd)):
        assert rel_err(x, y) < 1e-5


def test_fsa_default_is_fast():
    assert FSA().impl == "taylor"
    assert make_fusion("fsa").impl == "taylor"


def test_concat_order_is_soundspaces_audio_first():
    audio, visual = features(6), features(7)
    out = Concat().apply({}, audio, visual)
    np.testing.assert_array_equal(out[:, :512], audio)
    np.testing.assert_array_equal(out[:, 512:], visual)
    np.testing.assert_array_equal(Concat().apply({}, audio, None), audio)  # blind


def test_emul_em():
    audio, visual = features(8), features(9)
    np.testing.assert_allclose(EMul().apply({}, audio, visual), audio * visual)
    np.testing.assert_allclose(EM().apply({}, audio, visual), (audio + visual) / 2)
    np.testing.assert_array_equal(EMul().apply({}, audio, None), audio)
    np.testing.assert_array_equal(EM().apply({}, audio, None), audio)


def test_two_token_fsa_matches_numpy():
    audio, visual = features(10), features(11)
    m = FSATwoToken()
    out, v = jax.jit(m.init_with_output)(jax.random.key(1, impl="rbg"), audio, visual)
    p = v["params"]
    assert p["W1"]["kernel"].shape == (512, 256)  # d = 256 is the query/key width here
    x = np.stack([visual, audio], 1).astype(np.float64)  # [B, 2, 512]
    sig = lambda z: 1 / (1 + np.exp(-z))  # noqa: E731
    q = sig(x @ np.asarray(p["W1"]["kernel"], np.float64))
    k = sig(x @ np.asarray(p["W2"]["kernel"], np.float64))
    s = np.einsum("bid,bjd->bij", q, k) / 16.0
    att = np.exp(s - s.max(-1, keepdims=True))
    att /= att.sum(-1, keepdims=True)
    ref = (np.einsum("bij,bjd->bid", att, x) + x).reshape(B, 1024)
    assert out.shape == (B, 1024)
    assert rel_err(out, ref) < 1e-6
    blind = m.apply(v, audio, None)  # one token: softmax = 1, e_o = 2 e
    np.testing.assert_allclose(blind, 2 * audio, rtol=1e-6)


def test_fused_dims():
    widths = {"concat": 1024, "emul": 512, "em": 512, "fsa": 1024, "fsa2": 1024, "fsa-cat": 2048, "fsa4": 1024,
              "fsa8": 1024}
    assert set(widths) == set(FUSIONS)
    assert {f: fused_dim(f) for f in FUSIONS} == widths
    blind = {f: 1024 if f == "fsa-cat" else 512 for f in FUSIONS}  # fsa-cat blind: [A a, a]
    assert {f: fused_dim(f, 512, None) for f in FUSIONS} == blind
    with pytest.raises(ValueError):
        make_fusion("sum")
    with pytest.raises(ValueError):
        fused_dim("sum")


# ------------------------------------------------------------ the other readings of Eq. 1
def softmax_np(s):
    w = np.exp(s - s.max(-1, keepdims=True))
    return w / w.sum(-1, keepdims=True)


def sig_np(z):
    return 1 / (1 + np.exp(-z))


def numpy_tokens(e, w1, w2, t, d=256):
    """Eq. 1 over t consecutive tokens of e (rows are samples), float64: A X + X, flattened."""
    e = np.asarray(e, np.float64)
    x = e.reshape(e.shape[0], t, -1)
    q, k = sig_np(x @ np.asarray(w1, np.float64)), sig_np(x @ np.asarray(w2, np.float64))
    att = softmax_np(np.einsum("bid,bjd->bij", q, k) / np.sqrt(d))
    return (np.einsum("bij,bjd->bid", att, x) + x).reshape(e.shape)


# Parameters of each reading from its layer spec (W1, W2: in -> out, no bias), at the paper's
# 512 + 512 features and blind (512 audio features).
HAND_PARAMS = {
    "fsa": (2 * 1024 * 1024, 2 * 512 * 512),        # W: N -> N over the N scalar tokens
    "fsa-cat": (2 * 1024 * 1024, 2 * 512 * 512),    # the same W1, W2
    "fsa2": (2 * 512 * 256, 2 * 512 * 256),         # W: 512 -> d = 256 (blind: one 512 token)
    "fsa4": (2 * 256 * 256, 2 * 128 * 256),         # W: N/4 -> 256
    "fsa8": (2 * 128 * 256, 2 * 64 * 256),          # W: N/8 -> 256
}


@pytest.mark.parametrize("fusion", ["fsa-cat", "fsa4", "fsa8"])
def test_new_readings_shapes_blind_and_param_counts(fusion):
    audio, visual = features(20), features(21)
    m = make_fusion(fusion)
    for vis, hand, width in ((visual, HAND_PARAMS[fusion][0], fused_dim(fusion)),
                             (None, HAND_PARAMS[fusion][1], fused_dim(fusion, 512, None))):
        out, v = m.init_with_output(jax.random.key(2, impl="rbg"), audio, vis)
        assert set(v["params"]) == {"W1", "W2"} and set(v["params"]["W1"]) == {"kernel"}
        assert sum(x.size for x in jax.tree_util.tree_leaves(v)) == hand
        assert out.shape == (B, width) and np.all(np.isfinite(out))


def test_fsa_cat_is_attention_then_input_and_sums_to_fsa():
    audio, visual = features(22), features(23)
    params = jax.jit(FSA().init)(jax.random.key(3, impl="rbg"), audio, visual)  # same W1, W2 shapes
    cat = jax.jit(make_fusion("fsa-cat").apply)(params, audio, visual)
    add = jax.jit(make_fusion("fsa").apply)(params, audio, visual)
    e = np.concatenate([visual, audio], -1)
    p = params["params"]
    ref = numpy_eq1(e, p["W1"]["kernel"], p["W2"]["kernel"]) - e  # A e, float64
    assert cat.shape == (B, 2048)
    assert rel_err(cat[:, :1024], ref) < 1e-6
    np.testing.assert_array_equal(cat[:, 1024:], e)  # ⊕ as concatenation: [A e, e]
    np.testing.assert_allclose(cat[:, :1024] + cat[:, 1024:], add, rtol=1e-6)
    blind = make_fusion("fsa-cat").init_with_output(jax.random.key(4, impl="rbg"), audio, None)[0]
    np.testing.assert_array_equal(blind[:, 512:], audio)


@pytest.mark.parametrize("t", [4, 8])
def test_token_fsa_matches_numpy(t):
    audio, visual = features(24), features(25)
    out, v = jax.jit(FSATokens(num_tokens=t).init_with_output)(jax.random.key(5, impl="rbg"), audio, visual)
    p = v["params"]
    assert p["W1"]["kernel"].shape == (1024 // t, 256)
    ref = numpy_tokens(np.concatenate([visual, audio], -1), p["W1"]["kernel"], p["W2"]["kernel"], t)
    assert rel_err(out, ref) < 1e-6
    out_b, v_b = FSATokens(num_tokens=t).init_with_output(jax.random.key(6, impl="rbg"), audio, None)
    ref_b = numpy_tokens(audio, v_b["params"]["W1"]["kernel"], v_b["params"]["W2"]["kernel"], t)
    assert out_b.shape == (B, 512) and rel_err(out_b, ref_b) < 1e-6


def test_token_fsa_special_cases():
    audio, visual = features(26), features(27)
    e = np.concatenate([visual, audio], -1)
    # One token: softmax over one score is 1, e_o = e + e.
    one, _ = FSATokens(num_tokens=1).init_with_output(jax.random.key(7, impl="rbg"), audio, visual)
    np.testing.assert_allclose(one, 2 * e, rtol=1e-6)
    # Two tokens with visual: exactly the two-token reading FSATwoToken, with the same parameters.
    v2 = FSATwoToken().init(jax.random.key(8, impl="rbg"), audio, visual)
    np.testing.assert_allclose(FSATokens(num_tokens=2).apply(v2, audio, visual),
                               FSATwoToken().apply(v2, audio, visual), rtol=1e-6)
    # W2 = 0: every key is sigmoid(0) = 1/2, so row i's scores q_i . k_j / 16 do not depend on j
    # and A is uniform: e_o = mean over tokens + X.
    v4 = FSATokens(num_tokens=4).init(jax.random.key(9, impl="rbg"), audio, visual)
    v4 = {"params": {**v4["params"], "W2": {"kernel": jnp.zeros_like(v4["params"]["W2"]["kernel"])}}}
    x = e.reshape(B, 4, 256)
    want = (x.mean(1, keepdims=True) + x).reshape(B, 1024)
    np.testing.assert_allclose(FSATokens(num_tokens=4).apply(v4, audio, visual), want, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="do not divide"):
        FSATokens(num_tokens=3).init(jax.random.key(0, impl="rbg"), audio, visual)


@pytest.mark.parametrize("fusion", ATTENTION_FUSIONS)
def test_attention_rows_sum_to_one_and_give_the_output(fusion):
    audio, visual = features(28), features(29)
    m = make_fusion(fusion)
    for vis in (visual, None):
        (out, att), v = m.init_with_output(jax.random.key(10, impl="rbg"), audio, vis, with_attention=True)
        np.testing.assert_array_equal(out, m.apply(v, audio, vis))  # the plain call is the same
        a = softmax_np(np.asarray(att.logits, np.float64))
        n = att.tokens.shape[-2]
        assert a.shape == (B, n, n)
        np.testing.assert_allclose(a.sum(-1), 1.0, atol=1e-5)
        x = np.asarray(att.tokens, np.float64)
        attended = np.einsum("bij,bjc->bic", a, x)
        ref = np.concatenate([attended.reshape(B, -1), x.reshape(B, -1)], -1) if fusion == "fsa-cat" \
            else (attended + x).reshape(B, -1)
        assert rel_err(out, ref) < 1e-5


def test_literal_reading_logits_are_bounded_whatever_the_weights():
    # Eq. 1 with scalar tokens: sigmoid(.) in (0, 1), so logits in [0, 1/sqrt(256)] = [0, 1/16] and
    # within a row max/min A <= e^(1/16) ~ 1.065, for any W1, W2 and input (here huge weights).
    audio, visual = features(30), features(31)
    m = FSA()
    v = m.init(jax.random.key(11, impl="rbg"), audio, visual)
    v = jax.tree_util.tree_map(lambda w: 100.0 * w, v)
    _, att = m.apply(v, audio, visual, with_attention=True)
    logits = np.asarray(att.logits)
    assert logits.min() >= 0.0 and logits.max() <= 1 / 16
    assert logits.max() - logits.min() > 0.9 / 16  # saturated sigmoids reach the bound
    a = np.asarray(jax.nn.softmax(att.logits, -1))
    assert (a.max(-1) / a.min(-1)).max() <= np.exp(1 / 16) * (1 + 1e-6)


# ------------------------------------------------------------ in a policy and in the switch
SMALL = dict(modality="depth", audio_shape=(65, 26, 2), visual_shape=(36, 36), hidden_size=16)
NEW = ("fsa-cat", "fsa4", "fsa8")


@pytest.mark.parametrize("fusion", ATTENTION_FUSIONS)
def test_policy_param_counts_from_layer_specs(fusion):
    """At the paper's sizes: the fusion's parameters and the GRU, whose input is the fused width."""
    for modality, which in (("depth", 0), ("blind", 1)):
        parts = summarize(PolicyConfig(fusion=fusion, modality=modality))["parts"]
        assert parts["fusion"][0] == HAND_PARAMS[fusion][which]
        gru_in = {"fsa-cat": 2048}.get(fusion, 1024) if modality == "depth" else \
            {"fsa-cat": 1024}.get(fusion, 512)
        h = 512  # GRU: w_ih [in, 3h], w_hh [h, 3h], b_ih and b_hh [3h]
        assert parts["gru"][0] == gru_in * 3 * h + h * 3 * h + 2 * 3 * h


def _obs(t, b, seed=0):
    rng = np.random.default_rng(seed)
    return {"spectrogram": jnp.asarray(rng.uniform(0, 3, (t, b, 65, 26, 2)), jnp.float32),
            "depth": jnp.asarray(rng.uniform(size=(t, b, 36, 36, 1)), jnp.float32)}


def test_new_fusions_in_the_switch_are_each_standalone_fusion():
    """FusionSwitch over every fusion: branch k is fusion k's standalone output, zero-padded to
    the widest (fsa-cat's 2 x 32), with fusion k's parameters embedded and the others' zero."""
    audio, visual = features(32, (B, 16)), features(33, (B, 16))
    switch = FusionSwitch(FUSIONS)
    like = jax.eval_shape(switch.init, jax.random.key(0, impl="rbg"), audio, visual, jnp.int32(0))["params"]
    assert set(like) == set(ATTENTION_FUSIONS)  # one submodule per fusion with weights
    zeros = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), like)
    apply = jax.jit(switch.apply)
    for k, f in enumerate(FUSIONS):
        v = make_fusion(f).init(jax.random.key(12 + k, impl="rbg"), audio, visual)
        want = make_fusion(f).apply(v, audio, visual)
        params = {**zeros, f: v["params"]} if f in like else zeros
        got = apply({"params": params}, audio, visual, jnp.int32(k))
        assert got.shape == (B, 64)
        np.testing.assert_allclose(got[:, :want.shape[-1]], want, rtol=1e-6, err_msg=f)
        assert not np.any(got[:, want.shape[-1]:])


def test_new_fusion_policies_forward_and_gradient():
    """Forward and gradient of a policy with each new fusion, as the branches of one switch policy
    (one set of encoders to compile; each branch is its standalone fusion, tested above): finite,
    the GRU reads the fused width, and the selected fusion's W1, W2 get a gradient, the others none."""
    t, b = 3, 2
    obs, done = _obs(t, b), jnp.zeros((t, b), bool)
    policy = ActorCritic(PolicyConfig(fusion="switch", fusions=NEW, **SMALL))
    params = init_policy(policy, jax.random.key(13, impl="rbg"), 2)["params"]
    assert params["gru"]["w_ih"].shape[0] == policy.config.gru_input == 64  # fsa-cat: 2 x (16 + 16)

    def loss(p, i):
        _, logits, value = policy.apply({"params": p}, policy.initialize_carry(b, 16), (obs, done), fusion_index=i)
        return jnp.sum(jax.nn.log_softmax(logits)[..., 1]) + jnp.sum(value ** 2)

    values, grads = jax.jit(jax.vmap(jax.value_and_grad(loss), (None, 0)))(params, jnp.arange(len(NEW)))
    assert np.all(np.isfinite(values))
    for k, f in enumerate(NEW):
        for g in NEW:
            for name in ("W1", "W2"):  # through the GRU, only the selected branch
                gk = np.asarray(grads["fusion"][g][name]["kernel"][k])
                assert np.all(np.isfinite(gk)) and np.any(gk != 0) == (g == f), (f, g, name)
        gw = np.asarray(grads["gru"]["w_ih"][k])
        assert np.any(gw[:fused_dim(f, 16, 16)]) and not np.any(gw[fused_dim(f, 16, 16):]), f


ROOM = """
#######
#.....#
#.#...#
#.....#
#######
"""


@pytest.mark.slow  # compiles a vmapped PPO program: about 20 s of CPU, a minute on the shared 2 cores
def test_one_ppo_update_trains_each_new_fusion_alone_in_a_switch():
    """One PPO update of a switch program over the new fusions, vmapped over the fusion index as a
    sweep does: every member's metrics are finite, its own fusion's weights move, and the branches
    it does not use (the other fusions, the GRU rows past its width) get exactly zero updates."""
    from fsaavn_jax.envs import AVNavEnv, EnvConfig
    from fsaavn_jax.ppo import Hyperparams, PPOConfig, make_train, policy_config_for
    from fsaavn_jax.scenes import SceneBank, from_ascii

    # Blind (no visual CNN to compile; the fusions read the 16 audio features): seconds to compile.
    scene = from_ascii(ROOM, grid_size=1.0, image_size=4, sample_rate=16000)
    env = AVNavEnv(SceneBank.stack([scene]), EnvConfig(modality="blind", reward="soundspaces"))
    env_params = env.default_params.replace(max_steps=12)
    ppo = PPOConfig(num_envs=2, num_steps=8, num_updates=1, num_minibatches=1, update_epochs=1)
    program = make_train(ppo, env, env_params,
                         ActorCritic(policy_config_for(env, hidden_size=16, fusion="switch", fusions=NEW)))
    hp = Hyperparams.from_config(ppo, env_params)
    index = jnp.arange(len(NEW), dtype=jnp.int32)
    start = jax.jit(jax.vmap(lambda i: program.init(jax.random.PRNGKey(0), hp.replace(fusion_index=i))))(index)
    trained, metrics = jax.jit(jax.vmap(lambda r: program.chunk(r, 1)))(start)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(metrics))
    p0, p1 = start.train_state.params, trained.train_state.params
    for k, f in enumerate(NEW):
        for g in NEW:
            moved = np.asarray(p1["fusion"][g]["W1"]["kernel"][k] - p0["fusion"][g]["W1"]["kernel"][k])
            assert np.any(moved) == (g == f), (f, g)
        width = fused_dim(f, 16, None)
        dw = np.asarray(p1["gru"]["w_ih"][k] - p0["gru"]["w_ih"][k])
        assert np.any(dw[:width]) and not np.any(dw[width:]), f
