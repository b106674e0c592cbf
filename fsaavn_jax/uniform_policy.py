"""The uniform random policy as a run directory, so that it is evaluated exactly as a trained run is.

The control a reader needs next to any trained agent: what does an agent that picks each of the
four actions (STOP, forward, left, right) with probability 1/4 at every step score on the same
episodes? It is written as an ordinary run directory (``config.json`` and a checkpoint at update
0) whose network has an all-zero actor head: its logits are exactly 0 for every observation, so
the sampled action is uniform whatever the encoders compute, and ``evaluate --run`` plays it on the
same fixed episode set as every trained row (docs/evaluation.md).
"""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp

from fsaavn_jax.checkpoint import Checkpointer
from fsaavn_jax.run_files import write_json


def zero_actor_head(params):
    """``params`` (an ActorCritic's parameter tree, as the train state holds it: without the
    ``"params"`` collection key) with the actor head's kernel and bias set to zero: the logits are
    then 0 for every input, a uniform action distribution."""
    return {**params, "actor": jax.tree_util.tree_map(jnp.zeros_like, params["actor"])}


def write_uniform_policy_run(run_dir: str, config) -> str:
    """Write the uniform random policy for ``config``'s environment as a run in ``run_dir``.

    Args:
      run_dir: a directory that does not yet hold a checkpoint.
      config: a ``train.TrainConfig`` (resolved or not): it fixes the environment (family, scenes,
        sound split, modality, episode length) the policy is evaluated in; nothing is trained.
    Returns:
      run_dir.
    """
    from fsaavn_jax.ppo import make_train
    from fsaavn_jax.runs import build, hyperparams, resolve

    config = dataclasses.replace(resolve(config), num_seeds=1, out=os.path.dirname(run_dir) or ".",
                                 name=os.path.basename(run_dir))
    if os.path.isdir(os.path.join(run_dir, "checkpoints")):
        raise FileExistsError(f"{run_dir} already holds a run")
    env, env_params, policy, ppo, _ = build(config)
    trainer = make_train(ppo, env, env_params, policy)
    # Compiled as train.py compiles a one-seed run's (the hyper-parameters as data): one program, the
    # same as a training run's of this configuration (a persistent-cache hit after one), not hundreds
    # of eagerly dispatched initialisers.
    runner = jax.jit(trainer.init)(jax.random.PRNGKey(config.seed), hyperparams(config, env_params))
    ts = runner.train_state
    runner = runner.replace(train_state=ts.replace(params=zero_actor_head(ts.params)))
    os.makedirs(run_dir, exist_ok=True)
    write_json(os.path.join(run_dir, "config.json"), dataclasses.asdict(config))  # atomic, as train's
    ckpt = Checkpointer(run_dir, keep=1)
    try:
        ckpt.save(0, runner)
    finally:
        ckpt.close()
    return run_dir
