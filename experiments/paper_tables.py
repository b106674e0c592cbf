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
n column. ``--hours H`` starts only what the protocol's measured rates say ends within H hours, at the
pace this CPU showed (the seeds stored from it, then this sitting's own; ``Pace``);
a process pinned to one core (``taskset -c K``, below) plans with the protocol's one-core rates,
as does ``--dry-run`` run under ``taskset``.

One process per core: the cpu protocol's small operations use two cores less well than two
processes use one each (``experiments/bench_cores.py``; docs/benchmarks.md), so on a 2-core
machine run two of these side by side with ``--separate-seeds``: ``--workers 2`` starts them, each
pinned to one CPU of this process's affinity and logging to ``<runs>/worker<k>.log``, waits for
both (a SIGINT or SIGTERM is passed on to them: each saves its checkpoint) and then writes the
tables. By hand it is ``taskset -c 0 python experiments/paper_tables.py ...`` and ``taskset -c 1
...`` with the same arguments. Each process claims the seed it trains
(``<runs>/<key>-s<seed>.claim``), so they share the rows and no seed is trained twice. Every
worker holds its own env, and a table row's worker its own audio tables (7.2 GB in the cpu
protocol): mind the memory before giving more workers than two.

Results directories: ``docs/results/<protocol>`` (committed; a few kB per row) for paper and cpu,
``runs/results-smoke`` for smoke.

Errors are reported as train and evaluate report them: a bad flag or an unusable file in one line
(exit 2), Ctrl-C outside a training seed in one line (130); ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import fcntl
import json
import os
import shutil
import statistics
import sys
import time

from fsaavn_jax import process_claim
from fsaavn_jax import protocol as protocols
from fsaavn_jax.claims import claims_md
from fsaavn_jax.cli_errors import ErrorParser, run_cli
from fsaavn_jax.machine import cpu_description
from fsaavn_jax.paper_reported import beside_md
from fsaavn_jax.results import eval_files, is_complete, row_dir, walls_md, write_tables
from fsaavn_jax.seed_power import seeds_md


def plan(proto, rows, results_dir: str, separate_seeds: bool = False, one_core: bool = False,
         pace: "Pace | None" = None) -> list[str]:
    """The dry-run lines: each row, whether it is done, its env steps and expected wall-clock (at
    ``pace``, the protocol's rates' wall-clock times each row's factor: ``Pace.from_results``)."""
    pace = Pace() if pace is None else pace
    lines, total_s = [], 0.0
    for r in rows:
        done = is_complete(results_dir, r, proto.seeds)
        s = 0.0 if done else pace.planned(
            expected_s(proto, r, len(seeds_to_train(proto, r, results_dir, separate_seeds)), one_core), r)
        total_s += s
        lines.append(f"  {'done ' if done else 'to do'}  {r.key:<48} {r.label:<46} "
                     f"{'-' if r.random else f'{proto.seeds} x {proto.env_steps(r):,}'} "
                     f"{'decisions' if r.waypoint else 'env steps'}   ~{s / 3600:.1f} h")
    todo = sum(1 for r in rows if not is_complete(results_dir, r, proto.seeds))
    head = [f"protocol {proto.name}: {len(rows)} rows ({todo} to do), {proto.seeds} seeds each (vmapped), evaluation "
            f"{proto.episodes} test episodes x {proto.trials} trial(s) per seed",
            f"train flags: {' '.join(protocols.as_flags(proto.train))}",
            *(f"  {env}: {' '.join(protocols.as_flags(f))}" for env, f in proto.per_env.items()),
            *(f"  {agent}: {' '.join(protocols.as_flags(f))}" for agent, f in proto.per_agent.items()),
            f"results: {results_dir}"]
    if one_core and proto.one_core_steps_per_s:
        rates = (f"{' / '.join(f'{v:g}' for v in proto.one_core_steps_per_s.values())} "
                 f"({' / '.join(proto.one_core_steps_per_s)}) training env-steps/s of a process on one core; "
                 "one such process per core shares the rows")
    else:
        rates = (f"{proto.expected_steps_per_s:.0f} (x {proto.table_speedup:g} on audio tables) "
                 "training env-steps/s")
    tail = [f"expected wall-clock of what is to do: {total_s / 3600:.1f} h at {rates}, waypoint decisions/s "
            + ", ".join(f"{agent} {' / '.join(f'{v:g}' for v in r.values())} ({' / '.join(r)})"
                        for agent, r in proto.waypoint_decisions_per_s.items())
            + "".join(f", {enc} rows {f:g}x slower" for enc, f in proto.encoder_slowdown.items())
            + ", "
            f"and {proto.expected_eval_steps_per_s:.0f} evaluation env-steps/s (the rates "
            "docs/results.md measured for this protocol on a 2-core CPU)"
            + ("" if not pace.measured() else f", times {pace.describe()}: the pace of the seeds stored from this CPU")]
    return head + lines + tail


def one_core_process(workers: int = 1) -> bool:
    """Whether the training runs one process per CPU, the cpu protocol's way (its rates are then
    ``Protocol.one_core_steps_per_s``): this process may run on one CPU only (``taskset -c K``), or
    it starts ``workers`` > 1 processes, each pinned to one."""
    return workers > 1 or (hasattr(os, "sched_getaffinity") and len(os.sched_getaffinity(0)) == 1)


def expected_s(proto, row, seeds: int, one_core: bool = False, trained_fraction: float = 0.0) -> float:
    """Expected wall-clock (s) to train and evaluate ``seeds`` seeds of ``row`` (the random policy:
    its evaluation), from the protocol's measured rates (``one_core``: those of a process pinned
    to one core); ``trained_fraction`` of the training is already in a checkpoint."""
    eval_steps = proto.episodes * proto.trials * (1 if row.random else seeds) * proto.train_config(row).get(
        "max_episode_steps", 500) * 0.5  # episodes end at STOP or the limit; half the limit as an estimate
    train = 0.0 if row.random else proto.env_steps(row) * seeds / proto.steps_per_s(row, one_core)
    return train * (1.0 - trained_fraction) + eval_steps / proto.expected_eval_steps_per_s


def trained_fraction(proto, row, run_path: str) -> float:
    """The part of ``row``'s training that the newest checkpoint in ``run_path`` holds (0 with none):
    a seed resumed at update 182 of 200 is planned for its last 18 updates, not for a whole seed."""
    if row.random or not os.path.isdir(os.path.join(run_path, "checkpoints")):
        return 0.0
    from fsaavn_jax.checkpoint import Checkpointer

    updates = proto.num_updates(row)
    ck = Checkpointer(run_path, create=False)
    try:
        latest = ck.latest() or 0
    finally:
        ck.close()
    return min(1.0, latest / updates) if updates else 0.0


def rate_class(row) -> str:
    """The rows whose rates change together from one CPU to another: a waypoint agent's (its own
    network; CMHM's upsampling gained 3.5x from the first-generation EPYC to Zen 5 where the CNN
    rows gained 4-5x), else the encoder's (Table 3's encoders are planned at a slowdown measured
    on one CPU)."""
    return row.agent if row.waypoint else row.encoder


class Pace:
    """How this sitting's machine compares with the protocol's rates, for each ``rate_class``: the
    wall-clock a part took over what ``expected_s`` planned for it, from the last part of that class
    this process trained mostly (at least half) in this sitting; until one has, the pace of the
    class's seeds stored from this CPU (``from_results``); for a class with neither, ``factor``,
    the pace over every class (1 with nothing measured). The rates were measured on other sittings'
    machines, and a machine of the same size can be twice as slow (docs/results-log.md, session 16:
    rendered seeds at 65 env-steps/s per core against 116-141), so ``--hours`` plans at this factor
    and does not start a seed the sitting cannot finish, the first one included."""

    def __init__(self, factor: float = 1.0, classes: dict[str, float] | None = None) -> None:
        self.factor = factor
        self.classes = dict(classes or {})

    @classmethod
    def from_results(cls, proto, rows, results_dir: str, cpu: str, one_core: bool) -> "Pace":
        """The pace that earlier sittings measured on this CPU, for the first part a sitting plans:
        the median of wall-clock over ``expected_s`` of the seeds of ``rows`` stored in ``results_dir``
        whose row.json says they were trained on ``cpu`` (``machine.cpu_description``: the model and
        how many CPUs the process had, so a pinned worker compares with pinned workers) and mostly
        in their sitting (``resumed_from`` at most 0.5; walls written before that field were fresh
        seeds), planned at the rates of ``one_core``: per ``rate_class``, and over all of them for
        ``factor``; 1 where there are none. ``observe`` replaces a class's with this sitting's own."""
        ratios: dict[str, list[float]] = {}
        for row in rows:
            path = os.path.join(row_dir(results_dir, row), "row.json")
            if row.random or not os.path.exists(path):
                continue
            with open(path) as fh:
                walls = json.load(fh).get("walls", {})
            for part, wall in walls.items():
                resumed = wall.get("resumed_from", 0.0)
                if part != "all" and wall.get("cpu") == cpu and resumed <= 0.5:  # over the training it had left
                    ratios.setdefault(rate_class(row), []).append(
                        (wall["train_s"] + wall["eval_s"]) / expected_s(proto, row, 1, one_core, resumed))
        every = [r for rs in ratios.values() for r in rs]
        return cls(statistics.median(every) if every else 1.0,
                   {c: statistics.median(rs) for c, rs in ratios.items()})

    def factor_for(self, row) -> float:
        """The pace ``row`` is planned at: its ``rate_class``'s, else ``factor``."""
        return self.classes.get(rate_class(row), self.factor)

    def measured(self) -> bool:
        """Whether anything moved the pace off the protocol's rates."""
        return self.factor != 1.0 or any(f != 1.0 for f in self.classes.values())

    def describe(self) -> str:
        """The factors, e.g. ``0.22 (cnn) / 0.45 (cmhm)``; one figure when no class has its own."""
        if not self.classes:
            return f"{self.factor:.2f}"
        return " / ".join(f"{f:.2f} ({c})" for c, f in sorted(self.classes.items()))

    def planned(self, expected_s: float, row=None) -> float:
        """s: ``expected_s`` of ``row`` at this machine's measured pace (``factor`` without a row)."""
        return expected_s * (self.factor if row is None else self.factor_for(row))

    def observe(self, expected_s: float, actual_s: float, trained_fraction: float, row=None) -> None:
        """A part of ``row`` planned at ``expected_s`` took ``actual_s``: its class's pace, and the
        pace of the classes with none of their own. One resumed past half its training (mostly
        compile and evaluation) says little about the rate and is not counted."""
        if trained_fraction <= 0.5 and expected_s > 0:
            self.factor = actual_s / expected_s
            if row is not None:
                self.classes[rate_class(row)] = self.factor


def stored_pace(proto, tables, results_dir: str, workers: int = 1) -> Pace:
    """``Pace.from_results`` over every row of ``tables`` for this process or, with ``workers`` > 1
    (the dry run of a ``--workers`` command), for the pinned workers it would start."""
    cpu = cpu_description(cpus=1 if workers > 1 else None)
    return Pace.from_results(proto, protocols.unique_rows(proto, tables), results_dir, cpu, one_core_process(workers))


def seeds_to_train(proto, row, results_dir: str, separate_seeds: bool) -> list[int]:
    """The train seeds a sitting trains for ``row``: every seed for the vmapped program (it trains
    them all, whatever is stored), only those without an eval file with ``separate_seeds``; [0] for
    the random policy (one evaluation)."""
    if row.random:
        return [0]
    first = int(proto.train_config(row).get("seed", 0))
    seeds = list(range(first, first + proto.seeds))
    if not separate_seeds:
        return seeds
    stored = {os.path.basename(p) for p in eval_files(results_dir, row)}
    return [k for k in seeds if f"eval-s{k}.json" not in stored]


def _evaluate(proto, row, run_path: str, seed_index: int, trials: int, out: str, progress: bool) -> None:
    """Evaluate seed ``seed_index`` of the run on the protocol's test episodes into
    ``out/eval-s<train seed>.json``. Every row is evaluated on the exact per-step render, whatever
    audio it trained on."""
    from fsaavn_jax.evaluate import evaluate_run

    report = evaluate_run(run_path, split="test", episodes=proto.episodes, trials=trials, seed_index=seed_index,
                          audio="render", out_dir=os.path.join(run_path, "eval", f"test-seed{seed_index}"),
                          progress=progress, command=f"python experiments/paper_tables.py --protocol {proto.name}")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, f"eval-s{report['train_seed']}.json"), "w") as fh:
        json.dump(report, fh, indent=1)


def _merge_metrics(run_path: str, out: str) -> None:
    """Put the run's metrics.csv rows into ``out/metrics.csv``, replacing that file's rows of the
    same seeds (a row trained one seed at a time gathers its seeds' curves there)."""
    src = os.path.join(run_path, "metrics.csv")
    if not os.path.exists(src):
        return
    with open(src, newline="") as fh:
        new = list(csv.DictReader(fh))
    if not new:
        return
    header, seeds = list(new[0]), {r["seed"] for r in new}
    dst = os.path.join(out, "metrics.csv")
    old = []
    if os.path.exists(dst):
        with open(dst, newline="") as fh:
            reader = csv.DictReader(fh)
            if reader.fieldnames == header:  # another layout: the run's rows replace the file
                old = [r for r in reader if r["seed"] not in seeds]
    with open(dst, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=header)
        w.writeheader()
        w.writerows(sorted(old + new, key=lambda r: (int(r["seed"]), int(r["update"]))))


def _write_row_json(proto, row, results_dir: str, cfg: dict, walls: dict) -> None:
    """row.json: the row, its training config, and the wall-clock of each sitting's part
    (``walls``: seed -> {"train_s", "eval_s", "cpu"}, or "all" for a row trained in one program)."""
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


def _prepare_run(row, cfg: dict, runs_dir: str, name: str) -> str:
    """The run directory ``runs_dir/name``, trained: the random policy's written (no training),
    a trained row's run trained with the flags of ``cfg``, or resumed when an earlier sitting left
    checkpoints there (a finished run returns at once)."""
    from fsaavn_jax.train import TrainConfig, parse_args, run

    run_path = os.path.join(runs_dir, name)
    if row.random:
        from fsaavn_jax.uniform_policy import write_uniform_policy_run

        if not os.path.isdir(os.path.join(run_path, "checkpoints")):
            fields = {k: v for k, v in cfg.items() if k in {f.name for f in dataclasses.fields(TrainConfig)}}
            write_uniform_policy_run(run_path, TrainConfig(**{**fields, "num_seeds": 1}))
    elif os.path.isdir(os.path.join(run_path, "checkpoints")):
        run(parse_args(["--resume", run_path]))
    else:
        run(parse_args(protocols.as_flags(cfg) + ["--out", runs_dir, "--name", name]))
    return run_path


def claim_part(runs_dir: str, name: str) -> str | None:
    """Claim the run ``runs_dir/name`` for this process: the path of its claim file, or None when a
    live process on this machine holds it. Several paper_tables processes (e.g. one pinned to each
    core, ``taskset -c K``) can then work through the same rows with ``--separate-seeds``, each seed
    trained once. A claim whose process has died is taken over (its run resumes from its checkpoint)."""
    return process_claim.claim(os.path.join(runs_dir, f"{name}.claim"))


@contextlib.contextmanager
def _row_lock(runs_dir: str, row):
    """Hold an exclusive lock on the row while its shared files (metrics.csv, row.json) are rewritten."""
    os.makedirs(runs_dir, exist_ok=True)
    with open(os.path.join(runs_dir, f"{row.key}.lock"), "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def run_row(proto, row, results_dir: str, runs_dir: str, progress: bool, separate_seeds: bool = False,
            deadline: float | None = None, pace: Pace | None = None) -> None:
    """Train (unless random) and evaluate one row, then store its small results.

    The row is trained in parts: one program for all seeds (vmapped), or with ``separate_seeds``
    one run ``<key>-s<seed>`` per seed not yet stored, each evaluated and stored as soon as it is
    done. Seed k starts from the same key either way (``PRNGKey(k)``), so the row means the same;
    what changes is that a sitting that ends loses at most one seed's training. ``deadline``
    (``time.perf_counter()`` value): no part expected to end after it is started, at ``pace`` (the
    sitting's, shared by its rows; each part that ends updates it). A seed another
    live process has claimed (``claim_part``), or stored meanwhile, is left to it."""
    out = row_dir(results_dir, row)
    cfg = proto.train_config(row)
    seeds = seeds_to_train(proto, row, results_dir, separate_seeds)
    if row.random:  # one evaluation of every trial the seeds would have had
        parts = [("all", row.key, cfg, [0], proto.trials * proto.seeds, 1)]
    elif separate_seeds:
        parts = [(k, f"{row.key}-s{k}", {**cfg, "seed": k, "num_seeds": 1}, [0], proto.trials, 1) for k in seeds]
    else:
        parts = [("all", row.key, cfg, list(range(len(seeds))), proto.trials, len(seeds))]
    pace = Pace() if pace is None else pace
    for part, name, part_cfg, seed_indices, trials, trained_seeds in parts:
        fraction = trained_fraction(proto, row, os.path.join(runs_dir, name))
        expected = expected_s(proto, row, trained_seeds, one_core_process(), fraction)
        if deadline is not None and time.perf_counter() + pace.planned(expected, row) > deadline:
            what = "" if part == "all" else f" for seed {part}"
            f = pace.factor_for(row)
            at = "" if f == 1.0 else f" at this CPU's pace ({f:.2f}x the protocol's rates)"
            print(f"row {row.key}: expected to take {pace.planned(expected, row) / 3600:.1f} h{what}{at}, "
                  "past --hours: not started", file=sys.stderr)
            return
        claim = claim_part(runs_dir, name)
        if claim is None or (part != "all" and os.path.exists(os.path.join(out, f"eval-s{part}.json"))):
            if claim is not None:
                process_claim.release(claim)
            print(f"row {row.key}: {name} is another process's (claimed or stored), skipped", file=sys.stderr)
            continue
        try:
            t0 = time.perf_counter()
            run_path = _prepare_run(row, part_cfg, runs_dir, name)
            t1 = time.perf_counter()
            for i in seed_indices:
                _evaluate(proto, row, run_path, i, trials, out, progress)
            wall = {"train_s": round(t1 - t0, 1), "eval_s": round(time.perf_counter() - t1, 1),
                    "cpu": cpu_description(),  # rates differ up to 2x between machines of one size
                    "resumed_from": round(fraction, 3)}  # Pace.from_results counts only fresh parts
            if deadline is not None:
                pace.observe(expected, time.perf_counter() - t0, fraction, row)
            with _row_lock(runs_dir, row):
                _merge_metrics(run_path, out)
                if os.path.exists(os.path.join(run_path, "config.json")):
                    shutil.copy(os.path.join(run_path, "config.json"), os.path.join(out, "config.json"))
                _write_row_json(proto, row, results_dir, cfg, {part: wall})
        finally:
            process_claim.release(claim)
            release_memory()
        what = "" if part == "all" else f" seed {part}"
        print(f"row {row.key}{what}: trained in {wall['train_s']:.0f} s, evaluated in {wall['eval_s']:.0f} s -> {out}",
              file=sys.stderr)


def without_workers_flag(argv: list[str]) -> list[str]:
    """``argv`` without ``--workers N`` / ``--workers=N``: the command each worker runs."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--workers":
            skip = True
        elif not a.startswith("--workers="):
            out.append(a)
    return out


def run_workers(command: list[str], cpus: list[int], log_dir: str) -> int:
    """Run ``command`` once per CPU of ``cpus``, each process pinned to its CPU (the affinity the
    planner reads, ``one_core_process``) with its output in ``log_dir/worker<k>.log``; wait for
    all, passing SIGINT and SIGTERM on to them. Returns the largest exit status."""
    import signal
    import subprocess

    os.makedirs(log_dir, exist_ok=True)
    procs = []
    for k, cpu in enumerate(cpus):
        log_path = os.path.join(log_dir, f"worker{k}.log")
        with open(log_path, "w") as log:
            procs.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                          preexec_fn=lambda c=cpu: os.sched_setaffinity(0, {c})))
        print(f"worker {k} on CPU {cpu}: pid {procs[-1].pid}, log {log_path}", file=sys.stderr)

    def forward(signum, _frame):
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signum)

    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        codes = [proc.wait() for proc in procs]
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    for k, code in enumerate(codes):
        if code:
            print(f"worker {k} exited with status {code}: see {os.path.join(log_dir, f'worker{k}.log')}",
                  file=sys.stderr)
    return max(codes, default=0)


def release_memory() -> None:
    """Free a finished part's arrays before the next part builds its env. Its audio tables can stay
    reachable through jax's compilation caches (the table store is a static field of the env params,
    so part of the compiled functions' keys): with two table processes on a 24 GB machine, an AV-WaN
    process's second seed found 5.8 GB free, where one set of tables per process leaves about 13."""
    import gc

    import jax

    jax.clear_caches()
    gc.collect()


def main(argv=None) -> int:
    ap = ErrorParser(prog="python experiments/paper_tables.py", description=__doc__,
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
    ap.add_argument("--workers", type=int, default=1,
                    help="processes to run side by side, one per CPU (pinned; the cpu protocol's way on a small "
                    "machine), sharing the seeds; their logs go to <runs>/worker<k>.log (default 1: this process)")
    ap.add_argument("--debug", action="store_true", help="let errors through with their tracebacks "
                    "(otherwise one line each, as train and evaluate report them)")
    args = ap.parse_args(argv)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    if args.workers < 1 or args.workers > len(cpus):
        ap.error(f"--workers: must be between 1 and the {len(cpus)} CPU(s) this process may use, got {args.workers}")
    if args.workers > 1 and args.tables_only:
        ap.error("--workers: --tables-only trains nothing, so it has nothing to share out")
    proto = protocols.get(args.protocol)
    every = [t for t in protocols.TABLES if proto.splits.get(t)]  # the protocol's tables, all of tables.md
    tables = args.tables or every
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
    if args.hours is not None and args.hours <= 0:
        ap.error(f"--hours: must be positive, got {args.hours:g}")
    if args.dry_run:
        print("\n".join(plan(proto, rows, results_dir, args.separate_seeds, one_core_process(args.workers),
                             stored_pace(proto, every, results_dir, args.workers))))
        return 0
    code = 0
    if args.workers > 1:
        argv = sys.argv[1:] if argv is None else list(argv)
        code = run_workers([sys.executable, os.path.abspath(__file__), *without_workers_flag(argv)],
                           cpus[: args.workers], runs_dir)
    elif not args.tables_only:
        t0 = time.perf_counter()
        deadline = None if args.hours is None else t0 + args.hours * 3600
        pace = stored_pace(proto, every, results_dir)
        if pace.measured():
            print(f"pace: the seeds stored from this CPU ({cpu_description()}) took {pace.describe()}x the "
                  "protocol's rates; --hours plans at that until a part of this sitting ends", file=sys.stderr)
        for r in rows:
            if is_complete(results_dir, r, proto.seeds):
                print(f"row {r.key}: complete in {results_dir}, skipped", file=sys.stderr)
                continue
            run_row(proto, r, results_dir, runs_dir, progress=not args.no_progress,
                    separate_seeds=args.separate_seeds, deadline=deadline, pace=pace)
        print(f"{len(rows)} rows in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    # tables.md always holds every table of the protocol: a sitting that trains only Table 1 must
    # not drop the controls (or Tables 2-3) that earlier sittings stored.
    print(write_tables(proto, every, results_dir, [*(beside_md(proto, results_dir, t) for t in every),
                                                   claims_md(proto, every, results_dir),
                                                   seeds_md(proto, every, results_dir),
                                                   walls_md(proto, every, results_dir)]))
    return code


def cli(argv=None) -> None:
    """The command line: ``main`` with train's and evaluate's error contract (``cli_errors.run_cli``):
    a missing or malformed file is one line naming it (exit 2), Ctrl-C outside training one line
    (exit 130; a training seed saves its checkpoint first, and the same command continues from what
    is stored), an internal error one line pointing at ``--debug``."""
    def whole(args):
        raise SystemExit(main(args))

    run_cli(whole, argv)


if __name__ == "__main__":
    cli()
