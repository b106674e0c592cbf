"""A protocol's table as a figure: per row, the seed means of SPLT, SSPLT and SRT with 95 % intervals.

    python experiments/plot_table.py --protocol cpu --table table1 --split telephone \
        --out docs/results/cpu/table1-telephone.png [--results docs/results/cpu] [--metrics SPLT SSPLT SRT]

Reads the stored per-seed evaluations (``fsaavn_jax.results.row_values``, the same numbers as
``tables.md``) of every row of ``--table`` in the ``--env``/``--split`` column that has at least one
seed, and draws one panel per metric: a bar per row at the seed mean, the Student-t 95 % interval
as an error bar (from 2 seeds on), and each seed as a dot, so a reader sees the spread the
interval summarises; where the paper reports the row's setting (``paper_reported.reported_for``,
its Tables 1-3), its value as an open red diamond (``--no-paper`` leaves them out).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

from fsaavn_jax import protocol as protocols
from fsaavn_jax.paper_reported import reported_for
from fsaavn_jax.results import column_label, mean_ci, row_values, seed_count


PAPER_RED = "#d62728"  # matplotlib's C3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python experiments/plot_table.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--protocol", default="cpu", choices=sorted(protocols.PROTOCOLS), help="protocol (default: cpu)")
    ap.add_argument("--table", default="table1", choices=protocols.TABLES, help="table (default: table1)")
    ap.add_argument("--env", default="replica", help="scene family of the column (default: replica)")
    ap.add_argument("--split", default="telephone", help="sound split of the column (default: telephone)")
    ap.add_argument("--metrics", nargs="+", default=["SPLT", "SSPLT", "SRT"], help="one panel each")
    ap.add_argument("--results", default=None, help="results directory (default: docs/results/<protocol>)")
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--no-paper", action="store_true", help="leave out the paper's own values (red diamonds)")
    args = ap.parse_args(argv)
    proto = protocols.get(args.protocol)
    results = args.results or os.path.join("docs", "results", proto.name)
    rows = [r for r in proto.rows(args.table) if r.env == args.env and r.split == args.split]
    if not rows:
        ap.error(f"--split: the {proto.name} protocol's {args.table} has no {args.env} {args.split} column")
    stored = [(r, row_values(results, r)) for r in rows]
    stored = [(r, v) for r, v in stored if v]
    if not stored:
        sys.exit(f"plot_table: no row of {args.table} ({args.env} {args.split}) has results in {results}")
    unknown = [m for m in args.metrics if m not in stored[0][1]]
    if unknown:
        ap.error(f"--metrics: {', '.join(unknown)} not in the eval files (they have {', '.join(stored[0][1])})")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [r.table_label(args.table) for r, _ in stored]
    fig, axes = plt.subplots(1, len(args.metrics), figsize=(3.2 * len(args.metrics) + 1.5, 0.45 * len(stored) + 1.4),
                             sharey=True, squeeze=False)
    for ax, m in zip(axes[0], args.metrics):
        for i, (r, v) in enumerate(stored):
            mean, h = mean_ci(v[m])
            ax.barh(i, mean, color="C0" if i else "C1", alpha=0.6)
            if not math.isnan(h):
                ax.errorbar(mean, i, xerr=h, color="k", capsize=3, lw=1)
            ax.plot(v[m], [i] * len(v[m]), "o", color="k", ms=3)
            paper = None if args.no_paper else reported_for(r, m)
            if paper is not None:
                ax.plot(paper, i, "D", color=PAPER_RED, mfc="none", ms=6, mew=1.5)
        ax.set_title(m)
        ax.set_xlim(left=0)
        ax.grid(axis="x", alpha=0.3)
    axes[0][0].set_yticks(range(len(stored)), labels)
    axes[0][0].invert_yaxis()
    n = sorted({seed_count(v) for _, v in stored})
    drawn = not args.no_paper and any(reported_for(r, m) is not None for r, _ in stored for m in args.metrics)
    fig.suptitle(f"{protocols.TABLE_TITLES[args.table]}, {column_label(args.env, args.split)} "
                 f"({proto.name} protocol, test scenes; bars: seed mean, whiskers: 95 % CI, dots: seeds; "
                 f"n = {'/'.join(map(str, n))}" + ("; red diamonds: the paper's value" if drawn else "") + ")",
                 fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out} ({len(stored)} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
