"""The command line of ``python -m fsaavn_jax.evaluate`` (its help text is the package docstring)."""

from __future__ import annotations

import argparse
import os
import sys

import fsaavn_jax.evaluate as package
from fsaavn_jax.evaluate.episode_set import DEFAULT_EPISODES, DEFAULT_TRIALS, SCENE_SPLITS
from fsaavn_jax.evaluate.evaluator import RENDERED_AUDIO_SLOTS, WIDE_SLOTS
from fsaavn_jax.evaluate.outputs import find_eval
from fsaavn_jax.evaluate.run import evaluate_run
from fsaavn_jax.evaluate.tables import TABLE1_METRICS, compare_table, table_metrics

def parse_args(argv=None):
    """The command line. Errors (an unknown flag, a value that does not parse or is out of range)
    are one line naming the flag, exit status 2 (``cli_errors``)."""
    from fsaavn_jax.cli_errors import ErrorParser

    ap = ErrorParser(prog="python -m fsaavn_jax.evaluate", description=package.__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    what = ap.add_mutually_exclusive_group(required=True)
    what.add_argument("--run", help="run directory to evaluate (holds config.json and checkpoints/)")
    what.add_argument("--compare", nargs="+", metavar="RUN", help="print one table of these runs' (newest) "
                      "evaluations on --split, or of these eval directories / eval.json files")
    ap.add_argument("--split", default="test", choices=SCENE_SPLITS, help="scene split; the sounds follow (default: test)")
    ap.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="episodes per trial (default: 1000)")
    ap.add_argument("--trials", type=int, default=DEFAULT_TRIALS, help="trials over the same episodes (default: 5)")
    ap.add_argument("--update", type=int, default=None, help="checkpoint to evaluate (default: the newest)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--greedy", dest="greedy", action="store_true", help="take the most likely action")
    mode.add_argument("--sample", dest="greedy", action="store_false",
                      help="sample actions from the policy, as SoundSpaces' evaluator (default)")
    ap.set_defaults(greedy=False)
    ap.add_argument("--seed", type=int, default=0, help="seed of the episode set (default: 0; keep it to compare)")
    ap.add_argument("--seed-index", type=int, default=0, help="which of a --num-seeds run's seeds to evaluate")
    ap.add_argument("--batch-size", type=int, default=None, help="episodes played at once (one compiled shape; "
                    f"default: {RENDERED_AUDIO_SLOTS} with rendered audio, {WIDE_SLOTS} otherwise)")
    ap.add_argument("--render", type=int, default=0, metavar="N", help="trajectory plots and GIFs of N episodes")
    ap.add_argument("--out", default=None, help="output directory (default: RUN/eval/<split>-u<update>-<mode>)")
    ap.add_argument("--audio", default=None, choices=("render", "table"), help="audio source of procedural scenes "
                    "(default: the run's --audio); render evaluates a table-trained run on the exact render")
    ap.add_argument("--metrics", default="table1", choices=("table1", "all"),
                    help="--compare: SPLT, SSPLT, SRT as Table 1 (default), or all eight and CMHM's DSPL, DSNA")
    ap.add_argument("--latex", action="store_true", help="--compare: print LaTeX instead of Markdown")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--debug", action="store_true", help="let errors through with their Python traceback")
    args = ap.parse_args(argv)
    for name, low in (("episodes", 1), ("trials", 1), ("batch_size", 1), ("render", 0), ("seed", 0),
                      ("seed_index", 0), ("update", 0)):
        value = getattr(args, name)
        if value is not None and value < low:
            what = "a positive integer" if low else "0 or more"
            ap.error(f"argument --{name.replace('_', '-')}: must be {what}, got {value}")
    if args.render > args.episodes:
        ap.error(f"argument --render: at most --episodes ({args.episodes}) episodes, got {args.render}")
    if args.run is not None and not os.path.isdir(args.run):
        ap.error(f"argument --run: {args.run} is not a directory")
    return args


def main(argv=None):
    """Errors are one line (``cli_errors.run_cli``) unless ``--debug``."""
    from fsaavn_jax.cli_errors import run_cli

    run_cli(_main, argv)


def _main(argv):
    args = parse_args(argv)
    if args.compare:
        reports = []
        for p in args.compare:
            from fsaavn_jax.run_files import read_json

            reports.append(read_json(find_eval(p, args.split), "evaluation report"))
        metrics = TABLE1_METRICS if args.metrics == "table1" else table_metrics(reports)
        print(compare_table(reports, metrics, latex=args.latex))
        return
    command = "python -m fsaavn_jax.evaluate " + " ".join(sys.argv[1:] if argv is None else argv)
    evaluate_run(args.run, split=args.split, episodes=args.episodes, trials=args.trials, update=args.update,
                 greedy=args.greedy, seed=args.seed, seed_index=args.seed_index, batch_size=args.batch_size,
                 render=args.render, out_dir=args.out, progress=not args.no_progress, command=command,
                 audio=args.audio)
