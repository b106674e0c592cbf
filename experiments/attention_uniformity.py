"""How far each FSA reading's attention is from uniform, on rollout observations (docs/fusion.md).

A trained run (its own fusion, which must be an attention fusion: fsa, fsa2, fsa-cat, fsa4, fsa8)::

    python experiments/attention_uniformity.py --run RUN_DIR [--update U] [--seed-index I]
        [--scene-split train|val|test] [--num-envs 4] [--num-steps 64] [--greedy] [--json OUT]

restores the checkpoint (``analysis.impact.analysis_run``; newest unless ``--update``), plays
``--num-envs`` environments for ``--num-steps`` steps with the policy (``analysis.impact.rollout``,
sampled actions unless ``--greedy``) in the run's own environment on ``--scene-split`` (default the
training scenes; the sounds follow the run's sound split, and the audio is the per-step render
whatever the run trained on, as in ``fsaavn_jax.evaluate``), runs
the encoders on every observation and measures the fusion's attention on those features
(``analysis.attention``: entropy / log N, row max/min ratio, |A X - mean(X)|). A sweep directory
is refused (pass one of its variant directories).

At initialisation, every reading (no ``--run``)::

    python experiments/attention_uniformity.py [--fusions fsa fsa2 fsa-cat fsa4 fsa8] [--preset paper]
        [--env replica] [--scenes procedural] [--num-scenes 1] [--image-size 128]
        [--hidden-size 512] [--modality depth] [--seed 0] [--num-envs 4] [--num-steps 64]
        [--features rollout|relu-normal]

initialises each reading's policy with the same seed (the encoders' parameters are then the same
in every policy: Flax derives them from the module path), collects one rollout with the first
reading's freshly initialised policy, and measures every reading on those same observations. The
defaults are the paper's sizes (512-wide encoders, so N = 1024 fused features) on procedural
scenes with rendered audio; ``--preset tiny`` gives the tiny preset's sizes and room (to compare
with a tiny-preset run at its initialisation).

Prints one table row per reading (over the T x E samples: mean and min of the entropy ratio,
median and max of the row max/min ratio, max of the deviations) and, with ``--json OUT``, writes
every statistic's mean/min/median/max and the setup.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp

from fsaavn_jax.analysis.attention import policy_uniformity, summary, token_count
from fsaavn_jax.analysis.impact import analysis_env, analysis_run, rollout
from fsaavn_jax.envs.avnav import MODALITIES
from fsaavn_jax.models.fusion import ATTENTION_FUSIONS
from fsaavn_jax.models.policy import ActorCritic, init_policy
from fsaavn_jax.scenes.sets import ENVS
from fsaavn_jax.sweep import is_sweep_dir

_rollout = jax.jit(rollout, static_argnames=("policy", "env", "num_envs", "num_steps", "greedy"))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", help="a trained run directory (default: measure freshly initialised policies)")
    ap.add_argument("--update", type=int, help="checkpoint to restore (default: the newest)")
    ap.add_argument("--seed-index", type=int, default=0, help="which seed of a multi-seed run")
    ap.add_argument("--scene-split", default="train", choices=("train", "val", "test"),
                    help="scenes to roll out in (--run only; default: train)")
    ap.add_argument("--fusions", nargs="+", default=list(ATTENTION_FUSIONS), choices=ATTENTION_FUSIONS,
                    help="readings to initialise and measure (without --run)")
    ap.add_argument("--preset", default="paper", choices=("paper", "smoke", "tiny"),
                    help="train.py preset whose sizes (and, for tiny, text-map room) to use without --run "
                         "(default: paper, 128 px views and 512-wide encoders)")
    ap.add_argument("--env", default="replica", choices=ENVS, help="without --run")
    ap.add_argument("--scenes", default="procedural", choices=("procedural", "builtin", "soundspaces"),
                    help="scene source without --run (as train.py's --scenes)")
    ap.add_argument("--data-dir", help="SoundSpaces data root for --scenes soundspaces")
    ap.add_argument("--num-scenes", type=int, default=1, help="scenes to load without --run")
    ap.add_argument("--image-size", type=int, help="view side without --run (default: the preset's; paper: 128)")
    ap.add_argument("--hidden-size", type=int, help="encoder width without --run (default: the preset's; paper: 512)")
    ap.add_argument("--modality", default="depth", choices=MODALITIES, help="without --run")
    ap.add_argument("--seed", type=int, default=0, help="initialisation and rollout seed")
    ap.add_argument("--num-envs", type=int, default=4, help="environments in the rollout")
    ap.add_argument("--num-steps", type=int, default=64, help="steps of the rollout")
    ap.add_argument("--greedy", action="store_true", help="take the most likely action (default: sample)")
    ap.add_argument("--features", default="rollout", choices=("rollout", "relu-normal"),
                    help="what the fusion reads: the encoders' features of rollout observations (default), or "
                         "synthetic unit-scale features max(N(0,1), 0) (no env, no encoders; --num-envs x "
                         "--num-steps samples), to separate the readings from the encoders' feature scale")
    ap.add_argument("--batch-size", type=int, default=16,
                    help="samples measured at once (memory: 4 MB a sample for fsa/fsa-cat)")
    ap.add_argument("--json", help="write the statistics to this JSON file")
    args = ap.parse_args(argv)
    if args.run is not None and not os.path.isdir(args.run):
        ap.error(f"--run {args.run}: no such directory")
    if args.run is not None and is_sweep_dir(args.run):
        ap.error(f"--run {args.run} is a sweep; pass one of its variant directories (listed in its sweep.json)")
    if min(args.num_envs, args.num_steps, args.batch_size) < 1:
        ap.error("--num-envs, --num-steps and --batch-size must be positive")
    return args


def encode(policy: ActorCritic, params, obs):
    """The encoders' features (audio f32[T*E,D], visual f32[T*E,D] | None) of observations [T,E,...]."""
    return jax.jit(lambda p, o: policy.apply({"params": p}, o, method=ActorCritic.features))(params, obs)


def synthetic(key, samples: int, width: int, blind: bool):
    """Unit-scale ReLU'd normal features, as tests/test_fusion.py uses: (audio, visual | None) f32[S,width]."""
    ka, kv = jax.random.split(key)
    relu_normal = lambda k: jnp.maximum(jax.random.normal(k, (samples, width)), 0.0)  # noqa: E731
    return relu_normal(ka), None if blind else relu_normal(kv)


def feature_scale(audio, visual) -> dict:
    """Mean and max of the features the fusion read (their scale sets how far sigmoid(W e) moves
    from 1/2, hence how non-uniform the attention can be at a given W)."""
    out = {}
    for name, x in (("audio", audio), ("visual", visual)):
        if x is not None:
            out[name] = dict(mean=float(jnp.mean(x)), rms=float(jnp.sqrt(jnp.mean(x * x))), max=float(jnp.max(x)))
    return out


def measure(policy: ActorCritic, params, audio, visual, batch_size: int) -> dict:
    """Summary statistics of ``policy``'s attention on features audio, visual f32[S,D]."""
    u = jax.jit(lambda p, a, v: policy_uniformity(policy, p, a, v, batch_size=batch_size))(params, audio, visual)
    return summary(u)


def collect(policy: ActorCritic, params, env, env_params, args) -> dict:
    key = jax.random.PRNGKey(args.seed)
    traj = _rollout(policy, params, env, env_params, key, num_envs=args.num_envs, num_steps=args.num_steps,
                    greedy=args.greedy)
    return traj.obs


def print_table(rows: list[dict]) -> None:
    head = (f"{'reading':8} {'N':>5} {'samples':>7}  {'H/logN mean':>11} {'H/logN min':>10}  "
            f"{'max/min med':>11} {'max/min max':>11}  {'|AX-mean| max':>13} {'rel max':>8}")
    print(head)
    for r in rows:
        s = r["stats"]
        print(f"{r['fusion']:8} {r['tokens']:>5} {r['samples']:>7}  {s['entropy']['mean']:>11.6f} "
              f"{s['entropy_min']['min']:>10.6f}  {s['ratio']['median']:>11.4g} {s['ratio']['max']:>11.4g}  "
              f"{s['dev']['max']:>13.3g} {s['dev_rel']['max']:>8.3g}")


def main(argv=None):
    args = parse_args(argv)
    from fsaavn_jax import runs  # after parsing: --help stays fast

    t0 = time.time()
    rows = []
    if args.run is not None:
        # Restored without its training audio and played on the exact render, as fsaavn_jax.evaluate
        # does: a run trained on the 7.2 GB audio tables then loads (or builds) no table.
        run = analysis_run(args.run, args.scene_split, args.update)
        policy, params = run.policy, run.params(args.seed_index)
        fusion = policy.config.fusion
        if fusion not in ATTENTION_FUSIONS:
            sys.exit(f"{args.run} uses fusion {fusion!r}, which has no attention; the attention fusions are "
                     f"{', '.join(ATTENTION_FUSIONS)}")
        env, env_params = analysis_env(run, args.scene_split)
        obs = None if args.features != "rollout" else collect(policy, params, env, env_params, args)
        setup = dict(run=os.path.abspath(args.run), update=run.update, seed=run.seeds[args.seed_index],
                     scene_split=args.scene_split, config=dict(vars(run.config)))
        readings = [(fusion, policy, params)]
    else:
        config = runs.resolve(runs.TrainConfig(
            preset=args.preset, env=args.env, scenes=args.scenes, data_dir=args.data_dir, num_scenes=args.num_scenes,
            image_size=args.image_size, hidden_size=args.hidden_size, modality=args.modality, seed=args.seed,
            name="attention-uniformity"))
        env, env_params, where = runs.build_env(config)
        print(f"scenes: {where}", file=sys.stderr)
        key = jax.random.PRNGKey(args.seed)
        readings = []
        for f in args.fusions:
            policy = runs.make_policy(env, config, fusion=f)
            readings.append((f, policy, init_policy(policy, key)["params"]))
        obs = None
        if args.features == "rollout":  # one rollout, with the first reading's policy, for all
            obs = collect(readings[0][1], readings[0][2], env, env_params, args)
        setup = dict(run=None, init_seed=args.seed, rollout_policy=args.fusions[0], preset=args.preset,
                     env=args.env, scenes=where, image_size=config.image_size, hidden_size=config.hidden_size,
                     modality=args.modality)
    samples = args.num_envs * args.num_steps
    for fusion, policy, params in readings:
        cfg = policy.config
        if obs is None:
            audio, visual = synthetic(jax.random.PRNGKey(args.seed + 1), samples, cfg.hidden_size, cfg.blind)
        else:
            audio, visual = encode(policy, params, obs)
        tokens = token_count(fusion, cfg.hidden_size, None if cfg.blind else cfg.hidden_size)
        rows.append(dict(fusion=fusion, tokens=tokens, samples=samples, features=feature_scale(audio, visual),
                         stats=measure(policy, params, audio, visual, args.batch_size)))
    print_table(rows)
    scale = rows[0]["features"]
    print("features read (first reading): " + "; ".join(
        f"{k} mean {v['mean']:.3g} rms {v['rms']:.3g} max {v['max']:.3g}" for k, v in scale.items()))
    setup.update(features=args.features, num_envs=args.num_envs, num_steps=args.num_steps, greedy=args.greedy,
                 seconds=round(time.time() - t0, 1), jax=jax.__version__, backend=jax.default_backend())
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(setup=setup, readings=rows), fh, indent=2, default=str)
        print(f"wrote {args.json}", file=sys.stderr)


if __name__ == "__main__":
    main()
