"""Train, evaluate and tabulate the paper's tables under a named protocol (fsaavn_jax/protocol.py).

    python experiments/paper_tables.py --protocol cpu --dry-run        # rows, seeds, budget, wall-clock
    python experiments/paper_tables.py --protocol cpu --tables controls
    python experiments/paper_tables.py --protocol cpu                   # every table, over several sittings
    python experiments/paper_tables.py --protocol paper                 # Table 4 exactly (GPUs)
    python experiments/paper_tables.py --protocol smoke                 # the pipeline in under 2 minutes
    python experiments/paper_tables.py --protocol cpu --tables table1 --separate-seeds --hours 2.5

For every row of the chosen tables that is not complete in the results directory: train it
(``fsaavn_jax.train``, all seeds vmapped in one program, into ``--runs``), evaluate each seed on the
*test* scenes (never seen in training) with the fixed episode set of the protocol
(``fsaavn_jax.evaluate``), and copy the small results (row.json, config.json, metrics.csv,
eval-s<seed>.json) into the results directory; then write ``tables.md`` there. A complete row is
skipped, so a protocol can be completed over several sittings; an interrupted training resumes
from its checkpoint when the same ``--runs`` directory is used. The uniform random policy row is
evaluated without training (fsaavn_jax/uniform_policy.py).

Sittings that end, and machines that do not keep ``--runs``: with ``--separate-seeds`` each seed of a
row is its own run, evaluated and stored as soon as it is trained (seed k starts from the same key
as in the vmapped program), so a sitting that ends loses at most one seed's training and the next
one trains only the seeds still missing; a partly stored row shows its seed count in the tables'
n column. ``--hours H`` starts only what the protocol's measured rates say ends within H hours.

Results directories: ``docs/results/<protocol>`` (committed; a few kB per row) for paper and cpu,
``runs/results-smoke`` for smoke.
"""

from __future__ import annotations

import argparse
import csv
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
        left = 1 if r.random else proto.seeds - len(eval_files(results_dir, r))  # seeds a sitting stored count
        s = 0.0 if done else expected_s(proto, r, max(left, 0))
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


def expected_s(proto, row, seeds: int) -> float:
    """Expected wall-clock (s) to train and evaluate ``seeds`` seeds of ``row`` (the random policy:
    its evaluation), from the protocol's measured rates."""
    eval_steps = proto.episodes * proto.trials * (1 if row.random else seeds) * proto.train_config(row).get(
        "max_episode_steps", 500) * 0.5  # episodes end at STOP or the limit; half the limit as an estimate
    train = 0.0 if row.random else proto.env_steps(row) * seeds / proto.steps_per_s(row)
    return train + eval_steps / proto.expected_eval_steps_per_s


def _train(cfg: dict, runs_dir: str, name: str) -> str:
    """Train the run ``name`` under ``runs_dir`` with the flags of ``cfg``, or resume it when an
    earlier sitting left checkpoints there (a finished run returns at once); its directory."""
    from fsaavn_jax.train import parse_args, run

    run_path = os.path.join(runs_dir, name)
    if os.path.isdir(os.path.join(run_path, "checkpoints")):
        run(parse_args(["--resume", run_path]))
    else:
        run(parse_args(protocols.as_flags(cfg) + ["--out", runs_dir, "--name", name]))
    return run_path


def _evaluate(proto, row, run_path: str, seed_index: int, trials: int, out: str, progress: bool) -> int:
    """Evaluate seed ``seed_index`` of the run on the protocol's test episodes into
    ``out/eval-s<train seed>.json``; returns the train seed. Every row is evaluated on the exact
    per-step render, whatever audio it trained on."""
    from fsaavn_jax.evaluate import evaluate_run

    report = evaluate_run(run_path, split="test", episodes=proto.episodes, trials=trials, seed_index=seed_index,
                          audio="render", out_dir=os.path.join(run_path, "eval", f"test-seed{seed_index}"),
                          progress=progress, command=f"python experiments/paper_tables.py --protocol {proto.name}")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, f"eval-s{report['train_seed']}.json"), "w") as fh:
        json.dump(report, fh, indent=1)
    return report["train_seed"]


def _merge_metrics(run_path: str, out: str) -> None:
    """Put the run's metrics.csv rows into ``out/metrics.csv``, replacing that file's rows of the
    same seeds (a row trained one seed at a time gathers its seeds' curves there)."""
    src = os.path.join(run_path, "metrics.csv")
    if not os.path.exists(src):
        return
    with open(src, newline="") as fh:
        new = list(csv.DictReader(fh))
    header = list(new[0].keys()) if new else None
    dst = os.path.join(out, "metrics.csv")
    old = []
    if os.path.exists(dst):
        with open(dst, newline="") as fh:
            reader = csv.DictReader(fh)
            if header is None or reader.fieldnames == header:
                old = [r for r in reader if r["seed"] not in {n["seed"] for n in new}]
    if header is None:
        return
    rows = sorted(old + new, key=lambda r: (int(r["seed"]), int(r["update"])))
    with open(dst, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=header)
        w.writeheader()
        w.writerows(rows)


def _write_row_json(proto, row, results_dir: str, cfg: dict, walls: dict) -> None:
    """row.json: the row, its training config, and the wall-clock of each sitting's part
    (``walls``: seed -> {"train_s", "eval_s"}, or "all" for a row trained in one program)."""
    out = row_dir(results_dir, row)
    path = os.path.join(out, "row.json")
    parts = {}
    if os.path.exists(path):
        with open(path) as fh:
            parts = json.load(fh).get("walls", {})
    parts.update({str(k): v for k, v in walls.items()})
    info = {"row": dataclasses.asdict(row), "key": row.key, "label": row.label, "protocol": proto.name,
            "train_config": cfg, "train_wall_s": round(sum(v["train_s"] for v in parts.values()), 1),
            "eval_wall_s": round(sum(v["eval_s"] for v in parts.values()), 1), "walls": parts,
            "eval_files": [os.path.basename(p) for p in eval_files(results_dir, row)]}
    with open(path, "w") as fh:
        json.dump(info, fh, indent=1)


def run_row(proto, row, results_dir: str, runs_dir: str, progress: bool, separate_seeds: bool = False,
            deadline: float | None = None) -> None:
    """Train (unless random) and evaluate one row, then store its small results.

    ``separate_seeds``: train each seed as its own run ``<key>-s<seed>`` and store its evaluation
    as soon as it is done, skipping seeds already stored. Seed k starts from the same key as in the
    vmapped run (``PRNGKey(k)``), so the row means the same; what changes is that a sitting that
    ends loses at most one seed's training. ``deadline`` (``time.perf_counter()`` value): do not
    start a seed expected to end after it."""
    out = row_dir(results_dir, row)
    cfg = proto.train_config(row)
    if row.random:
        from fsaavn_jax.train import TrainConfig
        from fsaavn_jax.uniform_policy import write_uniform_policy_run

        t0 = time.perf_counter()
        run_path = os.path.join(runs_dir, row.key)
        if not os.path.isdir(os.path.join(run_path, "checkpoints")):
            fields = {k: v for k, v in cfg.items() if k in {f.name for f in dataclasses.fields(TrainConfig)}}
            write_uniform_policy_run(run_path, TrainConfig(**{**fields, "num_seeds": 1}))
        t1 = time.perf_counter()
        _evaluate(proto, row, run_path, 0, proto.trials * proto.seeds, out, progress)
        walls = {"all": {"train_s": round(t1 - t0, 1), "eval_s": round(time.perf_counter() - t1, 1)}}
    elif separate_seeds:
        first = int(cfg.get("seed", 0))
        done = {os.path.basename(p) for p in eval_files(results_dir, row)}
        walls = {}
        for seed in range(first, first + proto.seeds):
            if f"eval-s{seed}.json" in done:
                continue
            if deadline is not None and time.perf_counter() + expected_s(proto, row, 1) > deadline:
                print(f"row {row.key}: seed {seed} expected to take {expected_s(proto, row, 1) / 3600:.1f} h, "
                      "past --hours: not started", file=sys.stderr)
                break
            t0 = time.perf_counter()
            run_path = _train({**cfg, "seed": seed, "num_seeds": 1}, runs_dir, f"{row.key}-s{seed}")
            t1 = time.perf_counter()
            _evaluate(proto, row, run_path, 0, proto.trials, out, progress)
            walls[seed] = {"train_s": round(t1 - t0, 1), "eval_s": round(time.perf_counter() - t1, 1)}
            _merge_metrics(run_path, out)
            _copy_config(run_path, out)
            _write_row_json(proto, row, results_dir, cfg, walls)
            print(f"row {row.key}: seed {seed} trained in {t1 - t0:.0f} s, evaluated in "
                  f"{walls[seed]['eval_s']:.0f} s -> {out}", file=sys.stderr)
        return
    else:
        t0 = time.perf_counter()
        run_path = _train(cfg, runs_dir, row.key)
        t1 = time.perf_counter()
        for i in range(proto.seeds):
            _evaluate(proto, row, run_path, i, proto.trials, out, progress)
        walls = {"all": {"train_s": round(t1 - t0, 1), "eval_s": round(time.perf_counter() - t1, 1)}}
        _merge_metrics(run_path, out)
    _copy_config(run_path, out)
    _write_row_json(proto, row, results_dir, cfg, walls)
    print(f"row {row.key}: trained in {walls['all']['train_s']:.0f} s, evaluated in {walls['all']['eval_s']:.0f} s "
          f"-> {out}", file=sys.stderr)


def _copy_config(run_path: str, out: str) -> None:
    if os.path.exists(os.path.join(run_path, "config.json")):
        shutil.copy(os.path.join(run_path, "config.json"), os.path.join(out, "config.json"))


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
    ap.add_argument("--separate-seeds", action="store_true",
                    help="train each seed of a row as its own run (<key>-s<seed>) and store its evaluation when it is "
                    "done, so a sitting that ends loses at most one seed's training; seeds already stored are skipped")
    ap.add_argument("--hours", type=float, default=None,
                    help="time this sitting has: do not start a row (or, with --separate-seeds, a seed) expected to "
                    "end after it, from the protocol's measured rates")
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
    if args.hours is not None and args.hours <= 0:
        ap.error(f"--hours: must be positive, got {args.hours:g}")
    if not args.tables_only:
        t0 = time.perf_counter()
        deadline = None if args.hours is None else t0 + args.hours * 3600
        for r in rows:
            if is_complete(results_dir, r, proto.seeds):
                print(f"row {r.key}: complete in {results_dir}, skipped", file=sys.stderr)
                continue
            left = 1 if r.random or args.separate_seeds else proto.seeds  # the vmapped program trains them all
            if deadline is not None and time.perf_counter() + expected_s(proto, r, left) > deadline:
                print(f"row {r.key}: expected to take {expected_s(proto, r, left) / 3600:.1f} h, past --hours: "
                      "not started", file=sys.stderr)
                continue
            run_row(proto, r, results_dir, runs_dir, progress=not args.no_progress,
                    separate_seeds=args.separate_seeds, deadline=deadline)
        print(f"{len(rows)} rows in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    print(write_tables(proto, tables, results_dir))
    return 0


if __name__ == "__main__":
    sys.exit(main())
