"""--precision bf16 (models/precision.py): bf16 operands with f32 accumulation in the forward and
backward products, f32 parameters and results; f32 unchanged."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from fsaavn_jax.models.policy import PolicyConfig, init_policy, make_policy
from fsaavn_jax.models.precision import Dense, conv, matmul

BF16 = jnp.bfloat16


def _rounded(x):
    """x rounded to bf16 and back: what a bf16 operand holds."""
    return np.asarray(jnp.asarray(x).astype(BF16).astype(jnp.float32), np.float64)


def _products(jaxpr) -> list:
    """Every dot_general / conv_general_dilated equation of a jaxpr, nested jaxprs included."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("dot_general", "conv_general_dilated"):
            out.append(eqn)
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    out += _products(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    out += _products(sub)
    return out


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.fixture
def operands():
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((3, 5, 96)), jnp.float32)
    b = jnp.asarray(rng.standard_normal((96, 40)), jnp.float32)
    g = jnp.asarray(rng.standard_normal((3, 5, 40)), jnp.float32)
    return a, b, g


def test_bf16_matmul_is_the_product_of_rounded_operands(operands):
    a, b, g = operands
    y, vjp = jax.vjp(lambda x, w: matmul(x, w, "bf16"), a, b)
    assert y.dtype == jnp.float32 and y.shape == (3, 5, 40)
    # The forward: bf16 operands, products exact in f32, sums in f32 (independently, in float64).
    want = _rounded(a) @ _rounded(b)
    assert np.max(np.abs(np.asarray(y) - want)) < 1e-4 * np.max(np.abs(want))
    # The backward: the cotangent rounded once, each gradient a product of bf16 operands
    # rounded to bf16 (about 3 significant digits) and returned as f32.
    da, db = vjp(g)
    assert da.dtype == db.dtype == jnp.float32
    want_da = _rounded(g) @ _rounded(b).T
    want_db = _rounded(a).reshape(-1, 96).T @ _rounded(g).reshape(-1, 40)
    assert _rel(da, want_da) < 8e-3 and _rel(db, want_db) < 8e-3
    # and it differs from f32 by bf16's rounding, no more
    assert 1e-4 < _rel(y, a @ b) < 2e-2


def test_bf16_programs_multiply_bf16_operands_forward_and_backward(operands):
    a, b, _ = operands
    k = jnp.ones((3, 3, 2, 4), jnp.float32)
    x = jnp.ones((2, 9, 9, 2), jnp.float32)

    def loss(a, b, k, x):
        y = conv(x, k, (2, 2), ("NHWC", "HWIO", "NHWC"), "bf16")
        return jnp.sum(matmul(a, b, "bf16") ** 2) + jnp.sum(jnp.tanh(y))

    jaxpr = jax.make_jaxpr(jax.grad(loss, argnums=(0, 1, 2, 3)))(a, b, k, x).jaxpr
    products = _products(jaxpr)
    kinds = sorted(e.primitive.name for e in products)
    # forward + 2 backward products of each op
    assert kinds == ["conv_general_dilated"] * 3 + ["dot_general"] * 3, kinds
    for e in products:
        assert all(v.aval.dtype == BF16 for v in e.invars), e
    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(a, b, k, x)
    assert all(gr.dtype == jnp.float32 for gr in grads)
    # f32 stays f32 throughout
    f32 = jax.make_jaxpr(jax.grad(lambda a, b: jnp.sum(matmul(a, b) ** 2), argnums=(0, 1)))(a, b).jaxpr
    assert all(v.aval.dtype == jnp.float32 for e in _products(f32) for v in e.invars)


def test_bf16_conv_matches_lax_conv_of_rounded_operands():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.standard_normal((2, 17, 19, 3)), jnp.float32)
    k = jnp.asarray(rng.standard_normal((4, 4, 3, 8)), jnp.float32)
    dn = ("NHWC", "HWIO", "NHWC")
    y = conv(x, k, (2, 2), dn, "bf16")
    want = lax.conv_general_dilated(jnp.asarray(_rounded(x), jnp.float32), jnp.asarray(_rounded(k), jnp.float32),
                                    (2, 2), "VALID", dimension_numbers=dn, precision=lax.Precision.HIGHEST)
    assert y.dtype == jnp.float32 and y.shape == want.shape
    assert _rel(y, want) < 1e-5
    gk = jax.grad(lambda k: jnp.sum(jnp.sin(conv(x, k, (2, 2), dn, "bf16"))))(k)
    gk32 = jax.grad(lambda k: jnp.sum(jnp.sin(conv(x, k, (2, 2), dn))))(k)
    assert gk.dtype == jnp.float32 and _rel(gk, gk32) < 3e-2


def test_dense_f32_is_flax_dense():
    x = jnp.asarray(np.random.default_rng(2).standard_normal((4, 7, 33)), jnp.float32)
    init = nn.initializers.normal(0.3)
    ours, theirs = Dense(12, kernel_init=init, bias_init=init), nn.Dense(12, kernel_init=init, bias_init=init)
    vo, vt = ours.init(jax.random.key(3), x), theirs.init(jax.random.key(3), x)
    assert jax.tree_util.tree_all(jax.tree_util.tree_map(lambda a, b: bool(jnp.array_equal(a, b)), vo, vt))
    assert jnp.array_equal(ours.apply(vo, x), theirs.apply(vt, x))


def test_bf16_policy_has_the_f32_parameters_and_close_outputs():
    # im2col, the CPU's convs (phase-chained conv0 -> conv1); the native conv's bf16 form is
    # checked on its own above.
    kw = dict(visual_shape=(64, 64), hidden_size=64, conv_impl="im2col")
    p32, p16 = make_policy(**kw), make_policy(precision="bf16", **kw)
    shapes = [jax.eval_shape(lambda k, p=p: init_policy(p, k, 3), jax.random.key(0)) for p in (p32, p16)]
    assert jax.tree_util.tree_structure(shapes[0]) == jax.tree_util.tree_structure(shapes[1])
    assert jax.tree_util.tree_leaves(shapes[0]) == jax.tree_util.tree_leaves(shapes[1])  # shapes, f32
    v = jax.jit(lambda k: init_policy(p32, k, 3))(jax.random.key(0))
    rng = np.random.default_rng(4)
    t, b = 5, 3
    obs = {"depth": jnp.asarray(rng.uniform(0, 1, (t, b, 64, 64, 1)), jnp.float32),
           "spectrogram": jnp.asarray(rng.standard_normal((t, b, 65, 69, 2)), jnp.float32)}
    done = jnp.zeros((t, b), bool).at[2, 1].set(True)
    h0 = p32.initialize_carry(b, 64)

    def loss(params, policy):
        _, logits, value = policy.apply({"params": params}, h0, (obs, done))
        return jnp.sum(jax.nn.log_softmax(logits)[..., 1]) + jnp.sum(value ** 2), (logits, value)

    grad = jax.jit(jax.value_and_grad(loss, has_aux=True), static_argnums=1)
    (l32, (lg32, val32)), g32 = grad(v["params"], p32)
    (l16, (lg16, val16)), g16 = grad(v["params"], p16)
    assert lg16.dtype == val16.dtype == jnp.float32
    assert _rel(val16, val32) < 5e-2 and not jnp.array_equal(val16, val32)
    flat32 = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g32)])
    flat16 = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(g16)])
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(g16))
    cos = flat16 @ flat32 / (np.linalg.norm(flat16) * np.linalg.norm(flat32))
    assert cos > 0.99, cos


def test_bf16_is_for_the_cnn_encoders():
    assert PolicyConfig(precision="bf16").name.endswith("+bf16")
    assert "+bf16" not in PolicyConfig().name
    with pytest.raises(ValueError, match="CNN encoders only"):
        PolicyConfig(encoder="vit-v", fusion="concat", precision="bf16")
    with pytest.raises(ValueError, match="precision must be one of"):
        PolicyConfig(precision="f16")
