"""Encoders: SoundSpaces CNN architecture/counts/init, im2col == native conv, ViT, Capsule."""

import dataclasses
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import flax.linen as nn
from flax.traverse_util import flatten_dict

from fsaavn_jax.models.capsule import CapsuleEncoder, capsule_param_count, squash
from fsaavn_jax.models.encoders import (
    Conv2D,
    audio_cnn_layers,
    cnn_output_hw,
    conv_output_dim,
    im2col_conv,
    im2col_conv_from_phase,
    im2col_conv_to_phase,
    next_blocks,
    phase_chainable,
    make_audio_cnn,
    make_visual_cnn,
    native_conv,
    resolve_conv_impl,
    visual_input,
)
from fsaavn_jax.models.policy import count_layers, count_params
from fsaavn_jax.models.vit import ViTEncoder, adapt_patch_kernel, load_vit_npz, vit_param_count


# rbg keys: the same initialisers, but XLA compiles RngBitGenerator far faster than threefry on CPU
# (about 1.6 s against 6.5 s for a CNN init here), which keeps this file fast.
def key(i=0):
    return jax.random.key(i, impl="rbg")


def uniform(shape, seed=0):
    return jnp.asarray(np.random.default_rng(seed).uniform(size=shape), jnp.float32)


def normal(shape, seed=0):
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)


def shapes_of(module, x_shape):
    return jax.eval_shape(module.init, jax.random.key(0), jnp.zeros(x_shape))["params"]


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


# --- SoundSpaces CNN: geometry and parameter counts derived by hand ------------------------------

def test_cnn_geometry_matches_soundspaces():
    # VisualCNN: kernels 8,4,3 strides 4,2,2 (no size branch): 128 -> 31 -> 14 -> 6.
    #   (128-8)//4+1 = 31, (31-4)//2+1 = 14, (14-3)//2+1 = 6
    assert cnn_output_hw(128, 128, (8, 4, 3), (4, 2, 2)) == (6, 6)
    # AudioCNN, Replica 65x69 (both sides >= 30): kernels 8,4,3 strides 4,2,1.
    #   65: (65-8)//4+1 = 15, (15-4)//2+1 = 6, 6-3+1 = 4;  69: 16, 7, 5
    assert audio_cnn_layers(65, 69) == ((8, 4, 3), (4, 2, 1))
    assert cnn_output_hw(65, 69, (8, 4, 3), (4, 2, 1)) == (4, 5)
    # AudioCNN, MP3D 65x26 (26 < 30): kernels 5,3,3 strides 2,2,1.
    #   65: (65-5)//2+1 = 31, (31-3)//2+1 = 15, 15-3+1 = 13;  26: 11, 5, 3
    assert audio_cnn_layers(65, 26) == ((5, 3, 3), (2, 2, 1))
    assert cnn_output_hw(65, 26, (5, 3, 3), (2, 2, 1)) == (13, 3)


def conv_params(k, cin, cout):
    return k * k * cin * cout + cout


@pytest.mark.parametrize(
    "maker, shape, expected",
    [
        # depth 128x128x1: conv 8x8 1->32, 4x4 32->64, 3x3 64->64, linear 64*6*6=2304 -> 512
        (make_visual_cnn, (1, 128, 128, 1),
         (8 * 8 * 1 * 32 + 32) + (4 * 4 * 32 * 64 + 64) + (3 * 3 * 64 * 64 + 64) + (2304 * 512 + 512)),
        # rgb: only conv0 changes (3 input channels)
        (make_visual_cnn, (1, 128, 128, 3),
         (8 * 8 * 3 * 32 + 32) + (4 * 4 * 32 * 64 + 64) + (3 * 3 * 64 * 64 + 64) + (2304 * 512 + 512)),
        # rgbd: 4 input channels
        (make_visual_cnn, (1, 128, 128, 4),
         (8 * 8 * 4 * 32 + 32) + (4 * 4 * 32 * 64 + 64) + (3 * 3 * 64 * 64 + 64) + (2304 * 512 + 512)),
        # Replica spectrogram 65x69x2: linear 64*4*5 = 1280 -> 512
        (make_audio_cnn, (1, 65, 69, 2),
         (8 * 8 * 2 * 32 + 32) + (4 * 4 * 32 * 64 + 64) + (3 * 3 * 64 * 64 + 64) + (1280 * 512 + 512)),
        # MP3D spectrogram 65x26x2: kernels 5,3,3; linear 64*13*3 = 2496 -> 512
        (make_audio_cnn, (1, 65, 26, 2),
         (5 * 5 * 2 * 32 + 32) + (3 * 3 * 32 * 64 + 64) + (3 * 3 * 64 * 64 + 64) + (2496 * 512 + 512)),
    ],
)
def test_cnn_param_and_layer_counts(maker, shape, expected):
    enc = maker(shape[1], shape[2])
    p = shapes_of(enc, shape)
    assert count_params(p) == expected
    assert sorted(p) == ["conv0", "conv1", "conv2", "linear"]  # 3 convs + 1 linear = 4 layers
    assert count_layers(p) == 4
    assert len(jax.tree_util.tree_leaves(p)) == 8  # kernel + bias each


def test_known_totals():
    # The same sums evaluated, for the record (and for the final report).
    assert 2080 + 32832 + 36928 + 1180160 == 1252000  # depth visual CNN
    assert 4128 + 32832 + 36928 + 655872 == 729760  # Replica audio CNN
    assert 1632 + 18496 + 36928 + 1278464 == 1335520  # MP3D audio CNN
    assert count_params(shapes_of(make_audio_cnn(65, 26), (1, 65, 26, 2))) == 1335520


def test_cnn_init_matches_soundspaces_layer_init_and_output():
    # kaiming_normal_(w, calculate_gain("relu")) passes sqrt(2) as the leaky slope `a`:
    # std = sqrt(2 / (1 + 2)) / sqrt(fan_in). Zero biases.
    enc = make_visual_cnn()
    x = uniform((3, 128, 128, 1))
    y, v = jax.jit(enc.init_with_output)(key(1), x)
    p = v["params"]
    assert y.shape == (3, 512) and y.dtype == jnp.float32
    assert float(y.min()) >= 0.0 and float(y.max()) > 0.0  # Linear -> ReLU
    for name, fan_in in [("conv0", 64), ("conv1", 512), ("conv2", 576), ("linear", 2304)]:
        w = np.asarray(p[name]["kernel"])
        want = np.sqrt(2.0 / 3.0) / np.sqrt(fan_in)
        assert abs(w.std() / want - 1) < 0.05, (name, w.std(), want)
        assert abs(w.mean()) < 0.1 * want
        assert not np.any(np.asarray(p[name]["bias"]))


# --- im2col == native ----------------------------------------------------------------------------

def test_auto_impl_by_backend():
    expected = "im2col" if jax.default_backend() == "cpu" else "native"
    assert resolve_conv_impl("auto") == expected
    assert resolve_conv_impl("native") == "native"
    with pytest.raises(ValueError):
        resolve_conv_impl("fft")


# Every (kernel, stride) the encoders use, at the sizes they see (width 3 less, to be non-square).
@pytest.mark.parametrize("k, s, cin, hw", [(8, 4, 1, 128), (4, 2, 32, 31), (3, 2, 64, 14),
                                          (3, 1, 64, 6), (5, 2, 2, 65), (9, 2, 32, 31),
                                          (16, 16, 3, 224)])
def test_im2col_conv_matches_native_and_flax(k, s, cin, hw):
    x = normal((2, hw, hw - 3, cin), seed=k)
    w = normal((k, k, cin, 8), seed=s) / np.sqrt(k * k * cin)
    flax_conv = nn.Conv(8, (k, k), strides=(s, s), padding="VALID")
    # The plain k*k-slice form is slow to compile for k = 16 (256 slices); it is the same code
    # path for every (k, s), so checking it on the smaller kernels is enough.
    plain = k < 16
    a, a_plain, b, ref = jax.jit(lambda x, w: (
        im2col_conv(x, w, s),  # space-to-depth where s divides k
        im2col_conv(x, w, s, space_to_depth=False) if plain else None,
        native_conv(x, w, s),
        flax_conv.apply({"params": {"kernel": w, "bias": jnp.zeros(8)}}, x)))(x, w)
    assert a.shape == b.shape == ref.shape
    assert rel_err(a, b) < 1e-5
    if plain:
        assert rel_err(a_plain, b) < 1e-5
    assert rel_err(b, ref) < 1e-5


@pytest.mark.parametrize("maker, shape", [(make_visual_cnn, (2, 128, 128, 4)),
                                          (make_audio_cnn, (2, 65, 26, 2))])
@pytest.mark.parametrize("layouts", [(False, None), (True, False), (False, True)],
                         ids=["nhwc-native_vs_auto-im2col", "cnhw-native_vs_nhwc-im2col", "nhwc-native_vs_cnhw-im2col"])
def test_cnn_im2col_equals_native_values_grads_and_params(maker, shape, layouts):
    # Every conv implementation in either activation layout gives the same values and gradients
    # (None: the default, channel-major for im2col).
    native = dataclasses.replace(maker(shape[1], shape[2], impl="native"), channels_first=layouts[0])
    im2col = dataclasses.replace(maker(shape[1], shape[2], impl="im2col"), channels_first=layouts[1])
    x = uniform(shape, seed=2)
    # Identical parameter trees (names, shapes, dtypes): the impl does not enter the params.
    assert jax.eval_shape(native.init, key(3), x) == jax.eval_shape(im2col.init, key(3), x)
    pn = jax.jit(native.init)(key(3), x)

    def loss(m):
        return lambda p: jnp.sum(m.apply(p, x) ** 2)

    @jax.jit
    def both(p):
        return [jax.value_and_grad(loss(m))(p) for m in (native, im2col)]

    (ln, gn), (li, gi) = both(pn)
    assert rel_err(li, ln) < 1e-5
    yn, yi = jax.jit(lambda p: (native.apply(p, x), im2col.apply(p, x)))(pn)
    assert rel_err(yi, yn) < 1e-5
    for a, b in zip(jax.tree_util.tree_leaves(gi), jax.tree_util.tree_leaves(gn)):
        assert rel_err(a, b) < 1e-4


# --- phase-major chaining: a conv writes its output folded for the next one ------------------------

def _ref_conv_cnhw(x, w, s):
    return jax.lax.conv_general_dilated(x, w, (s, s), "VALID", dimension_numbers=("CNHW", "HWIO", "CNHW"))


def _fold(y, s, hb, wb):
    """Reference fold, written out independently: f32[C,N,H,W] -> f32[C*s*s,N,hb,wb],
    element [(c,p,q),n,u,v] = y[c,n,s*u+p,s*v+q] (numpy, explicit index loops over p, q)."""
    y = np.asarray(y)
    c, n = y.shape[:2]
    out = np.zeros((c, s, s, n, hb, wb), y.dtype)
    for p in range(s):
        for q in range(s):
            out[:, p, q] = y[:, :, p: p + s * hb: s, q: q + s * wb: s]
    return out.reshape(c * s * s, n, hb, wb)


def test_phase_chainable_and_blocks():
    assert phase_chainable(4, 2) and phase_chainable(8, 4)
    assert not phase_chainable(3, 2) and not phase_chainable(3, 1) and not phase_chainable(None, None)
    # visual conv0 output 31x31 feeds conv1 4x4/2 (-> 14): it reads 15 blocks of 2 = rows 0..29.
    assert next_blocks(31, 31, 4, 2) == (15, 15)
    # Replica audio conv0 output 15x16 feeds 4x4/2 (-> 6x7): rows 0..13, columns 0..15.
    assert next_blocks(15, 16, 4, 2) == (7, 8)


# (k, s) of the producing conv, (k2, s2) of the consumer, input size: the visual and Replica audio
# conv0 -> conv1 pairs, and two others (odd sizes, a 2-phase producer with stride 2).
@pytest.mark.parametrize("k, s, k2, s2, hw, cin", [(8, 4, 4, 2, (128, 125), 1), (8, 4, 4, 2, (65, 69), 2),
                                                   (4, 2, 4, 2, (33, 30), 3), (5, 2, 2, 2, (23, 21), 2)])
def test_conv_to_phase_and_from_phase_match_lax_values_and_grads(k, s, k2, s2, hw, cin):
    n, f, f2 = 2, 5, 3
    x = normal((cin, n) + hw, seed=k + s)
    w = normal((k, k, cin, f), seed=1) / np.sqrt(k * k * cin)
    w2 = normal((k2, k2, f, f2), seed=2) / np.sqrt(k2 * k2 * f)
    ho, wo = conv_output_dim(hw[0], k, s), conv_output_dim(hw[1], k, s)
    hb, wb = next_blocks(ho, wo, k2, s2)
    h2, w2_ = conv_output_dim(ho, k2, s2), conv_output_dim(wo, k2, s2)
    ct = normal((f * s2 * s2, n, hb, wb), seed=3)
    ct2 = normal((f2, n, h2, w2_), seed=4)

    @jax.jit
    def run(x, w, w2):
        to = lambda x, w: im2col_conv_to_phase(x, w, s, s2, (hb, wb))  # noqa: E731
        y, (gx, gw) = jax.value_and_grad(lambda x, w: jnp.vdot(to(x, w), ct), (0, 1))(x, w)
        ref_y = _ref_conv_cnhw(x, w, s)
        # The folded output's cotangent, unfolded onto the conv output (rows past s2*hb get 0).
        ct_unf = ct.reshape(f, s2, s2, n, hb, wb).transpose(0, 3, 4, 1, 5, 2).reshape(f, n, hb * s2, wb * s2)
        ct_unf = jnp.pad(ct_unf, ((0, 0), (0, 0), (0, ho - hb * s2), (0, wo - wb * s2)))
        rgx, rgw = jax.grad(lambda x, w: jnp.vdot(_ref_conv_cnhw(x, w, s), ct_unf), (0, 1))(x, w)
        # The consumer on the folded input, against lax on the unfolded one.
        xb = to(x, w)
        from_ = lambda xb, w2: im2col_conv_from_phase(xb, w2, s2, (h2, w2_))  # noqa: E731
        z, (gxb, gw2) = jax.value_and_grad(lambda xb, w2: jnp.vdot(from_(xb, w2), ct2), (0, 1))(xb, w2)
        ref_in = ref_y[:, :, : hb * s2, : wb * s2]
        rz, (rgin, rgw2) = jax.value_and_grad(lambda y, w2: jnp.vdot(_ref_conv_cnhw(y, w2, s2), ct2), (0, 1))(ref_in, w2)
        return to(x, w), ref_y, gx, gw, rgx, rgw, from_(xb, w2), _ref_conv_cnhw(ref_in, w2, s2), gxb, gw2, rgin, rgw2

    yp, ref_y, gx, gw, rgx, rgw, z, rz, gxb, gw2, rgin, rgw2 = run(x, w, w2)
    assert yp.shape == (f * s2 * s2, n, hb, wb)
    assert rel_err(yp, _fold(ref_y, s2, hb, wb)) < 1e-5
    assert rel_err(gx, rgx) < 1e-5 and rel_err(gw, rgw) < 1e-5
    assert z.shape == rz.shape == (f2, n, h2, w2_) and rel_err(z, rz) < 1e-5
    assert rel_err(gxb, _fold(rgin, s2, hb, wb)) < 1e-5 and rel_err(gw2, rgw2) < 1e-5


@pytest.mark.parametrize("hw", [(31, 31), (15, 16)])  # the visual and the Replica audio conv0 outputs
def test_winograd_conv1_of_the_benchmark_matches_lax(hw, experiment):
    """experiments/bench_winograd.py's F(2x2, 2x2) form of the 4x4/2 conv on a folded input (an even
    and an odd output side) gives lax's conv of the unfolded input, and its gradients."""
    wino = experiment("bench_winograd").winograd_conv_from_phase
    cin, n, f = 3, 2, 4
    y = normal((cin, n) + hw, seed=5)
    w = normal((4, 4, cin, f), seed=6) / 8.0
    ho, wo = conv_output_dim(hw[0], 4, 2), conv_output_dim(hw[1], 4, 2)
    hb, wb = next_blocks(hw[0], hw[1], 4, 2)
    yb = jnp.asarray(_fold(y, 2, hb, wb))
    ct = normal((f, n, ho, wo), seed=7)
    z, (gyb, gw) = jax.value_and_grad(lambda yb, w: jnp.vdot(wino(yb, w, 2, (ho, wo)), ct), (0, 1))(yb, w)
    ref_in = y[:, :, : 2 * hb, : 2 * wb]
    rz, (rgy, rgw) = jax.value_and_grad(lambda y, w: jnp.vdot(_ref_conv_cnhw(y, w, 2), ct), (0, 1))(ref_in, w)
    assert wino(yb, w, 2, (ho, wo)).shape == (f, n, ho, wo)
    assert rel_err(wino(yb, w, 2, (ho, wo)), _ref_conv_cnhw(ref_in, w, 2)) < 1e-5 and rel_err(z, rz) < 1e-5
    assert rel_err(gyb, _fold(rgy, 2, hb, wb)) < 1e-5 and rel_err(gw, rgw) < 1e-5


@pytest.mark.parametrize("maker, shape", [(make_visual_cnn, (2, 128, 128, 1)), (make_audio_cnn, (2, 65, 69, 2))])
def test_cnn_phase_chain_equals_native_and_unchained(maker, shape):
    chained = maker(shape[1], shape[2], impl="im2col")
    unchained = dataclasses.replace(chained, phase_chain=False)
    native = maker(shape[1], shape[2], impl="native")
    x = uniform(shape, seed=5)
    assert jax.eval_shape(chained.init, key(3), x) == jax.eval_shape(native.init, key(3), x)
    p = jax.jit(native.init)(key(3), x)

    @jax.jit
    def run(p):
        return [jax.value_and_grad(lambda p, m=m: jnp.sum(m.apply(p, x) ** 2))(p) for m in (chained, unchained, native)]

    (lc, gc), (lu, gu), (ln, gn) = run(p)
    assert rel_err(lc, ln) < 1e-5 and rel_err(lu, ln) < 1e-5
    for a, b, c in zip(*(jax.tree_util.tree_leaves(g) for g in (gc, gu, gn))):
        assert rel_err(a, c) < 1e-4 and rel_err(b, c) < 1e-4
    # Captured intermediates (capture_intermediates, as notebooks/features.ipynb reads them) keep
    # the channel-major f32[C,B,H,W] layout: the encoder runs unchained when it captures.
    y, state = jax.jit(lambda p: chained.apply(p, x, capture_intermediates=True, mutable=["intermediates"]))(p)
    conv0 = state["intermediates"]["conv0"]["__call__"][0]
    h0, w0 = conv_output_dim(shape[1], 8, 4), conv_output_dim(shape[2], 8, 4)
    assert conv0.shape == (32, 2, h0, w0)
    ref0 = jax.jit(lambda p: native_conv(x, p["params"]["conv0"]["kernel"], 4) + p["params"]["conv0"]["bias"])(p)
    assert rel_err(jnp.moveaxis(conv0, 0, -1), ref0) < 1e-5
    assert rel_err(y, jax.jit(native.apply)(p, x)) < 1e-5


def test_phase_chain_default_switches_the_traced_program():
    from fsaavn_jax.models.encoders import phase_chain_default

    enc = make_visual_cnn(impl="im2col")
    x = jnp.zeros((1, 128, 128, 1))
    p = jax.eval_shape(enc.init, key(0), x)
    trace = lambda: str(jax.make_jaxpr(enc.apply)(p, x))  # noqa: E731
    on = trace()
    with phase_chain_default(False):
        off = trace()
    assert off != on and trace() == on  # restored on exit
    assert off == str(jax.make_jaxpr(dataclasses.replace(enc, phase_chain=False).apply)(p, x))


def test_conv2d_any_leading_dims():
    conv = Conv2D(4, 3, 2, impl="im2col")
    x = jnp.ones((2, 3, 9, 9, 1))
    assert jax.eval_shape(conv.init_with_output, key(0), x)[0].shape == (2, 3, 4, 4, 4)


def test_visual_input_modalities():
    rgb = jnp.full((2, 4, 4, 3), 255, jnp.uint8)
    depth = jnp.full((2, 4, 4, 1), 0.5)
    obs = {"rgb": rgb, "depth": depth, "spectrogram": jnp.zeros((2, 65, 69, 2))}
    assert visual_input(obs, "depth").shape[-1] == 1
    assert float(visual_input(obs, "rgb").max()) == 1.0  # rgb / 255
    rgbd = visual_input(obs, "rgbd")
    assert rgbd.shape[-1] == 4  # SoundSpaces order: rgb channels first, then depth
    np.testing.assert_allclose(rgbd[..., :3], 1.0)
    np.testing.assert_allclose(rgbd[..., 3], 0.5)
    assert visual_input(obs, "blind") is None


# --- ViT-tiny ------------------------------------------------------------------------------------

def test_vit_param_count_by_hand():
    p = shapes_of(ViTEncoder(), (1, 128, 128, 1))
    # patch embed 16*16*1*192 + 192 = 49344; cls 192; pos 197*192 = 37824
    # block: LN 384 + qkv 3*(192*192+192) = 111168 + proj 192*192+192 = 37056 + LN 384
    #        + fc1 192*768+768 = 148224 + fc2 768*192+192 = 147648  -> 444864; x12 = 5338368
    # final LN 384; head 192*512+512 = 98816
    expected = 49344 + 192 + 37824 + 12 * 444864 + 384 + 98816
    assert expected == 5524928 == vit_param_count(1)
    assert count_params(p) == expected
    # timm's vit_tiny_patch16_224 (3 channels, 1000-class head) is 5,717,416 parameters.
    assert vit_param_count(3, out_features=1000) == 5717416
    # layers: embedding, cls, pos, 12 x (LN, q, k, v, out, LN, fc1, fc2), final LN, head
    assert count_layers(p) == 1 + 1 + 1 + 12 * 8 + 1 + 1
    assert p["Transformer"]["encoderblock_0"]["MultiHeadDotProductAttention_1"]["query"][
        "kernel"].shape == (192, 3, 64)


def test_vit_forward_shape_batch1():
    vit = ViTEncoder()
    x = uniform((1, 65, 69, 2))  # a spectrogram, resized to 224
    y, _ = jax.jit(vit.init_with_output)(key(1), x)
    assert y.shape == (1, 512) and bool(jnp.all(jnp.isfinite(y)))


def _tiny_vit(**kw):
    return ViTEncoder(image_size=32, patch_size=16, width=24, depth=2, num_heads=3, mlp_dim=48, **kw)


def test_vit_npz_loading(tmp_path):
    # A file in vit_jax naming with an RGB patch kernel, loaded into a 1-channel (depth) encoder.
    src = _tiny_vit()
    ps = jax.jit(src.init)(key(0), jnp.zeros((1, 32, 32, 3)))["params"]
    flat = {k: np.asarray(v) for k, v in flatten_dict(ps, sep="/").items() if not k.startswith("head/")}
    flat["pre_logits_unused"] = np.zeros(3)  # extra keys in a checkpoint are ignored
    path = tmp_path / "vit_tiny.npz"
    np.savez(path, **flat)

    dst = _tiny_vit(normalize=True)
    pd = jax.jit(dst.init)(key(1), jnp.zeros((1, 32, 32, 1)))["params"]
    loaded = load_vit_npz(path, pd)
    fl = flatten_dict(loaded, sep="/")
    np.testing.assert_array_equal(fl["embedding/kernel"], flat["embedding/kernel"].sum(2, keepdims=True))
    np.testing.assert_array_equal(fl["Transformer/encoderblock_1/MlpBlock_3/Dense_0/kernel"],
                                  flat["Transformer/encoderblock_1/MlpBlock_3/Dense_0/kernel"])
    np.testing.assert_array_equal(fl["head/kernel"], pd["head"]["kernel"])  # head stays fresh
    # Grey input through the adapted kernel == RGB copies through the original (no normalize).
    grey = uniform((1, 32, 32, 1), seed=2)
    y1 = jax.jit(_tiny_vit().apply)({"params": {**loaded, "head": ps["head"]}}, grey)
    y3 = jax.jit(src.apply)({"params": ps}, jnp.repeat(grey, 3, -1))
    assert rel_err(y1, y3) < 1e-5

    bad = tmp_path / "bad.npz"
    np.savez(bad, cls=np.zeros((1, 1, 24)))
    with pytest.raises(ValueError, match="not a ViT"):
        load_vit_npz(bad, pd)


def test_vit_missing_file_says_no_download(tmp_path):
    with pytest.raises(FileNotFoundError, match="no network download"):
        load_vit_npz(tmp_path / "absent.npz", {})


def test_adapt_patch_kernel():
    k = np.random.default_rng(0).normal(size=(2, 2, 3, 5))
    assert adapt_patch_kernel(k, 3) is k
    np.testing.assert_allclose(adapt_patch_kernel(k, 1), k.sum(2, keepdims=True))
    k4 = adapt_patch_kernel(k, 4)
    assert k4.shape == (2, 2, 4, 5)
    np.testing.assert_allclose(k4[:, :, 3], k[:, :, 0] * 0.75)


# --- Capsule ---------------------------------------------------------------------------------------

def test_capsule_param_count_and_shape():
    enc = CapsuleEncoder()
    p = shapes_of(enc, (1, 65, 26, 2))
    # stem 8*8*2*32+32 = 4128; primary 9*9*32*64+64 = 165952;
    # 1152 primary capsules (12*12 positions x 8 types; 128 -> 31 -> 12) x 16 out caps x (16x8) W
    #   = 2359296; linear 16*16*512+512 = 131584
    expected = 4128 + 165952 + 1152 * 16 * 16 * 8 + 131584
    assert expected == 2660960 == capsule_param_count(2)
    assert count_params(p) == expected
    assert count_layers(p) == 4  # stem, primary, routing transforms W, linear
    x = uniform((2, 128, 128, 1))
    y, _ = jax.jit(enc.init_with_output)(key(1), x)
    assert y.shape == (2, 512) and bool(jnp.all(jnp.isfinite(y))) and float(y.min()) >= 0


def test_capsule_size_sets_the_primary_grid_and_its_parameters():
    """``image_size`` 64 (the cpu protocol's, its own view size): 64 -> 15 -> 4, so 4*4*8 = 128
    primary capsules and W f32[128,16,16,8]; every other layer keeps its shape. 40 is the smallest
    size whose stem output (9 x 9) holds one primary window."""
    from fsaavn_jax.models.capsule import min_capsule_size

    p = shapes_of(CapsuleEncoder(image_size=64), (1, 65, 69, 1))
    assert p["W"].shape == (128, 16, 16, 8)
    assert count_params(p) == (8 * 8 * 32 + 32) + (9 * 9 * 32 * 64 + 64) + 128 * 16 * 16 * 8 + 131584
    assert count_params(p) == capsule_param_count(1, image_size=64)
    assert min_capsule_size() == 40 and conv_output_dim(40, 8, 4) == 9 and conv_output_dim(39, 8, 4) == 8
    y = jax.jit(CapsuleEncoder(image_size=40).init_with_output)(key(0), uniform((2, 65, 69, 1)))[0]
    assert y.shape == (2, 512) and bool(jnp.all(jnp.isfinite(y)))


def test_vit_size_sets_the_token_count_and_only_the_position_embedding():
    """``image_size`` 64 (``--vit-size``, the cpu protocol's): 4 x 4 = 16 patches + the class token,
    so the position embedding is f32[1,17,192]; every other parameter keeps its ViT-Ti/16 shape."""
    from flax.traverse_util import flatten_dict

    from fsaavn_jax.models.vit import ViTEncoder, vit_param_count

    small = flatten_dict(shapes_of(ViTEncoder(image_size=64), (1, 65, 69, 1)))
    paper = flatten_dict(shapes_of(ViTEncoder(), (1, 65, 69, 1)))
    pos = ("Transformer", "posembed_input", "pos_embedding")
    assert small[pos].shape == (1, 17, 192) and paper[pos].shape == (1, 197, 192)
    assert {k: v.shape for k, v in small.items() if k != pos} == {k: v.shape for k, v in paper.items() if k != pos}
    assert count_params(small) == count_params(paper) - 180 * 192 == vit_param_count(1, image_size=64)
    y = jax.jit(ViTEncoder(image_size=64, depth=2).init_with_output)(key(0), uniform((2, 65, 69, 1)))[0]
    assert y.shape == (2, 512) and bool(jnp.all(jnp.isfinite(y)))


def test_squash_norm_below_one():
    u = normal((8,))
    s = (u / jnp.linalg.norm(u)) * jnp.linspace(0.1, 10.0, 10)[:, None]
    n = jnp.linalg.norm(squash(s), axis=-1)
    n2 = (s ** 2).sum(-1)
    np.testing.assert_allclose(n, n2 / (1 + n2), rtol=1e-5)  # |v| = |s|^2 / (1 + |s|^2)
    assert bool(jnp.all(n < 1)) and bool(jnp.all(jnp.diff(n) > 0))


def test_dynamic_routing_matches_reference_loop():
    from fsaavn_jax.models.capsule import dynamic_routing

    u_hat = normal((2, 5, 3, 4), seed=3)
    un = np.asarray(u_hat, np.float64)
    sq = lambda s: s * ((s ** 2).sum(-1, keepdims=True) / (1 + (s ** 2).sum(-1, keepdims=True))
                        / np.sqrt((s ** 2).sum(-1, keepdims=True)))  # noqa: E731
    b = np.zeros((2, 5, 3))
    for it in range(3):  # Sabour et al. Procedure 1
        c = np.exp(b) / np.exp(b).sum(-1, keepdims=True)
        v = sq(np.einsum("bio,biod->bod", c, un))
        b = b + np.einsum("biod,bod->bio", un, v)
    np.testing.assert_allclose(dynamic_routing(u_hat, 3), v, rtol=1e-5, atol=1e-6)
