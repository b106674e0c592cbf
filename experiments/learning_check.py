"""Does FSAAVN learn? Train briefly, evaluate on unseen test scenes, compare with the random policy.

    python experiments/learning_check.py [--steps 96000] [--episodes 100] [--out runs/learning-check]

Trains FSAAVN (FSA, depth, Telephone) on the 9 procedural Replica-like training scenes with rendered
binaural audio, with the cpu protocol's schedule (fsaavn_jax/protocol.py: 64 px, 16 envs x 150
steps, 4 minibatches, lr 2.5e-4) for ``--steps`` env steps, then plays the same fixed episode set
on the 5 *test* scenes (never seen in training) with the trained policy and with the uniform random
policy (fsaavn_jax/uniform_policy.py). About 12 minutes on an idle 2-core CPU at the defaults; not
part of CI.

It exits 1 unless the trained agent beats the random one by the stated margins, both on the test
scenes: a mean return at least ``--min-return-gain`` higher (the SoundSpaces reward pays +1 per
metre of geodesic distance closed, so this is the agent closing in on the moving target, from sound
and sight) and a success rate at least ``--min-srt-ratio`` times the random policy's (the random
policy's SRT is floored at 1/episodes so a lucky zero cannot make any ratio pass). The last line
prints every figure; docs/results.md records what it printed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=96_000, help="env steps of training (default: 96,000)")
    ap.add_argument("--episodes", type=int, default=100, help="test episodes for each policy (default: 100)")
    ap.add_argument("--out", default="runs/learning-check", help="directory for the two run directories")
    ap.add_argument("--min-return-gain", type=float, default=1.0,
                    help="required R_mean(trained) - R_mean(random) on the test scenes (default: 1.0)")
    ap.add_argument("--min-srt-ratio", type=float, default=3.0,
                    help="required SRT(trained) / max(SRT(random), 1/episodes) (default: 3)")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    args = ap.parse_args(argv)
    for flag, v in (("--steps", args.steps), ("--episodes", args.episodes)):
        if v <= 0:
            ap.error(f"{flag} must be positive, got {v}")

    from fsaavn_jax import protocol
    from fsaavn_jax.evaluate import evaluate_run
    from fsaavn_jax.train import TrainConfig, parse_args, run
    from fsaavn_jax.uniform_policy import write_uniform_policy_run

    cpu = protocol.get("cpu")
    fields = {**cpu.train, "total_steps": args.steps, "fusion": "fsa", "modality": "depth", "split": "telephone",
              "env": "replica", "seed": args.seed}
    stamp = time.strftime("%Y%m%d-%H%M%S")
    flags = protocol.as_flags(fields)
    t0 = time.perf_counter()
    trained = run(parse_args(flags + ["--out", args.out, "--name", f"fsa-{stamp}"]))
    train_s = time.perf_counter() - t0
    random_dir = write_uniform_policy_run(os.path.join(args.out, f"random-{stamp}"),
                                          TrainConfig(**{k: v for k, v in fields.items() if k != "total_steps"},
                                                      num_updates=1))
    reports = {}
    for name, d in (("trained", trained), ("random", random_dir)):
        reports[name] = evaluate_run(d, split="test", episodes=args.episodes, trials=1,
                                     command="python experiments/learning_check.py")["metrics"]
    wall = time.perf_counter() - t0
    srt_t, srt_r = reports["trained"]["SRT"]["mean"], reports["random"]["SRT"]["mean"]
    ret_t, ret_r = reports["trained"]["R_mean"]["mean"], reports["random"]["R_mean"]["mean"]
    ratio = srt_t / max(srt_r, 1.0 / args.episodes)
    ok = (ret_t - ret_r >= args.min_return_gain) and ratio >= args.min_srt_ratio
    print(f"learning check {'PASSED' if ok else 'FAILED'}: test scenes, {args.episodes} episodes: trained SRT "
          f"{srt_t:.3f} SPLT {reports['trained']['SPLT']['mean']:.3f} R_mean {ret_t:.2f}; random SRT {srt_r:.3f} "
          f"SPLT {reports['random']['SPLT']['mean']:.3f} R_mean {ret_r:.2f}; SRT ratio {ratio:.1f} (need "
          f">= {args.min_srt_ratio}), return gain {ret_t - ret_r:.2f} (need >= {args.min_return_gain}); "
          f"{args.steps:,} env steps trained in {train_s:.0f} s, {wall:.0f} s in all")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
