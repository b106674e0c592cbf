"""Does FSAAVN learn? Train briefly, evaluate on unseen test scenes, compare with the random policy.

    python experiments/learning_check.py [--steps 96000] [--episodes 100] [--out runs/learning-check]
    python experiments/learning_check.py --agent avwan|cmhm [--num-updates 160] [--gm-pool 2] [--episodes 100]

Trains FSAAVN (FSA, depth, Telephone) on the 9 procedural Replica-like training scenes with rendered
binaural audio, with the cpu protocol's schedule (fsaavn_jax/protocol.py: 64 px, 16 envs x 150
steps, 4 minibatches, lr 2.5e-4) for ``--steps`` env steps, then plays the same fixed episode set
on the 5 *test* scenes (never seen in training) with the trained policy and with the uniform random
policy (fsaavn_jax/uniform_policy.py). About 12 minutes on an idle 2-core CPU at the defaults; not
part of CI.

It exits 1 unless the trained agent beats the random one by the stated margins, both on the test
scenes: a mean return at least ``--min-return-gain`` higher (the SoundSpaces reward pays +1 per
metre of geodesic distance closed, so this is the agent closing in on the moving target) and a
mean final distance to the target (DTGT) at most ``--max-dtgt-ratio`` times the random policy's.
Why not the success rate: 15 minutes of training come long before the success rate rises (the
probe of docs/results.md jumped at 220-260k env steps); at 96k the agent approaches but rarely
catches, 2 successes in 100 episodes, which no ratio test over a random SRT near 0 can judge. The
final distance separates what matters at that stage: docs/results.md measured 1.80 m for this
check's agent, 5.26 m for the random policy, and 3.79 m for the vision-only (deaf) agent after
480k steps, so an agent that ignores the sound fails the default ratio of 0.5. The last line
prints every figure; docs/results.md records what it printed.

With ``--agent avwan`` or ``--agent cmhm`` it checks a waypoint baseline (docs/baselines.md) the
same way on the tiny room instead: ``python -m fsaavn_jax.train --preset tiny --agent AGENT`` (16
envs x 32 macro steps x 160 updates, the baselines' 0.25 distance reward and linear lr and clip
decay, depth), then the trained run and the agent's own uniform random policy (the same network
with a zero actor head: uniform over the selectable waypoints, whose STOP is the centre cell) on
one fixed episode set of the tiny room (its only scene, so not unseen), with the same two
criteria. ``--num-updates`` shortens the training (a start-up check, not a learning check). The
slow test ``tests/test_agents.py::test_tiny_room_learning_check`` runs it for both baselines.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agent", default="fsaavn", choices=("fsaavn", "avwan", "cmhm"),
                    help="fsaavn (default: procedural scenes, the cpu protocol) or a waypoint baseline on the tiny room")
    ap.add_argument("--steps", type=int, default=96_000, help="env steps of training, fsaavn (default: 96,000)")
    ap.add_argument("--num-updates", type=int, default=None,
                    help="PPO updates of a waypoint baseline (default: the tiny preset's 160)")
    ap.add_argument("--gm-pool", type=int, default=1,
                    help="a waypoint baseline's map pooled p x p (train --gm-pool; the cpu protocol's 2)")
    ap.add_argument("--episodes", type=int, default=100, help="test episodes for each policy (default: 100)")
    ap.add_argument("--out", default="runs/learning-check", help="directory for the two run directories")
    ap.add_argument("--min-return-gain", type=float, default=1.0,
                    help="required R_mean(trained) - R_mean(random) on the test scenes (default: 1.0)")
    ap.add_argument("--max-dtgt-ratio", type=float, default=0.5,
                    help="required DTGT(trained) / DTGT(random), the mean final distance to the target (default: 0.5)")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    args = ap.parse_args(argv)
    for flag, v in (("--steps", args.steps), ("--episodes", args.episodes), ("--num-updates", args.num_updates)):
        if v is not None and v <= 0:
            ap.error(f"{flag} must be positive, got {v}")
    if args.agent == "fsaavn" and args.num_updates is not None:
        ap.error("--num-updates is for the waypoint baselines; fsaavn trains --steps env steps")
    if args.agent == "fsaavn" and args.gm_pool != 1:
        ap.error("--gm-pool is for the waypoint baselines; fsaavn has no map")
    return args


def check(args: argparse.Namespace) -> dict:
    """Train, write the random policy, evaluate both on one episode set: every figure, and ``ok``."""
    from fsaavn_jax import protocol
    from fsaavn_jax.evaluate import evaluate_run
    from fsaavn_jax.train import TrainConfig, parse_args, run
    from fsaavn_jax.uniform_policy import write_uniform_policy_run

    stamp = time.strftime("%Y%m%d-%H%M%S")
    if args.agent == "fsaavn":
        fields = {**protocol.get("cpu").train, "total_steps": args.steps, "fusion": "fsa", "modality": "depth",
                  "split": "telephone", "env": "replica", "seed": args.seed}
        random_fields = {k: v for k, v in fields.items() if k != "total_steps"}
        where = "test scenes"
    else:  # the tiny preset decides everything else (runs.PRESETS["tiny"]); the agent its reward and decay
        fields = {"preset": "tiny", "agent": args.agent, "modality": "depth", "seed": args.seed,
                  "gm_pool": args.gm_pool}
        if args.num_updates is not None:
            fields["num_updates"] = args.num_updates
        random_fields = {k: v for k, v in fields.items() if k != "num_updates"}
        where = "the tiny room"
    name, random_name = ("fsa", "random") if args.agent == "fsaavn" else (args.agent, f"random-{args.agent}")
    t0 = time.perf_counter()
    trained = run(parse_args(protocol.as_flags(fields) + ["--out", args.out, "--name", f"{name}-{stamp}"]))
    train_s = time.perf_counter() - t0
    random_dir = write_uniform_policy_run(os.path.join(args.out, f"{random_name}-{stamp}"),
                                          TrainConfig(**random_fields, num_updates=1))
    reports = {}
    for name, d in (("trained", trained), ("random", random_dir)):
        reports[name] = evaluate_run(d, split="test", episodes=args.episodes, trials=1,
                                     command="python experiments/learning_check.py")
    fingerprints = {r["episode_set"]["fingerprint"] for r in reports.values()}
    assert len(fingerprints) == 1, "the trained and the random policy must play the same episodes"
    t, r = reports["trained"]["metrics"], reports["random"]["metrics"]
    gain = _mean(t, "R_mean") - _mean(r, "R_mean")
    dtgt_ratio = _mean(t, "DTGT") / max(_mean(r, "DTGT"), 1e-9)
    return dict(agent=args.agent, where=where, trained=t, random=r, gain=gain, dtgt_ratio=dtgt_ratio,
                ok=gain >= args.min_return_gain and dtgt_ratio <= args.max_dtgt_ratio, train_s=train_s,
                wall_s=time.perf_counter() - t0, runs=(trained, random_dir),
                env_steps=reports["trained"]["checkpoint_update"] * _steps_per_update(trained))


def _mean(report_metrics: dict, metric: str) -> float:
    return report_metrics[metric]["mean"]


def _steps_per_update(run_dir: str) -> int:
    from fsaavn_jax.runs import read_config

    c = read_config(run_dir)
    return c.num_envs * c.num_steps  # macro steps for a waypoint agent


def main(argv=None) -> int:
    args = parse(argv)
    res = check(args)
    shown = lambda rep: " ".join(f"{m} {_mean(rep, m):.{2 if m in ('R_mean', 'DTGT') else 3}f}"  # noqa: E731
                                 for m in ("SRT", "SPLT", "R_mean", "DTGT", "NAT"))
    unit = "env steps" if args.agent == "fsaavn" else "macro steps"
    print(f"learning check ({args.agent}) {'PASSED' if res['ok'] else 'FAILED'}: {res['where']}, {args.episodes} "
          f"episodes: trained {shown(res['trained'])}; random {shown(res['random'])}; return gain {res['gain']:.2f} "
          f"(need >= {args.min_return_gain}), DTGT ratio {res['dtgt_ratio']:.2f} (need <= {args.max_dtgt_ratio}); "
          f"{res['env_steps']:,} {unit} trained in {res['train_s']:.0f} s, {res['wall_s']:.0f} s in all")
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
