"""PPO: GAE against a direct computation, recurrent replay, determinism, vmapped seeds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax.envs import AVNavEnv, EnvConfig
from fsaavn_jax.models.policy import ActorCritic
from fsaavn_jax.ppo import PPOConfig, gae, make_train, policy_config_for
from fsaavn_jax.scenes import SceneBank, from_ascii

ROOM = """
#######
#.....#
#.#...#
#.....#
#######
"""


@pytest.fixture(scope="module")
def tiny():
    """A blind policy on a small room: the whole PPO update compiles in seconds."""
    scene = from_ascii(ROOM, grid_size=1.0, image_size=4, sample_rate=16000)
    env = AVNavEnv(SceneBank.stack([scene]), EnvConfig(modality="blind", reward="soundspaces"))
    params = env.default_params.replace(max_steps=12)  # several episode boundaries per rollout
    policy = ActorCritic(policy_config_for(env, hidden_size=16))
    ppo = PPOConfig(num_envs=4, num_steps=24, num_updates=3, num_minibatches=2)
    return make_train(ppo, env, params, policy)


def test_gae_matches_direct_sum():
    rng = np.random.default_rng(0)
    t, e, gamma, lam = 7, 3, 0.9, 0.8
    r, v = rng.normal(size=(t, e)), rng.normal(size=(t, e))
    d = rng.random((t, e)) < 0.3
    last = rng.normal(size=e)
    adv, ret = gae(jnp.asarray(r), jnp.asarray(v), jnp.asarray(d), jnp.asarray(last), gamma, lam)
    # Direct definition: A_t = sum_k (gamma*lam)^k delta_{t+k}, stopping after a done.
    v_next = np.concatenate([v[1:], last[None]])
    delta = r + gamma * v_next * (1 - d) - v
    want = np.zeros((t, e))
    for j in range(e):
        for i in range(t):
            acc, w = 0.0, 1.0
            for k in range(i, t):
                acc += w * delta[k, j]
                if d[k, j]:
                    break
                w *= gamma * lam
            want[i, j] = acc
    np.testing.assert_allclose(adv, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ret, want + v, rtol=1e-5, atol=1e-6)


def test_replaying_the_rollout_reproduces_its_logits_and_values(tiny):
    runner = jax.jit(tiny.init)(jax.random.PRNGKey(0))
    *_, traj = jax.jit(tiny.rollout)(runner)
    assert traj.first[1:].any(), "the rollout should cross episode boundaries"
    _, logits, value = tiny.policy.apply(
        {"params": runner.train_state.params}, runner.hidden, (traj.obs, traj.first)
    )
    logp = jnp.take_along_axis(jax.nn.log_softmax(logits), traj.action[..., None], -1)[..., 0]
    np.testing.assert_allclose(value, traj.value, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(logp, traj.log_prob, rtol=1e-5, atol=1e-5)
    # Without the resets the replay differs: the flags matter.
    _, _, value_noreset = tiny.policy.apply(
        {"params": runner.train_state.params}, runner.hidden, (traj.obs, jnp.zeros_like(traj.first))
    )
    assert not np.allclose(value_noreset, traj.value, atol=1e-5)


def test_encoder_chunk_must_divide_the_minibatch():
    PPOConfig(num_envs=4, num_steps=24, num_minibatches=2, encoder_chunk=12)  # 2 envs x 24 steps
    with pytest.raises(ValueError, match="encoder_chunk"):
        PPOConfig(num_envs=4, num_steps=24, num_minibatches=2, encoder_chunk=10)


def test_minibatches_must_hold_whole_environments():
    with pytest.raises(ValueError, match="divisible"):
        PPOConfig(num_envs=5, num_minibatches=2)


def test_determinism_and_vmapped_seeds_and_hyperparameters_equal_separate_runs(tiny):
    from fsaavn_jax.ppo import Hyperparams, stack_hparams

    base = Hyperparams.from_config(PPOConfig(num_envs=4, num_steps=24, num_updates=3), tiny.env.default_params)
    other = base.replace(lr=jnp.float32(1e-3), p_move=jnp.float32(0.9), ent_coef=jnp.float32(0.1))
    keys = [jax.random.PRNGKey(1), jax.random.PRNGKey(2)]
    train = jax.jit(tiny.train)  # seeds and hyper-parameters are data: one compilation serves all
    first, _ = train(keys[0], base)
    again, metrics = train(keys[0], base)
    for x, y in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(x, y)  # the same seed gives the same result
    assert int(first.update) == 3 and np.all(np.isfinite(metrics["total_loss"]))
    second, _ = train(keys[1], other)
    singles = [first, second]
    swept, _ = jax.jit(jax.vmap(tiny.train))(jnp.stack(keys), stack_hparams([base, other]))
    for i, single in enumerate(singles):
        # The same episodes were played (discrete state identical) ...
        np.testing.assert_array_equal(swept.env_state.agent_node[i], single.env_state.agent_node)
        np.testing.assert_array_equal(swept.env_state.target_node[i], single.env_state.target_node)
        # ... and the training moved the parameters the same way, up to float reordering under
        # vmap (which Adam's g/sqrt(v) amplifies in single entries with near-zero gradients): the
        # global norm of the difference of the two updates is under 1% of the update's norm.
        start = jax.tree_util.tree_leaves(jax.jit(tiny.init)(keys[i]).train_state.params)
        d_single = np.concatenate([(x - x0).ravel() for x, x0 in zip(
            jax.tree_util.tree_leaves(single.train_state.params), start)])
        d_swept = np.concatenate([(z[i] - x0).ravel() for z, x0 in zip(
            jax.tree_util.tree_leaves(swept.train_state.params), start)])
        assert np.linalg.norm(d_single) > 0
        assert np.linalg.norm(d_swept - d_single) < 1e-2 * np.linalg.norm(d_single)
    # The two variants really differ.
    a, b = (jax.tree_util.tree_leaves(s.train_state.params)[0] for s in singles)
    assert not np.allclose(a, b)


def test_adam_split_equals_optax_adam():
    import optax

    from fsaavn_jax.ppo import make_train  # noqa: F401  (the split is what make_train uses)

    rng = np.random.default_rng(0)
    params = {"w": jnp.asarray(rng.normal(size=(3, 2)), jnp.float32)}
    ref, split = optax.adam(3e-4, eps=1e-5), optax.scale_by_adam(eps=1e-5)
    s_ref, s_split = ref.init(params), split.init(params)
    p_ref = p_split = params
    for _ in range(3):
        g = {"w": jnp.asarray(rng.normal(size=(3, 2)), jnp.float32)}
        u, s_ref = ref.update(g, s_ref, p_ref)
        p_ref = optax.apply_updates(p_ref, u)
        u, s_split = split.update(g, s_split, p_split)
        p_split = optax.apply_updates(p_split, jax.tree_util.tree_map(lambda x: -3e-4 * x, u))
    np.testing.assert_allclose(p_split["w"], p_ref["w"], rtol=1e-6)


@pytest.mark.slow  # about a minute and a half on 2 cores; run by experiments/run_slow_tests.sh
def test_sharded_training_equals_unsharded():
    """Two host CPU devices (a subprocess: the device count is fixed when jax starts)."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent('''
        import os
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        import jax, numpy as np
        from fsaavn_jax.envs import AVNavEnv, EnvConfig
        from fsaavn_jax.models.policy import ActorCritic
        from fsaavn_jax.ppo import PPOConfig, make_train, policy_config_for, shard_runner
        from fsaavn_jax.scenes import SceneBank, from_ascii
        assert jax.device_count() == 2
        scene = from_ascii("#######\\n#.....#\\n#.#...#\\n#.....#\\n#######", grid_size=1.0, image_size=4,
                           sample_rate=16000)
        env = AVNavEnv(SceneBank.stack([scene]), EnvConfig(modality="blind", reward="soundspaces"))
        params = env.default_params.replace(max_steps=12)
        policy = ActorCritic(policy_config_for(env, hidden_size=16))
        tr = make_train(PPOConfig(num_envs=4, num_steps=24, num_updates=3), env, params, policy)
        r0 = jax.jit(tr.init)(jax.random.PRNGKey(0))
        a, _ = tr.chunk(r0, 3)
        b, _ = tr.chunk(shard_runner(r0), 3)
        assert len(b.hidden.sharding.device_set) == 2
        assert np.array_equal(a.env_state.agent_node, b.env_state.agent_node)
        for x, y in zip(jax.tree_util.tree_leaves(a.train_state.params), jax.tree_util.tree_leaves(b.train_state.params)):
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-4, atol=1e-6)
        print("SHARDED-OK")
    ''')
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert "SHARDED-OK" in out.stdout, out.stderr[-3000:]
