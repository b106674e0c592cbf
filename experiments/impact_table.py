"""Modality impact scores (paper section 5.4) of trained runs, side by side (docs/analysis.md).

    python experiments/impact_table.py --runs RUN_DIR [RUN_DIR ...] [--scene-split test]
        [--num-envs 8] [--num-steps 200] [--num-noise 4] [--seed 0] [--greedy] [--json OUT] [--md OUT]

For each run: restore its newest checkpoint (``analysis.impact.analysis_run``), play ``--num-envs`` environments
for ``--num-steps`` steps with the policy on ``--scene-split`` (default: the test scenes, never
trained on; the sounds follow the run's sound split, and a run trained on the audio tables is played
on the render, as ``fsaavn_jax.evaluate`` does), score every step (``analysis.impact``: each
input replaced by noise at that step only, ``--num-noise`` draws) and print one row of
``analysis.impact.summarize``: the mean audio share, the share of audio-dominated steps, how much
the share moves within an episode and between episodes, the median raw scores, and the audio share
by action. The seed is the same for every run: the same episode starts and noise keys. The notebook
``notebooks/impact_scores.ipynb`` draws the per-step figures of one run.

Waypoint agents (``--agent avwan|cmhm``) have another policy interface and are refused.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import jax

from fsaavn_jax.analysis import impact
from fsaavn_jax.claims import welch_interval
from fsaavn_jax.models.policy import ACTIONS, ActorCritic
from fsaavn_jax.results import fmt_cell

_rollout = jax.jit(impact.rollout, static_argnames=("policy", "env", "num_envs", "num_steps", "greedy"))
_score = jax.jit(impact.impact_scores, static_argnames=("policy", "num_noise", "batch_steps"))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", required=True, help="trained run directories (one seed each)")
    ap.add_argument("--scene-split", default="test", choices=("train", "val", "test"),
                    help="scenes to play in (default: test, the scenes no run trained on)")
    ap.add_argument("--num-envs", type=int, default=8, help="environments played in parallel")
    ap.add_argument("--num-steps", type=int, default=200, help="steps per environment")
    ap.add_argument("--num-noise", type=int, default=4, help="noise draws averaged per step and input")
    ap.add_argument("--batch-steps", type=int, default=25,
                    help="steps scored at once (memory: (1 + 2 x noise) x envs policy inputs each)")
    ap.add_argument("--seed", type=int, default=0, help="rollout and noise seed (the same for every run)")
    ap.add_argument("--greedy", action="store_true", help="take the most likely action (default: sample)")
    ap.add_argument("--json", help="write every run's summary and setup to this JSON file")
    ap.add_argument("--md", help="write the table as markdown to this file")
    args = ap.parse_args(argv)
    for r in args.runs:
        if not os.path.isdir(r):
            ap.error(f"--runs {r}: no such directory")
    if min(args.num_envs, args.num_steps, args.num_noise, args.batch_steps) < 1:
        ap.error("--num-envs, --num-steps, --num-noise and --batch-steps must be positive")
    return args


def measure(run_dir: str, args) -> dict:
    t0 = time.time()
    try:
        run = impact.analysis_run(run_dir, args.scene_split)
    except (FileNotFoundError, ValueError) as e:  # not a run, a sweep's root, no or a damaged checkpoint
        sys.exit(f"--runs {run_dir}: {e}")
    if not isinstance(run.policy, ActorCritic):
        sys.exit(f"{run_dir} trains a waypoint agent ({run.config.agent}); impact scores read an actor-critic's "
                 "action probabilities")
    env, env_params = impact.analysis_env(run, args.scene_split)
    params = run.params(0)
    k_roll, k_noise = jax.random.split(jax.random.PRNGKey(args.seed))
    traj = _rollout(run.policy, params, env, env_params, k_roll, num_envs=args.num_envs,
                    num_steps=args.num_steps, greedy=args.greedy)
    scores = _score(run.policy, params, traj, k_noise, num_noise=args.num_noise, batch_steps=args.batch_steps)
    traj, scores = jax.device_get((traj, scores))
    out = impact.summarize(traj, scores)
    out.update(run=os.path.abspath(run_dir), policy=run.policy.config.name, update=run.update,
               seconds=round(time.time() - t0, 1))
    return out


def table(rows: list[dict]) -> str:
    head = ("| run | policy | steps (scored) | episodes | audio share | audio-dominated | SD within episode "
            "| SD between episodes | median D_A / D_V (nats) | audio share by action (" + ", ".join(ACTIONS) + ") |")
    lines = [head, "|" + "---|" * 2 + "---:|" * 7 + "---|"]
    for r in rows:
        by = ", ".join(f"{r['audio_share_by_action'][a]:.2f}" for a in ACTIONS)
        lines.append(
            f"| {os.path.basename(r['run'])} | {r['policy']} | {r['steps']} ({r['scored_steps']}) | {r['episodes']} "
            f"| {r['audio_share']:.3f} | {r['audio_dominant']:.3f} | {r['within_episode_sd']:.3f} "
            f"| {r['between_episode_sd']:.3f} | {r['audio_raw_median']:.3g} / {r['visual_raw_median']:.3g} | {by} |")
    return "\n".join(lines)


FIGURES = ("audio_share", "audio_dominant", "within_episode_sd", "between_episode_sd")


def seeds_table(rows: list[dict]) -> str:
    """The runs grouped by policy (their seeds): mean ± 95 % CI of each figure; then, for two
    policies that differ only in their fusion (``fsa+cnn+rgb`` against ``concat+cnn+rgb``), the
    first minus the second with Welch's 95 % interval (``claims.welch_interval``)."""
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(r["policy"], []).append(r)
    lines = ["| policy | seeds | " + " | ".join(FIGURES) + " |", "|---|---:|" + "---:|" * len(FIGURES)]
    for name, g in groups.items():
        lines.append(f"| {name} | {len(g)} | " + " | ".join(fmt_cell([r[f] for r in g]) for f in FIGURES) + " |")
    names = list(groups)
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]
             if a.split("+", 1)[1] == b.split("+", 1)[1]]
    if pairs:
        lines += ["", "| difference | " + " | ".join(FIGURES) + " |", "|---|" + "---:|" * len(FIGURES)]
        for a, b in pairs:
            cells = []
            for f in FIGURES:
                d, lo, hi = welch_interval([r[f] for r in groups[a]], [r[f] for r in groups[b]])
                cells.append(f"{d:+.3f}" + ("" if math.isnan(lo) else f" [{lo:+.3f}, {hi:+.3f}]"))
            lines.append(f"| {a} - {b} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    args = parse_args(argv)
    rows = []
    for r in args.runs:
        rows.append(measure(r, args))
        print(f"{r}: {rows[-1]['seconds']} s", file=sys.stderr)
    text = table(rows) + "\n\n" + seeds_table(rows)
    print(text)
    setup = dict(scene_split=args.scene_split, num_envs=args.num_envs, num_steps=args.num_steps,
                 num_noise=args.num_noise, seed=args.seed, greedy=args.greedy, jax=jax.__version__,
                 backend=jax.default_backend())
    if args.md:
        with open(args.md, "w") as f:
            f.write(text + "\n")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(setup=setup, runs=rows), f, indent=1)


if __name__ == "__main__":
    main()
