"""PPO: GAE against a direct computation, recurrent replay, determinism, vmapped seeds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax.envs import AVNavEnv, EnvConfig
from fsaavn_jax.models.policy import ActorCritic
from fsaavn_jax.ppo import Hyperparams, PPOConfig, gae, linear_schedule, make_train, policy_config_for
from fsaavn_jax.scenes import SceneBank, from_ascii

ROOM = """
#######
#.....#
#.#...#
#.....#
#######
"""


@pytest.fixture(scope="module")
def tiny_parts():
    """(env, params, policy): a blind policy on a small room; the whole PPO update compiles in seconds."""
    scene = from_ascii(ROOM, grid_size=1.0, image_size=4, sample_rate=16000)
    env = AVNavEnv(SceneBank.stack([scene]), EnvConfig(modality="blind", reward="soundspaces"))
    params = env.default_params.replace(max_steps=12)  # several episode boundaries per rollout
    return env, params, ActorCritic(policy_config_for(env, hidden_size=16))


@pytest.fixture(scope="module")
def tiny(tiny_parts):
    ppo = PPOConfig(num_envs=4, num_steps=24, num_updates=3, num_minibatches=2)
    return make_train(ppo, *tiny_parts)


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


def test_initial_state_has_the_types_of_a_restored_checkpoint(tiny):
    """A checkpoint restores strongly typed arrays; a weakly typed leaf in the fresh state would
    make a resumed run trace and compile a second chunk program."""
    state = jax.eval_shape(tiny.init, jax.random.PRNGKey(0))
    weak = [jax.tree_util.keystr(p) for p, x in jax.tree_util.tree_leaves_with_path(state) if x.weak_type]
    assert not weak, weak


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


def test_linear_decay_is_soundspaces_schedule_by_hand():
    """SoundSpaces' use_linear_lr_decay / use_linear_clip_decay over N = 4 updates, lr 2.5e-4, clip 0.1:
    the clip is 0.1 (1 - k/4); the LambdaLR is stepped before each update's optimizer steps, so
    update k runs at 2.5e-4 (1 - (k+1)/4), the last at 0."""
    hp = Hyperparams(**{n: jnp.float32(v) for n, v in dict(lr=2.5e-4, ent_coef=0.02, vf_coef=0.5, clip_eps=0.1,
                                                             gamma=0.99, gae_lambda=0.95, p_move=0.3,
                                                             distance_reward_scale=1.0).items()})
    both = PPOConfig(num_updates=4, anneal_lr=True, anneal_clip=True)
    want_lr = [1.875e-4, 1.25e-4, 0.625e-4, 0.0]
    want_clip = [0.1, 0.075, 0.05, 0.025]
    for k in range(4):
        lr, clip = linear_schedule(both, hp, jnp.int32(k))
        np.testing.assert_allclose([float(lr), float(clip)], [want_lr[k], want_clip[k]], rtol=1e-6, atol=0)
    assert float(linear_schedule(both, hp, 3)[0]) == 0.0
    lr, clip = linear_schedule(PPOConfig(num_updates=4), hp, jnp.int32(2))  # off (Table 4): constant
    assert (float(lr), float(clip)) == (float(hp.lr), float(hp.clip_eps))
    only_clip = linear_schedule(PPOConfig(num_updates=4, anneal_clip=True), hp, jnp.int32(2))
    assert float(only_clip[0]) == float(hp.lr) and float(only_clip[1]) == pytest.approx(0.05, rel=1e-6)


def test_annealed_update_k_is_the_constant_update_at_the_scheduled_values(tiny_parts):
    """The compiled update uses the schedule: update k = 1 of 4 with both decays gives the parameters of
    the undecayed update at lr (1 - 2/4) and clip (1 - 1/4) from the same state; the last update
    (k = 3, lr 0) leaves the parameters exactly as they were."""
    base = dict(num_envs=4, num_steps=24, num_updates=4, num_minibatches=2)
    decayed = make_train(PPOConfig(**base, anneal_lr=True, anneal_clip=True), *tiny_parts)
    constant = make_train(PPOConfig(**base), *tiny_parts)
    runner = jax.jit(decayed.init)(jax.random.PRNGKey(3)).replace(update=jnp.int32(1))
    hp = runner.hparams
    scheduled = runner.replace(hparams=hp.replace(lr=hp.lr * 0.5, clip_eps=hp.clip_eps * 0.75))
    params = lambda r: jax.tree_util.tree_leaves(r.train_state.params)  # noqa: E731
    a, _ = jax.jit(decayed.update)(runner)
    b, _ = jax.jit(constant.update)(scheduled)
    c, _ = jax.jit(constant.update)(runner)  # the undecayed values: a different step
    for x, y in zip(params(a), params(b)):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-9)
    assert max(float(jnp.abs(x - y).max()) for x, y in zip(params(a), params(c))) > 1e-6
    last, _ = jax.jit(decayed.update)(runner.replace(update=jnp.int32(3)))
    for x, y in zip(params(last), params(runner)):
        np.testing.assert_array_equal(x, y)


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
