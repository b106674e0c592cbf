"""PPO with a recurrent actor-critic, the environment and the update compiled as one program.

PureJaxRL style: ``make_train(config)`` returns pure functions; ``trainer.train(key)`` runs the whole
algorithm (``config.num_updates`` updates) inside one ``jax.jit``, and ``trainer.chunk`` runs K
updates at a time for the host loop of ``train.py`` (progress bar, logs, checkpoints). The
hyper-parameters a sweep may vary (``Hyperparams``: learning rate, entropy and value
coefficients, clip range, gamma, lambda, p_move, distance reward scale, and the branch of a
fusion-switch policy) are data in the runner state, so ``jax.vmap(trainer.train)(keys,
stack_hparams([...]))`` trains seeds and variants in one program (``fsaavn_jax.sweep``).

One update (paper Algorithm 1, hyper-parameters of Table 4):

1. **Rollout**: ``num_steps`` (150) steps of ``num_envs`` vmapped environments in ``lax.scan``. The
   policy sees (obs_t, first_t), where ``first_t`` marks obs_t as the first observation of an
   episode, so the GRU state is zeroed before step t (the env auto-resets).
2. **GAE** (gamma 0.99, lambda 0.95) with ``done_t``, the flag that the episode ended with the
   action of step t, masking the bootstrap. Truncation at 500 steps is treated as termination, as
   in SoundSpaces' PPO.
3. **PPO epochs** (4): minibatches of whole environment sequences, replayed from the rollout's
   initial GRU state with the stored ``first`` flags, so the replayed logits and values equal the
   rollout's before the first gradient step. Clipped surrogate (0.1), clipped value loss
   (coefficient 0.5), per-minibatch advantage normalisation, entropy bonus 0.02, Adam 2.5e-4
   (eps 1e-5) after global-norm clipping at 0.5. Linear learning-rate and clip decay
   (``anneal_lr``/``anneal_clip``, SoundSpaces' ``use_linear_lr_decay``/``use_linear_clip_decay``,
   schedule in :func:`linear_schedule`) are available: off in Table 4, on for the waypoint
   baselines (``agents.LINEAR_DECAY``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from flax.training.train_state import TrainState

from fsaavn_jax.envs import MEASUREMENTS, AVNavEnv, EnvState
from fsaavn_jax.models.policy import ActorCritic, PolicyConfig, apply_in_chunks, init_policy


def _flag(default, help: str, preset: bool = False):
    """A ``PPOConfig`` field that is also a ``python -m fsaavn_jax.train`` flag (``runs.TrainConfig``):
    its default and its help are the flag's; with ``preset`` the flag's default is ``None``, "the
    preset decides" (``runs.PRESETS``)."""
    return dataclasses.field(default=default, metadata={"help": help, "preset": preset})


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters (Table 4 of the paper by default).

    The owner of the PPO fields: every field with a ``help`` is a flag of the trainer with this
    default and help (``FLAGS``; ``runs.TrainConfig`` declares where each sits among the flags
    and ``runs.ppo_config`` reads them back), and ``Hyperparams.from_config`` reads the traced
    ones from here.
    """

    num_envs: int = _flag(5, "parallel environments (paper: 5 replica, 10 mp3d)", preset=True)
    num_steps: int = _flag(150, "rollout length per update (paper: 150)", preset=True)
    num_updates: int = _flag(40_000, "PPO updates (paper: 40,000 replica, 60,000 mp3d)", preset=True)
    update_epochs: int = _flag(4, "PPO epochs per update")
    num_minibatches: int = _flag(1, "minibatches per epoch (whole environment sequences)")
    gamma: float = _flag(0.99, "discount")
    gae_lambda: float = _flag(0.95, "GAE lambda (the paper's tau)")
    clip_eps: float = _flag(0.1, "PPO clip range")
    vf_coef: float = _flag(0.5, "value loss coefficient")
    ent_coef: float = _flag(0.02, "entropy coefficient")
    lr: float = _flag(2.5e-4, "Adam learning rate (paper: 2.5e-4)", preset=True)
    adam_eps: float = 1e-5  # not a flag
    max_grad_norm: float = _flag(0.5, "global gradient-norm clip")
    # preset=True: the trainer flag defaults to None and runs.resolve fills in the agent's value
    # (agents.LINEAR_DECAY: off for FSAAVN as in Table 4, on for AV-WaN and CMHM as their train yamls).
    anneal_lr: bool = _flag(False, "linear learning-rate decay to 0 over the updates (SoundSpaces' use_linear_lr_decay; "
                            "default: off for fsaavn as in Table 4, on for avwan and cmhm as their train yamls)",
                            preset=True)
    anneal_clip: bool = _flag(False, "linear clip decay to 0 over the updates (SoundSpaces' use_linear_clip_decay; "
                              "default: off for fsaavn as in Table 4, on for avwan and cmhm as their train yamls)",
                              preset=True)
    # Not a hyper-parameter: the PPO loss runs the encoders over chunks of this many samples,
    # recomputing their activations in the backward pass (0: all at once). Same values, less
    # memory, one more forward pass of the encoders (models.policy.apply_in_chunks).
    encoder_chunk: int = _flag(0, "run the encoders of the PPO loss over chunks of this many samples, recomputing "
                               "their activations in the backward pass: less memory (e.g. for ViT encoders), one "
                               "more forward pass; 0: the whole minibatch at once")

    def __post_init__(self):
        if self.encoder_chunk and (self.num_envs // self.num_minibatches * self.num_steps) % self.encoder_chunk:
            raise ValueError(f"encoder_chunk ({self.encoder_chunk}) must divide a minibatch's "
                             f"{self.num_steps} x {self.num_envs // self.num_minibatches} samples")
        if self.num_envs % self.num_minibatches:
            raise ValueError(
                f"num_envs ({self.num_envs}) must be divisible by num_minibatches ({self.num_minibatches}): "
                "minibatches hold whole environment sequences"
            )


# The PPOConfig fields that are trainer flags, in PPOConfig's order.
FLAGS = tuple(f.name for f in dataclasses.fields(PPOConfig) if "help" in f.metadata)


@struct.dataclass
class Hyperparams:
    """The hyper-parameters that a sweep may vary inside one program (f32[], ``fusion_index`` i32[]).

    They are data in ``RunnerState``, not constants of the compiled program, so ``jax.vmap`` over a
    batch of them trains several variants at once (``fsaavn_jax.sweep``). Everything that changes
    shapes (network width, number of envs) stays in ``PPOConfig``/the policy; the fusion can vary
    only through a switch policy (``PolicyConfig(fusion="switch")``), whose branch
    ``fusion_index`` selects. It is None for every other policy, so their runner states (and
    checkpoints) have no such leaf.
    """

    lr: jnp.ndarray
    ent_coef: jnp.ndarray
    vf_coef: jnp.ndarray
    clip_eps: jnp.ndarray
    gamma: jnp.ndarray
    gae_lambda: jnp.ndarray
    p_move: jnp.ndarray
    distance_reward_scale: jnp.ndarray
    fusion_index: jnp.ndarray | None = None

    @classmethod
    def from_config(cls, ppo: "PPOConfig", env_params) -> "Hyperparams":
        """Each traced value from its owner: ``ppo`` (a ``PPOConfig`` field) or ``env_params``."""
        f = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(**{name: f(getattr(ppo if name in _PPO_FIELDS else env_params, name)) for name in TRACED})


_PPO_FIELDS = frozenset(f.name for f in dataclasses.fields(PPOConfig))
# The values a sweep may vary inside one program (``sweep.FLOAT_FIELDS``): Hyperparams' f32
# fields, in their order (the runner state's and the checkpoints' layout).
TRACED = tuple(f.name for f in dataclasses.fields(Hyperparams) if f.name != "fusion_index")


class Transition(NamedTuple):
    """One rollout step of all environments ([T,E] leading axes once stacked)."""

    obs: Any  # dict of f32/u8[E,...]
    first: jnp.ndarray  # bool[E] obs is an episode's first observation
    action: jnp.ndarray  # i32[E]
    log_prob: jnp.ndarray  # f32[E]
    value: jnp.ndarray  # f32[E]
    reward: jnp.ndarray  # f32[E]
    done: jnp.ndarray  # bool[E] the episode ended with this action
    measurements: dict  # MEASUREMENTS -> [E], meaningful where done


@struct.dataclass
class RunnerState:
    """Everything the training loop carries from one update to the next."""

    train_state: TrainState
    env_state: EnvState
    obs: Any  # the current observation, dict of [E,...]
    first: jnp.ndarray  # bool[E]
    hidden: jnp.ndarray  # f32[E,H] GRU state before ``obs``
    key: jax.Array
    update: jnp.ndarray  # i32[] updates done
    hparams: Hyperparams


class Trainer(NamedTuple):
    init: Callable  # (key, hparams=None) -> RunnerState
    rollout: Callable  # RunnerState -> (env_state, obs, first, hidden, key, Transition [T,E])
    update: Callable  # RunnerState -> (RunnerState, metrics)
    chunk: Callable  # (RunnerState, K static) -> (RunnerState, metrics stacked over K)
    train: Callable  # (key, hparams=None) -> (RunnerState, metrics stacked over num_updates)
    policy: ActorCritic
    env: AVNavEnv


def gae(rewards, values, dones, last_value, gamma: float, lam: float):
    """Generalised advantage estimates. All f32[T,E] (``dones`` bool), ``last_value`` f32[E].

    ``dones[t]`` ends the episode after step t, so V(s_{t+1}) is not bootstrapped across it.
    Returns (advantages, returns), both f32[T,E].
    """

    def back(carry, x):
        adv_next, v_next = carry
        r, v, d = x
        live = 1.0 - d.astype(jnp.float32)
        delta = r + gamma * v_next * live - v
        adv = delta + gamma * lam * live * adv_next
        return (adv, v), adv

    _, adv = jax.lax.scan(back, (jnp.zeros_like(last_value), last_value), (rewards, values, dones), reverse=True)
    return adv, adv + values


def linear_schedule(ppo: PPOConfig, hp: Hyperparams, update) -> tuple[jax.Array, jax.Array]:
    """(learning rate, clip range) of the update that starts with ``update`` (i32[]) updates done.

    With ``anneal_lr``/``anneal_clip`` they follow SoundSpaces' trainer (``ss_baselines/av_wan`` and
    Dav-Nav's ``ppo_trainer.py``, ``linear_decay(epoch, N) = 1 - epoch / N`` of
    ``ss_baselines/common/utils.py``), with k = ``update`` and N = ``ppo.num_updates``:

    * clip: ``clip_param * linear_decay(k, N)`` = ``clip_eps * (1 - k / N)``;
    * learning rate: a ``LambdaLR`` of ``linear_decay`` whose ``step()`` runs at the *start* of every
      update, before that update's optimizer steps, so update k runs at ``lr * (1 - (k + 1) / N)``:
      one step ahead of the clip, and the last update (k = N - 1) at 0.

    Otherwise ``hp.lr`` and ``hp.clip_eps``. ``N`` is this config's: a resume that extends
    ``--num-updates`` stretches the rest of the schedule.
    """
    k = jnp.asarray(update, jnp.float32)
    lr = hp.lr * (1.0 - (k + 1.0) / ppo.num_updates) if ppo.anneal_lr else hp.lr
    clip_eps = hp.clip_eps * (1.0 - k / ppo.num_updates) if ppo.anneal_clip else hp.clip_eps
    return lr, clip_eps


def make_train(ppo: PPOConfig, env: AVNavEnv, env_params, policy: ActorCritic) -> Trainer:
    """Build the pure training functions for ``env`` (with ``env_params``) and ``policy``."""
    cfg = policy.config
    n_envs, n_steps = ppo.num_envs, ppo.num_steps

    # Adam without its learning-rate step: the step size comes from the traced hyper-parameters
    # (optax.adam is exactly scale_by_adam followed by a scale of -lr).
    tx = optax.chain(optax.clip_by_global_norm(ppo.max_grad_norm), optax.scale_by_adam(eps=ppo.adam_eps))
    v_reset = jax.vmap(env.reset, in_axes=(0, None))
    v_step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def env_params_of(hp: Hyperparams):
        return env_params.replace(p_move=hp.p_move, distance_reward_scale=hp.distance_reward_scale)

    def apply(params, hp: Hyperparams, hidden, xs, chunk: int = 0):
        """The policy on (hidden f32[E,H], (obs [T,E,...], first bool[T,E])); a switch policy's
        branch is ``hp.fusion_index``; ``chunk``: run the encoders in chunks (``apply_in_chunks``)."""
        index = {"fusion_index": hp.fusion_index} if cfg.switch else {}
        if chunk:
            return apply_in_chunks(policy, {"params": params}, hidden, xs, chunk, **index)
        return policy.apply({"params": params}, hidden, xs, **index)

    def init(key, hparams: Hyperparams | None = None) -> RunnerState:
        hparams = Hyperparams.from_config(ppo, env_params) if hparams is None else hparams
        if cfg.switch and hparams.fusion_index is None:
            raise ValueError("a fusion-switch policy trains with hparams.fusion_index set (which fusion)")
        k_params, k_env, k_run = jax.random.split(key, 3)
        hidden = policy.initialize_carry(n_envs, cfg.hidden_size)
        if isinstance(policy, ActorCritic):
            variables = init_policy(policy, k_params, n_envs)  # also loads local ViT weights when given
        else:  # a baseline network (agents.py) builds its own zero observations
            variables = policy.init_variables(k_params, n_envs)
        # A strong int32 step (TrainState.create's Python 0 comes out of jit weakly typed): a state
        # restored from a checkpoint is strongly typed, and with equal types a resumed run's chunk is
        # the fresh run's program (one compilation, a hit in a persistent compile cache).
        train_state = TrainState.create(apply_fn=policy.apply, params=variables["params"], tx=tx)
        train_state = train_state.replace(step=jnp.zeros((), jnp.int32))
        obs, env_state = v_reset(jax.random.split(k_env, n_envs), env_params_of(hparams))
        return RunnerState(
            train_state=train_state,
            env_state=env_state,
            obs=obs,
            first=jnp.ones((n_envs,), bool),
            hidden=hidden,
            key=k_run,
            update=jnp.zeros((), jnp.int32),
            hparams=hparams,
        )

    def act(params, hp, hidden, obs, first):
        """One policy step: (hidden f32[E,H], obs [E,...], first bool[E]) -> (hidden, logits, value)."""
        obs1 = jax.tree_util.tree_map(lambda x: x[None], obs)
        hidden, logits, value = apply(params, hp, hidden, (obs1, first[None]))
        return hidden, logits[0], value[0]

    def rollout(runner: RunnerState):
        def step(carry, _):
            env_state, obs, first, hidden, key = carry
            key, k_act, k_env = jax.random.split(key, 3)
            hidden, logits, value = act(runner.train_state.params, runner.hparams, hidden, obs, first)
            # A waypoint policy's logits are already masked (models/avwan.py: masked cells get a
            # finite -1e9), so this samples, and log_softmax scores, the masked distribution; the
            # loss recomputes them from the stored observation, which holds the action map.
            action = jax.random.categorical(k_act, logits)
            log_prob = jax.nn.log_softmax(logits)[jnp.arange(n_envs), action]
            next_obs, env_state, reward, done, info = v_step(
                jax.random.split(k_env, n_envs), env_state, action, env_params_of(runner.hparams)
            )
            tr = Transition(obs, first, action, log_prob, value, reward, done, {m: info[m] for m in MEASUREMENTS})
            return (env_state, next_obs, done, hidden, key), tr

        carry = (runner.env_state, runner.obs, runner.first, runner.hidden, runner.key)
        (env_state, obs, first, hidden, key), traj = jax.lax.scan(step, carry, None, length=n_steps)
        return env_state, obs, first, hidden, key, traj

    def loss_fn(params, hidden0, traj: Transition, adv, targets, clip_eps, hp: Hyperparams):
        _, logits, value = apply(params, hp, hidden0, (traj.obs, traj.first), ppo.encoder_chunk)
        logp_all = jax.nn.log_softmax(logits)
        log_prob = jnp.take_along_axis(logp_all, traj.action[..., None], axis=-1)[..., 0]
        ratio = jnp.exp(log_prob - traj.log_prob)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        pg_loss = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * adv).mean()
        v_clipped = traj.value + jnp.clip(value - traj.value, -clip_eps, clip_eps)
        v_loss = 0.5 * jnp.maximum((value - targets) ** 2, (v_clipped - targets) ** 2).mean()
        entropy = -(jnp.exp(logp_all) * logp_all).sum(-1).mean()
        total = pg_loss + hp.vf_coef * v_loss - hp.ent_coef * entropy
        approx_kl = ((ratio - 1) - (log_prob - traj.log_prob)).mean()
        clip_frac = (jnp.abs(ratio - 1) > clip_eps).mean()
        return total, dict(total_loss=total, pg_loss=pg_loss, v_loss=v_loss, entropy=entropy,
                           approx_kl=approx_kl, clip_frac=clip_frac)

    def update(runner: RunnerState, _=None):
        hidden0 = runner.hidden
        env_state, obs, first, hidden, key, traj = rollout(runner)
        _, _, last_value = act(runner.train_state.params, runner.hparams, hidden, obs, first)
        hp = runner.hparams
        adv, targets = gae(traj.reward, traj.value, traj.done, last_value, hp.gamma, hp.gae_lambda)
        lr, clip_eps = linear_schedule(ppo, hp, runner.update)
        mb_size = n_envs // ppo.num_minibatches

        def epoch(carry, k):
            train_state = carry
            perm = jax.random.permutation(k, n_envs).reshape(ppo.num_minibatches, mb_size)

            def minibatch(train_state, idx):
                take = lambda x: x[:, idx]  # noqa: E731  (env axis is 1 in [T,E,...])
                grads, stats = jax.grad(loss_fn, has_aux=True)(
                    train_state.params, hidden0[idx], jax.tree_util.tree_map(take, traj),
                    take(adv), take(targets), clip_eps, hp,
                )
                updates, opt_state = train_state.tx.update(grads, train_state.opt_state, train_state.params)
                updates = jax.tree_util.tree_map(lambda u: -lr * u, updates)
                train_state = train_state.replace(
                    step=train_state.step + 1, params=optax.apply_updates(train_state.params, updates),
                    opt_state=opt_state,
                )
                return train_state, stats

            return jax.lax.scan(minibatch, train_state, perm)

        key, k_epochs = jax.random.split(key)
        train_state, stats = jax.lax.scan(
            epoch, runner.train_state, jax.random.split(k_epochs, ppo.update_epochs)
        )
        metrics = {k: v.mean() for k, v in stats.items()}
        metrics["reward_mean"] = traj.reward.mean()
        # The rollout's finished episodes, for the host's paper metrics.
        metrics["done"] = traj.done
        metrics.update({m: traj.measurements[m] for m in MEASUREMENTS})
        runner = runner.replace(
            train_state=train_state,
            env_state=env_state,
            obs=obs,
            first=first,
            hidden=hidden,
            key=key,
            update=runner.update + 1,
        )
        return runner, metrics

    def chunk(runner: RunnerState, num_updates: int):
        return jax.lax.scan(update, runner, None, length=num_updates)

    def train(key, hparams: Hyperparams | None = None):
        return chunk(init(key, hparams), ppo.num_updates)

    return Trainer(
        init=init,
        rollout=rollout,
        update=update,
        # No buffer donation: the host keeps the pre-chunk state as the last good one (NaN, Ctrl-C).
        chunk=jax.jit(chunk, static_argnums=1),
        train=train,
        policy=policy,
        env=env,
    )


def shard_runner(runner: RunnerState, devices=None) -> RunnerState:
    """Place ``runner`` for data parallelism: environments split over ``devices``, the rest replicated.

    The compiled update then runs each device's environments and policy passes locally, and XLA
    (GSPMD) inserts the all-reduce of the gradients, so the program itself does not change. On a
    CPU, ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` makes the two cores two devices.

    Raises:
      ValueError: the number of environments is not a multiple of the number of devices.
    """
    devices = jax.devices() if devices is None else devices
    n_envs = runner.first.shape[0]
    if n_envs % len(devices):
        raise ValueError(f"{n_envs} environments cannot be split evenly over {len(devices)} devices")
    mesh = jax.sharding.Mesh(np.array(devices), ("envs",))
    by_env = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("envs"))
    everywhere = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    per_env = lambda tree: jax.tree_util.tree_map(lambda _: by_env, tree)  # noqa: E731
    shared = lambda tree: jax.tree_util.tree_map(lambda _: everywhere, tree)  # noqa: E731
    shardings = runner.replace(
        train_state=shared(runner.train_state), env_state=per_env(runner.env_state), obs=per_env(runner.obs),
        first=by_env, hidden=by_env, key=everywhere, update=everywhere, hparams=shared(runner.hparams),
    )
    return jax.device_put(runner, shardings)


def stack_hparams(variants: list[Hyperparams]) -> Hyperparams:
    """One ``Hyperparams`` with a leading variant axis, for ``jax.vmap(trainer.train)``."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *variants)


def policy_config_for(env: AVNavEnv, **kwargs) -> PolicyConfig:
    """A ``PolicyConfig`` whose input shapes match ``env``'s observations."""
    space = env.observation_space().spaces
    return PolicyConfig(
        modality=env.config.modality,
        audio_shape=space["spectrogram"].shape,
        visual_shape=env.bank.image_shape,
        **kwargs,
    )
