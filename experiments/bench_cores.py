"""One training process on every core, or one process per core: which trains more env steps per second?

    python experiments/bench_cores.py                       # the cpu protocol's FSA row, audio zeroed
    python experiments/bench_cores.py --audio table         # on the float16 tables (a copy per process)
    python experiments/bench_cores.py --total-steps 24000 --fusion concat

XLA splits each operation of one program over the cores; at the cpu protocol's size (64 px, GRU
512, minibatches of 600 samples) its operations are small, so part of that split may be lost to
synchronisation. The alternative for a protocol with many independent seeds is one training process
per core (each pinned to its core with ``sched_setaffinity`` before jax starts, so XLA sizes its
thread pool to that one core), training different seeds side by side.

Runs the cpu protocol's training command (``fsaavn_jax/protocol.py``, row FSA/depth/Telephone unless
told otherwise) for ``--total-steps`` env steps, first as one process on all cores, then as one
process per core at the same time, and prints each process's median env-steps/s over its logged
chunks (metrics.csv, compile excluded) and the throughput ratio, all processes together against
the single one. Run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time

from fsaavn_jax import protocol as protocols


def train_command(args, out: str, name: str, seed: int) -> list[str]:
    proto = protocols.get("cpu")
    if args.audio == "deaf":
        row = protocols.Row("replica", "telephone", fusion=args.fusion, hearing="deaf")
    else:
        row = protocols.Row("replica", "telephone", fusion=args.fusion, audio=args.audio)
    cfg = {**proto.train_config(row), "num_seeds": 1, "total_steps": args.total_steps, "seed": seed,
           "checkpoint_every": 10**6}
    return [sys.executable, "-m", "fsaavn_jax.train", *protocols.as_flags(cfg), "--out", out, "--name", name]


def chunk_rates(run_dir: str) -> list[float]:
    """env-steps/s of each logged chunk of a run (metrics.csv)."""
    with open(os.path.join(run_dir, "metrics.csv")) as fh:
        return [float(r["steps_per_s"]) for r in csv.DictReader(fh)]


def launch(args, out: str, names: list[str], cores: list[set[int] | None]) -> tuple[list[list[float]], float]:
    """Start one training process per entry of ``cores`` (None: every core) at once; wait; their chunk rates."""
    procs = []
    t0 = time.perf_counter()
    for i, (name, cpus) in enumerate(zip(names, cores)):
        pre = (lambda c=cpus: os.sched_setaffinity(0, c)) if cpus is not None else None
        log = open(os.path.join(out, f"{name}.log"), "w")
        procs.append((subprocess.Popen(train_command(args, out, name, seed=i), stdout=log, stderr=subprocess.STDOUT,
                                       preexec_fn=pre), log))
    for p, log in procs:
        rc = p.wait()
        log.close()
        if rc != 0:
            raise SystemExit(f"bench_cores: a training process exited with {rc}; see {log.name}")
    return [chunk_rates(os.path.join(out, n)) for n in names], time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python experiments/bench_cores.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--audio", default="deaf", choices=("deaf", "table", "render"),
                    help="the row's audio: zeroed (no audio cost), float16 tables, or the render (default: deaf)")
    ap.add_argument("--fusion", default="fsa", help="the row's fusion (default: fsa)")
    ap.add_argument("--total-steps", type=int, default=24_000, help="env steps per process (default: 24000)")
    ap.add_argument("--out", default=None, help="where the runs go (default: a temporary directory)")
    args = ap.parse_args(argv)
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        ap.error("needs at least 2 cores")
    out = args.out or tempfile.mkdtemp(prefix="bench_cores-")
    os.makedirs(out, exist_ok=True)
    print(f"cores {cores}, loadavg {os.getloadavg()[0]:.2f}, runs in {out}", flush=True)
    (one,), wall_one = launch(args, out, ["all-cores"], [None])
    per_core, wall_per = launch(args, out, [f"core{c}" for c in cores], [{c} for c in cores])
    m_one = statistics.median(one)
    m_per = [statistics.median(r) for r in per_core]
    print(f"one process on {len(cores)} cores: chunks {one} -> median {m_one:.1f} env-steps/s (wall {wall_one:.0f} s)")
    for c, r, m in zip(cores, per_core, m_per):
        print(f"one process on core {c}: chunks {r} -> median {m:.1f} env-steps/s")
    print(f"per-core processes together: {sum(m_per):.1f} env-steps/s (wall {wall_per:.0f} s); "
          f"ratio to the single process {sum(m_per) / m_one:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
