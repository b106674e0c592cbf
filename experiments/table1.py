"""The paper's Table 1 set: FSA, Concat (SoundSpaces), EMul and EM fusion, one modality and split.

Two ways to train it, with the same results table:

* default, separate programs: each fusion has its own network shapes, so each is its own compiled
  program, run one after the other; the seeds of a fusion train together, vmapped, in it. Each
  fusion gets its own run directory ``<out>/<fusion>-<time>``.
* ``--vmapped``: one ``python -m fsaavn_jax.train --sweep fusion=fsa,concat,emul,em`` program trains
  every fusion and seed together, through a fusion switch over a shared parameter superset
  (``fsaavn_jax.sweep``); run directory ``<out>/sweep-<time>/fusion=<fusion>`` per fusion. Each
  variant trains as its separate program would, up to float rounding; one compilation instead of
  four, and every member pays for the widest branch (see docs/training.md for the measured cost).

Every fusion's directory is an ordinary run directory (config, metrics.csv, TensorBoard,
checkpoints). At the end a markdown table compares the fusions on the paper's metrics of the
episodes finished in each run's last chunk of updates (mean ± std over seeds). These are
training-time figures; the evaluation on fixed test episodes is ``fsaavn_jax.evaluate``
(``--compare`` takes the fusions' run directories).

    python experiments/table1.py --preset smoke                     # the whole pipeline, quickly
    python experiments/table1.py --preset smoke --vmapped           # the same, as one program
    python experiments/table1.py --preset tiny --seeds 3
    python experiments/table1.py --preset paper --env replica       # the real thing (GPU-days)

Any further flag goes to ``fsaavn_jax.train`` unchanged (e.g. ``--modality rgb``).
"""

from __future__ import annotations

import argparse
import csv
import os
import time

import numpy as np

from fsaavn_jax.metrics import METRIC_NAMES
from fsaavn_jax.protocol import TABLE1_FUSIONS as FUSIONS  # fsa, concat, emul, em
from fsaavn_jax.runs import PRESETS
from fsaavn_jax.sweep import variant_dir_name
from fsaavn_jax.train import parse_args, run

LABELS = {"fsa": "FSAAVN (FSA)", "concat": "SoundSpaces (Concat)", "emul": "SoundSpaces-EMul", "em": "SoundSpaces-EM"}


def last_chunk(run_dir: str) -> dict[str, list[float]]:
    """Metric -> one value per seed, from the last update's rows of ``metrics.csv``."""
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as fh:
        rows = list(csv.DictReader(fh))
    last = max(int(r["update"]) for r in rows)
    final = [r for r in rows if int(r["update"]) == last]
    return {m: [float(r[m]) for r in final] for m in METRIC_NAMES}


def program_rate(run_dir: str) -> float:
    """Median over the run's chunks of its program's env-steps/s (all members together: the
    ``steps_per_s`` column of metrics.csv, measured around the compiled call only)."""
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as fh:
        per_chunk = {int(r["update"]): float(r["steps_per_s"]) for r in csv.DictReader(fh)}
    return float(np.median(list(per_chunk.values())))


def table(results: dict[str, dict[str, list[float]]]) -> str:
    lines = ["| method | " + " | ".join(METRIC_NAMES) + " |", "|---|" + "---|" * len(METRIC_NAMES)]
    for fusion, per_metric in results.items():
        cells = [f"{np.nanmean(v):.3f} ± {np.nanstd(v):.3f}" for v in (per_metric[m] for m in METRIC_NAMES)]
        lines.append(f"| {LABELS[fusion]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="smoke", choices=tuple(PRESETS), help="training preset")
    ap.add_argument("--seeds", type=int, default=2, help="seeds per fusion, vmapped together")
    ap.add_argument("--fusions", nargs="+", default=list(FUSIONS), choices=FUSIONS, help="fusions to run")
    ap.add_argument("--out", default="runs/table1", help="directory for the run directories")
    ap.add_argument("--vmapped", action="store_true",
                    help="train all fusions and seeds as one --sweep fusion=... program (default: one program per "
                         "fusion, one after the other)")
    args, rest = ap.parse_known_args()
    stamp = time.strftime("%Y%m%d-%H%M%S")
    common = ["--preset", args.preset, "--num-seeds", str(args.seeds), "--out", args.out]
    t0 = time.perf_counter()
    if args.vmapped:
        root = run(parse_args([*common, "--name", f"sweep-{stamp}", "--sweep", "fusion=" + ",".join(args.fusions),
                               *rest]))
        run_dirs = {f: os.path.join(root, variant_dir_name({"fusion": f})) for f in args.fusions}
    else:
        run_dirs = {f: run(parse_args([*common, "--fusion", f, "--name", f"{f}-{stamp}", *rest])) for f in args.fusions}
    wall = time.perf_counter() - t0
    results = {f: last_chunk(d) for f, d in run_dirs.items()}
    print()
    print(table(results))
    print(f"\n{len(args.fusions)} fusions x {args.seeds} seeds, {'one program' if args.vmapped else 'one program per fusion'}"
          f": {wall:.0f} s wall-clock in all (scene loading, compilation and training)")
    rates = {f: program_rate(d) for f, d in run_dirs.items()}
    if args.vmapped:
        print(f"training rate of the one program: {next(iter(rates.values())):,.0f} env-steps/s (all members)")
    else:
        print("training rate of each program: " + ", ".join(f"{f} {r:,.0f}" for f, r in rates.items())
              + f" env-steps/s ({args.seeds} seeds each); all four one after the other: "
              f"{len(rates) / sum(1 / r for r in rates.values()):,.0f} env-steps/s")


if __name__ == "__main__":
    main()
