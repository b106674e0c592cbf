"""The AV-WaN and CMHM networks (models/avwan.py, models/cmhm.py): parameter counts against the
reference layer lists counted by hand, shapes, jit and vmap, the masked head, episode resets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax.models.avwan import MASKED_LOGIT, AVWaNConfig, AVWaNPolicy, WaypointNetConfig, masked_logits
from fsaavn_jax.models.cmhm import CMHMConfig, CMHMPolicy, _Stack, conv_transpose, conv_valid
from fsaavn_jax.models.policy import count_params


# ---- counting by hand, from the reference's nn.Conv2d / nn.ConvTranspose2d / nn.Linear / nn.GRU lists ----
def conv(kh, kw, cin, cout):  # Conv2d and ConvTranspose2d: one kh x kw x cin x cout kernel and cout biases
    return kh * kw * cin * cout + cout


def linear(i, o):
    return i * o + o


def gru(d, h):  # torch.nn.GRU, one layer: weight_ih 3H x D, weight_hh 3H x H, two 3H biases
    return 3 * h * d + 3 * h * h + 6 * h


def out(n, k, s):  # VALID conv output side
    return (n - k) // s + 1


def side(n, layers):
    for k, s in layers:
        n = out(n, k, s)
    return n


def cnn_32_64_32(cin, k, hw, layers, hidden):
    """AV-WaN's CNN: conv(k0, cin->32), conv(k1, 32->64), conv(k2, 64->32), Linear(32*h*w, hidden)."""
    h, w = side(hw[0], layers), side(hw[1], layers)
    return (conv(k[0], k[0], cin, 32) + conv(k[1], k[1], 32, 64) + conv(k[2], k[2], 64, 32)
            + linear(32 * h * w, hidden))


def shapes(policy):
    return jax.eval_shape(lambda k: policy.init_variables(k, 1), jax.random.key(0))["params"]


H = 512
AUDIO_LARGE = dict(k=(8, 4, 3), layers=((8, 4), (4, 2), (3, 1)))  # AudioCNN, both sides >= 30
AUDIO_SMALL = dict(k=(5, 3, 3), layers=((5, 2), (3, 2), (3, 1)))  # a side < 30 (65 x 26)


@pytest.mark.parametrize("audio,gm,gm_layers", [
    ((65, 69), 200, ((8, 4), (4, 2), (3, 1))),
    ((65, 26), 400, ((8, 5), (4, 4), (3, 2))),
    ((65, 69), 100, ((8, 4), (4, 2), (3, 1))),  # the cpu protocol's map pooled 2 x 2: the 200 map's layers
])
def test_avwan_parameter_counts_match_the_reference_layers(audio, gm, gm_layers):
    p = shapes(AVWaNPolicy(AVWaNConfig(audio_shape=audio + (2,), gm_size=gm, hidden_size=H)))
    a = AUDIO_LARGE if min(audio) >= 30 else AUDIO_SMALL
    expected = {
        "audio_encoder": cnn_32_64_32(2, a["k"], audio, a["layers"], H),
        "gm_encoder": cnn_32_64_32(2, (8, 4, 3), (gm, gm), gm_layers, H),
        "am_encoder": cnn_32_64_32(1, (5, 3, 3), (20, 20), ((5, 2), (3, 1), (3, 1)), H),
        "gru": gru(3 * H, H),  # rnn input: audio + gm + am (blind: ENCODE_DEPTH False)
        "actor": linear(H, 81),  # CategoricalNetWithMask over the 9 x 9 action map
        "critic": linear(H, 1),
    }
    assert {k: count_params(v) for k, v in p.items()} == expected
    # the spatial sizes the docstring states, as a cross-check of the hand arithmetic
    assert side(gm, gm_layers) == {200: 21, 400: 9, 100: 9}[gm]


@pytest.mark.parametrize("audio", [(65, 69), (65, 26)])
def test_cmhm_parameter_counts_match_the_reference_layers(audio):
    p = shapes(CMHMPolicy(CMHMConfig(audio_shape=audio + (2,), visual_shape=(128, 128), hidden_size=H)))
    if min(audio) >= 30:
        a = AUDIO_LARGE
        decoder = conv(4, 4, 32, 64) + conv(10, 10, 64, 32) + conv(5, 5, 32, 2)
        upsampling = conv(8, 8, 2, 32) + conv(1, 13, 32, 2)
    else:
        a = AUDIO_SMALL
        decoder = conv(3, 3, 32, 64) + conv(3, 3, 64, 32) + conv(5, 6, 32, 2)
        upsampling = conv(5, 2, 2, 32) + conv(4, 2, 32, 32) + conv(1, 5, 32, 2)
    encoder = cnn_32_64_32(2, a["k"], audio, a["layers"], H)  # convs + the `cnn` Linear
    expected = {
        "audio_autoencoder": encoder + decoder + upsampling,
        "audio_visual_encoder": cnn_32_64_32(4, (8, 4, 3), (200, 200), ((8, 4), (4, 2), (3, 1)), H),
        "visual_encoder": cnn_32_64_32(1, (8, 4, 3), (128, 128), ((8, 4), (4, 2), (3, 1)), H),  # depth
        "gru": gru(3 * H, H),
        "actor": linear(H, 9),  # Dav-Nav's 3 x 3 action map
        "critic": linear(H, 1),
    }
    assert {k: count_params(v) for k, v in p.items()} == expected


def test_cmhm_on_the_pooled_map_pools_its_mask_the_same_way():
    # The cpu protocol's 100-cell map (MapConfig.gm_pool 2): the audio-visual CNN is the 200 map's
    # layers on 100 cells, and the 200 x 200 upsampled mask is averaged over the same 2 x 2 blocks.
    pol = CMHMPolicy(CMHMConfig(gm_size=100, visual_shape=(64, 64), hidden_size=SMALL))
    assert pol.config.mask_pool == 2 and CMHMConfig().mask_pool == 1
    p = shapes(pol)
    assert count_params(p["audio_visual_encoder"]) == cnn_32_64_32(4, (8, 4, 3), (100, 100), ((8, 4), (4, 2), (3, 1)),
                                                                   SMALL)
    v = pol.init_variables(jax.random.key(2), 1)
    obs = random_obs(pol, jax.random.key(4), 1, 2)
    assert obs["gm"].shape == (1, 2, 100, 100, 2)
    _, mask = pol.apply(v, obs["spectrogram"][0], method=lambda m, x: m.audio_autoencoder(x))
    pooled = np.asarray(mask).reshape(2, 100, 2, 100, 2, 2).mean(axis=(2, 4))  # by hand, not mean_pool
    av = pol.apply(v, jnp.concatenate([obs["gm"][0], pooled], -1), method=lambda m, x: m.audio_visual_encoder(x))
    np.testing.assert_allclose(pol.apply(v, obs, method=CMHMPolicy.embed)[0, :, SMALL:2 * SMALL], av,
                               rtol=1e-5, atol=1e-6)


# ---- small networks for the behaviour tests ---------------------------------------------------------
SMALL = 32


@pytest.fixture(scope="module")
def avwan():
    pol = AVWaNPolicy(AVWaNConfig(hidden_size=SMALL))
    return pol, pol.init_variables(jax.random.key(0), 2), jax.jit(pol.apply)


@pytest.fixture(scope="module")
def cmhm():
    pol = CMHMPolicy(CMHMConfig(visual_shape=(64, 64), hidden_size=SMALL))
    return pol, pol.init_variables(jax.random.key(1), 2), jax.jit(pol.apply)


def random_obs(policy, key, t, b, mask_rate=0.5):
    """Random observations [t, b, ...] with the keys of ``policy.dummy_obs``; about ``mask_rate`` of
    the action-map cells masked, never the centre (STOP)."""
    like = policy.dummy_obs(t, b)
    keys = jax.random.split(key, len(like) + 1)
    obs = {k: jax.random.uniform(kk, v.shape) for (k, v), kk in zip(sorted(like.items()), keys)}
    m = policy.config.action_map_size
    am = (jax.random.uniform(keys[-1], (t, b, m, m, 1)) > mask_rate).astype(jnp.float32)
    obs["action_map"] = am.at[:, :, m // 2, m // 2].set(1.0)
    return obs


@pytest.mark.slow  # 40-50 s each on a 2-core CPU (vmap of the 200x200 map CNNs); experiments/run_slow_tests.sh
@pytest.mark.parametrize("which", ["avwan", "cmhm"])
def test_shapes_jit_and_vmap(which, request):
    policy, v, apply = request.getfixturevalue(which)  # apply: the jitted policy.apply
    t, b = 3, 2
    obs = random_obs(policy, jax.random.key(2), t, b)
    done = jnp.zeros((t, b), bool)
    h0 = policy.initialize_carry(b, SMALL)
    h, logits, value = apply(v, h0, (obs, done))
    a = policy.config.num_actions
    assert h.shape == (b, SMALL) and logits.shape == (t, b, a) and value.shape == (t, b)
    assert a == {"avwan": 81, "cmhm": 9}[which]
    assert np.isfinite(np.asarray(value)).all() and np.isfinite(np.asarray(h)).all()
    # vmap over a leading axis of independent batches equals running each batch alone
    obs2 = jax.tree_util.tree_map(lambda x: jnp.stack([x, x[:, ::-1]]), obs)
    vh, vl, vv = jax.jit(jax.vmap(lambda o: policy.apply(v, h0, (o, done))))(obs2)
    _, l1, v1 = apply(v, h0, (jax.tree_util.tree_map(lambda x: x[1], obs2), done))
    np.testing.assert_allclose(vl[0], logits, atol=1e-5)
    np.testing.assert_allclose(vv[0], value, atol=1e-5)
    np.testing.assert_allclose(vl[1], l1, atol=1e-5)
    np.testing.assert_allclose(vv[1], v1, atol=1e-5)


@pytest.mark.parametrize("which", ["avwan", "cmhm"])
def test_masked_actions_have_probability_zero_and_are_never_sampled(which, request):
    policy, v, apply = request.getfixturevalue(which)
    t, b = 4, 2
    obs = random_obs(policy, jax.random.key(3), t, b)
    # scale the head's weights so that the unmasked distribution is far from uniform
    params = v["params"]
    v = {"params": {**params, "actor": {**params["actor"], "kernel": params["actor"]["kernel"] * 300.0}}}
    _, logits, _ = apply(v, policy.initialize_carry(b, SMALL), (obs, jnp.zeros((t, b), bool)))
    mask = np.asarray(obs["action_map"]).reshape(t, b, -1) > 0
    assert (~mask).any() and mask.any(axis=-1).all()
    probs = np.asarray(jax.nn.softmax(logits))
    assert np.all(probs[~mask] == 0.0)  # exactly 0, not small
    np.testing.assert_allclose(probs.sum(-1), 1.0, atol=1e-5)
    # the reference: softmax(linear) * mask, renormalised by Categorical(probs=...)
    _, raw_logits, _ = _unmasked_logits(policy, apply, v, obs, b)
    ref = np.asarray(jax.nn.softmax(raw_logits)) * mask
    ref /= ref.sum(-1, keepdims=True)
    np.testing.assert_allclose(probs, ref, rtol=1e-5, atol=1e-7)
    # ppo.py's sampling (jax.random.categorical on the logits), many draws: never a masked cell
    keys = jax.random.split(jax.random.key(4), 4000)
    draws = np.asarray(jax.jit(jax.vmap(lambda k: jax.random.categorical(k, logits)))(keys))  # [K,t,b]
    chosen = np.take_along_axis(np.broadcast_to(mask, (len(keys),) + mask.shape), draws[..., None], -1)[..., 0]
    assert chosen.all()
    # PPO's entropy and log-probs stay finite (a -inf logit would give 0 * -inf = NaN)
    logp = jax.nn.log_softmax(logits)
    assert np.isfinite(np.asarray(-(jnp.exp(logp) * logp).sum(-1))).all()
    # and masked cells receive no gradient
    g = jax.grad(lambda lg: jax.nn.log_softmax(masked_logits(lg, jnp.asarray(mask)))[..., 0].sum())(raw_logits)
    assert np.all(np.asarray(g)[~mask] == 0.0)


def _unmasked_logits(policy, apply, v, obs, b):
    """The head's logits with every cell selectable (the same network, an all-ones action map)."""
    allowed = dict(obs, action_map=jnp.ones_like(obs["action_map"]))
    t = obs["action_map"].shape[0]
    return apply(v, policy.initialize_carry(b, SMALL), (allowed, jnp.zeros((t, b), bool)))


def test_masked_logits_keep_the_logits_of_selectable_cells():
    lg = jnp.array([[0.3, -2.0, 5.0]])
    out = masked_logits(lg, jnp.array([[True, False, True]]))
    np.testing.assert_array_equal(out, np.float32([[0.3, MASKED_LOGIT, 5.0]]))


@pytest.mark.parametrize("which", ["avwan", "cmhm"])
def test_hidden_state_resets_where_done(which, request):
    policy, v, apply = request.getfixturevalue(which)
    t, b = 4, 2
    obs = random_obs(policy, jax.random.key(5), t, b)
    h0 = jax.random.normal(jax.random.key(6), (b, SMALL))
    done = jnp.array([[False, False], [True, False], [False, False], [False, True]])
    _, logits, value = apply(v, h0, (obs, done))
    # env 0 restarts at t = 1: from there it is a fresh run from zeros on obs[1:]
    tail = jax.tree_util.tree_map(lambda x: x[1:], obs)
    _, l_fresh, v_fresh = apply(v, jnp.zeros_like(h0), (tail, jnp.zeros((t - 1, b), bool)))
    np.testing.assert_allclose(logits[1:, 0], l_fresh[:, 0], atol=1e-5)
    np.testing.assert_allclose(value[1:, 0], v_fresh[:, 0], atol=1e-5)
    # env 1 restarts at t = 3
    last = jax.tree_util.tree_map(lambda x: x[3:], obs)
    _, l_last, _ = apply(v, jnp.zeros_like(h0), (last, jnp.zeros((1, b), bool)))
    np.testing.assert_allclose(logits[3, 1], l_last[0, 1], atol=1e-5)
    # ... and before its reset each env did carry h0 (so the comparisons above can fail)
    _, _, v_zero = apply(v, jnp.zeros_like(h0), (obs, jnp.zeros((t, b), bool)))
    assert np.abs(np.asarray(v_zero[0]) - np.asarray(value[0])).min() > 1e-6


@pytest.mark.parametrize("shape,kernel,strides", [((1, 3, 4, 2), (2, 3), (3, 2)), ((2, 5, 4, 3), (8, 8), (3, 3)),
                                                  ((1, 4, 3, 5), (5, 2), (3, 4)), ((1, 3, 3, 4), (4, 4), (1, 1))])
def test_conv_transpose_is_torch_conv_transpose2d(shape, kernel, strides):
    """y[o, s*q + a] += x[i, q] * w[a, i, o] with output (n - 1) * s + k, per axis (PyTorch's definition)."""
    x = np.asarray(jax.random.normal(jax.random.key(7), shape))
    w = np.asarray(jax.random.normal(jax.random.key(8), kernel + (shape[-1], 3)))
    y = np.asarray(conv_transpose(jnp.asarray(x), jnp.asarray(w), strides))
    (n, h, wd, _), (kh, kw), (sh, sw) = shape, kernel, strides
    ref = np.zeros((n, (h - 1) * sh + kh, (wd - 1) * sw + kw, 3))
    for q in range(h):
        for r in range(wd):
            for a in range(kh):
                for c in range(kw):
                    ref[:, sh * q + a, sw * r + c] += x[:, q, r] @ w[a, c]
    np.testing.assert_allclose(y, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("cin,cout", [(2, 6), (6, 2)])  # both of conv_valid's forms
def test_conv_valid_and_its_gradients_match_xla_conv(cin, cout):
    x = jax.random.normal(jax.random.key(1), (2, 7, 9, cin))
    w = jax.random.normal(jax.random.key(2), (2, 4, cin, cout))
    g = jax.random.normal(jax.random.key(3), (2, 6, 6, cout))

    def xla(x, w):
        return jax.lax.conv_general_dilated(x, w, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))

    for f in (conv_valid, xla):
        assert f(x, w).shape == (2, 6, 6, cout)
    np.testing.assert_allclose(conv_valid(x, w), xla(x, w), rtol=1e-5, atol=1e-5)
    ours = jax.grad(lambda x, w: jnp.sum(conv_valid(x, w) * g), (0, 1))(x, w)
    theirs = jax.grad(lambda x, w: jnp.sum(xla(x, w) * g), (0, 1))(x, w)
    for a, b in zip(ours, theirs):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


def test_upsampling_in_chunks_is_the_upsampling_in_one_piece():
    """Same values and gradients whether the branch runs over chunks (6 samples in 3 x 2) or at once."""
    layers = ((4, (3, 3), (2, 2), True), (2, (1, 3), (1, 1), False))
    x = jax.random.normal(jax.random.key(4), (6, 5, 6, 2))
    chunked, whole = _Stack(layers, chunk=2), _Stack(layers, chunk=6)
    v = whole.init(jax.random.key(5), x)
    np.testing.assert_allclose(chunked.apply(v, x), whole.apply(v, x), rtol=1e-6, atol=1e-6)
    ga, gb = (jax.grad(lambda p, m=m: jnp.sum(m.apply(p, x) ** 2))(v) for m in (chunked, whole))
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5), ga, gb)
    # the ConvT -> ReLU -> 1 x K pair runs in phases (row_conv_phases); it is the plain composition
    p = v["params"]
    plain = jax.nn.relu(conv_transpose(x, p["layer0"]["kernel"], (2, 2)) + p["layer0"]["bias"])
    plain = jax.nn.relu(conv_valid(plain, p["layer1"]["kernel"]) + p["layer1"]["bias"])
    np.testing.assert_allclose(whole.apply(v, x), plain, rtol=1e-5, atol=1e-5)


@pytest.mark.slow  # about 25 s per shape on a 2-core CPU; experiments/run_slow_tests.sh
@pytest.mark.parametrize("audio", [(65, 69), (65, 26)])
def test_cmhm_mask_is_the_map_size_and_the_decoder_reconstructs_the_spectrogram(audio):
    pol = CMHMPolicy(CMHMConfig(audio_shape=audio + (2,), visual_shape=(64, 64), hidden_size=SMALL))
    v = pol.init_variables(jax.random.key(9), 1)
    spec = jax.random.uniform(jax.random.key(10), (2,) + audio + (2,))
    feats, mask = pol.apply(v, spec, method=lambda m, x: m.audio_autoencoder(x))
    assert feats.shape == (2, SMALL) and mask.shape == (2, 200, 200, 2)
    assert float(mask.min()) >= 0.0  # ends with a ReLU
    obs = random_obs(pol, jax.random.key(11), 1, 2)
    assert pol.apply(v, obs, method=CMHMPolicy.reconstruction).shape == (1, 2) + audio + (2,)
    loss = pol.apply(v, obs, method=CMHMPolicy.reconstruction_loss)
    assert loss.shape == () and np.isfinite(float(loss)) and float(loss) > 0


def test_configs_refuse_what_the_reference_does_not_define():
    with pytest.raises(ValueError, match="200 or 400"):
        AVWaNConfig(gm_size=300)
    with pytest.raises(ValueError, match="not the 400-cell"):
        CMHMConfig(gm_size=400)
    with pytest.raises(ValueError, match="depth, rgb or rgbd"):
        CMHMConfig(modality="blind")


def test_the_configs_share_one_base():
    """AV-WaN's and CMHM's configs take the shared fields and checks from ``WaypointNetConfig``; each
    adds only its own branch's fields (CMHM overrides the action map's default: Dav-Nav's 3 x 3)."""
    import dataclasses

    base = [f.name for f in dataclasses.fields(WaypointNetConfig)]
    for cls, own in ((AVWaNConfig, ["am_size"]), (CMHMConfig, ["visual_shape", "modality"])):
        assert issubclass(cls, WaypointNetConfig)
        assert [f.name for f in dataclasses.fields(cls)] == base + own, cls
        with pytest.raises(ValueError, match="conv_impl must be one of"):
            cls(conv_impl="nope")
        c = cls(audio_shape=[65, 69, 2], hidden_size=8)
        assert c.audio_shape == (65, 69, 2) and c.gru_input == 24 and c.switch is False
    assert (AVWaNConfig().num_actions, CMHMConfig().num_actions) == (81, 9)
    assert AVWaNConfig().gm_size == CMHMConfig().gm_size == 200
