"""Train, evaluate and tabulate the paper's tables under a named protocol (fsaavn_jax/protocol.py).

    python experiments/paper_tables.py --protocol cpu --dry-run        # rows, seeds, budget, wall-clock
    python experiments/paper_tables.py --protocol cpu --tables controls
    python experiments/paper_tables.py --protocol cpu                   # every table, over several sittings
    python experiments/paper_tables.py --protocol paper                 # Table 4 exactly (GPUs)
    python experiments/paper_tables.py --protocol smoke                 # the pipeline in under 2 minutes

For every row of the chosen tables that is not complete in the results directory: train it
(``fsaavn_jax.train``, all seeds vmapped in one program, into ``--runs``), evaluate each seed on the
*test* scenes (never seen in training) with the fixed episode set of the protocol
(``fsaavn_jax.evaluate``), and copy the small results (row.json, config.json, metrics.csv,
eval-s<seed>.json) into the results directory; then write ``tables.md`` there. A complete row is
skipped, so a protocol can be completed over several sittings; an interrupted training resumes
from its checkpoint when the same ``--runs`` directory is used. The uniform random policy row is
evaluated without training (fsaavn_jax/uniform_policy.py).

Results directories: ``docs/results/<protocol>`` (committed; a few kB per row) for paper and cpu,
``runs/results-smoke`` for smoke.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time

from fsaavn_jax import protocol as protocols
from fsaavn_jax.results import eval_files, is_complete, row_dir, write_tables


def plan(proto, rows, results_dir: str) -> list[str]:
    """The dry-run lines: each row, whether it is done, its env steps and expected wall-clock."""
    lines, total_s = [], 0.0
    for r in rows:
        done = is_complete(results_dir, r, proto.seeds)
        steps = proto.env_steps(r) * proto.seeds
        eval_steps = proto.episodes * proto.trials * (1 if r.random else proto.seeds) * proto.train_config(r).get(
            "max_episode_steps", 500) * 0.5  # episodes end at STOP or the limit; half the limit as an estimate
        s = 0.0 if done else steps / proto.steps_per_s(r) + eval_steps / proto.expected_eval_steps_per_s
        total_s += s
        lines.append(f"  {'done ' if done else 'to do'}  {r.key:<48} {r.label:<46} "
                     f"{'-' if r.random else f'{proto.seeds} x {proto.env_steps(r):,}'} env steps   ~{s / 3600:.1f} h")
    todo = sum(1 for r in rows if not is_complete(results_dir, r, proto.seeds))
    head = [f"protocol {proto.name}: {len(rows)} rows ({todo} to do), {proto.seeds} seeds each (vmapped), evaluation "
            f"{proto.episodes} test episodes x {proto.trials} trial(s) per seed",
            f"train flags: {' '.join(protocols.as_flags(proto.train))}",
            *(f"  {env}: {' '.join(protocols.as_flags(f))}" for env, f in proto.per_env.items()),
            f"results: {results_dir}"]
    tail = [f"expected wall-clock of what is to do: {total_s / 3600:.1f} h at {proto.expected_steps_per_s:.0f} "
            f"(x {proto.table_speedup:g} on audio tables) "
            f"training env-steps/s and {proto.expected_eval_steps_per_s:.0f} evaluation env-steps/s (the rates "
            "docs/results.md measured for this protocol on a 2-core CPU)"]
    return head + lines + tail


def run_row(proto, row, results_dir: str, runs_dir: str, progress: bool) -> None:
    """Train (unless random) and evaluate one row, then store its small results."""
    from fsaavn_jax.evaluate import evaluate_run
    from fsaavn_jax.train import TrainConfig, parse_args, run

    out = row_dir(results_dir, row)
    run_path = os.path.join(runs_dir, row.key)
    cfg = proto.train_config(row)
    t0 = time.perf_counter()
    if row.random:
        from fsaavn_jax.uniform_policy import write_uniform_policy_run

        if not os.path.isdir(os.path.join(run_path, "checkpoints")):
            fields = {k: v for k, v in cfg.items() if k in {f.name for f in dataclasses.fields(TrainConfig)}}
            write_uniform_policy_run(run_path, TrainConfig(**{**fields, "num_seeds": 1}))
    elif os.path.isdir(os.path.join(run_path, "checkpoints")):
        # An earlier sitting trained part of it (or all): resume; finished runs return at once.
        run(parse_args(["--resume", run_path]))
    else:
        run(parse_args(protocols.as_flags(cfg) + ["--out", runs_dir, "--name", row.key]))
    train_s = time.perf_counter() - t0
    os.makedirs(out, exist_ok=True)
    t1 = time.perf_counter()
    seeds = 1 if row.random else proto.seeds
    trials = proto.trials * (proto.seeds if row.random else 1)
    for i in range(seeds):
        # Every row is evaluated on the exact per-step render, whatever audio it trained on.
        report = evaluate_run(run_path, split="test", episodes=proto.episodes, trials=trials, seed_index=i,
                              audio="render",
                              out_dir=os.path.join(run_path, "eval", f"test-seed{i}"), progress=progress,
                              command=f"python experiments/paper_tables.py --protocol {proto.name}")
        with open(os.path.join(out, f"eval-s{report['train_seed']}.json"), "w") as fh:
            json.dump(report, fh, indent=1)
    eval_s = time.perf_counter() - t1
    for name in ("config.json", "metrics.csv"):
        if os.path.exists(os.path.join(run_path, name)):
            shutil.copy(os.path.join(run_path, name), os.path.join(out, name))
    with open(os.path.join(out, "row.json"), "w") as fh:
        json.dump({"row": dataclasses.asdict(row), "key": row.key, "label": row.label, "protocol": proto.name,
                   "train_config": cfg, "train_wall_s": round(train_s, 1), "eval_wall_s": round(eval_s, 1),
                   "eval_files": [os.path.basename(p) for p in eval_files(results_dir, row)]}, fh, indent=1)
    print(f"row {row.key}: trained in {train_s:.0f} s, evaluated in {eval_s:.0f} s -> {out}", file=sys.stderr)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python experiments/paper_tables.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--protocol", default="cpu", choices=sorted(protocols.PROTOCOLS), help="protocol (default: cpu)")
    ap.add_argument("--tables", nargs="+", default=None, choices=protocols.TABLES,
                    help="tables to run (default: every table the protocol has columns for)")
    ap.add_argument("--rows", nargs="+", default=None, metavar="KEY", help="only these row keys (see --dry-run)")
    ap.add_argument("--results", default=None, help="results directory (default: docs/results/<protocol>, "
                    "runs/results-smoke for smoke)")
    ap.add_argument("--runs", default=None, help="where the run directories (checkpoints) go "
                    "(default: runs/paper_tables/<protocol>)")
    ap.add_argument("--dry-run", action="store_true", help="print rows, seeds, budget and expected wall-clock; "
                    "train nothing")
    ap.add_argument("--tables-only", action="store_true", help="rewrite tables.md from the stored results; train nothing")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    proto = protocols.get(args.protocol)
    tables = args.tables or [t for t in protocols.TABLES if proto.splits.get(t)]
    missing = [t for t in tables if not proto.splits.get(t)]
    if missing:
        ap.error(f"--tables: the {proto.name} protocol has no columns for {', '.join(missing)}")
    results_dir = args.results or (os.path.join("runs", "results-smoke") if proto.name == "smoke"
                                   else os.path.join("docs", "results", proto.name))
    runs_dir = args.runs or os.path.join("runs", "paper_tables", proto.name)
    rows = protocols.unique_rows(proto, tables)
    if args.rows:
        unknown = sorted(set(args.rows) - {r.key for r in rows})
        if unknown:
            ap.error(f"--rows: {', '.join(unknown)} not among the rows of {', '.join(tables)} (see --dry-run)")
        rows = [r for r in rows if r.key in set(args.rows)]
    if args.dry_run:
        print("\n".join(plan(proto, rows, results_dir)))
        return 0
    if not args.tables_only:
        t0 = time.perf_counter()
        for r in rows:
            if is_complete(results_dir, r, proto.seeds):
                print(f"row {r.key}: complete in {results_dir}, skipped", file=sys.stderr)
                continue
            run_row(proto, r, results_dir, runs_dir, progress=not args.no_progress)
        print(f"{len(rows)} rows in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    print(write_tables(proto, tables, results_dir))
    return 0


if __name__ == "__main__":
    sys.exit(main())
