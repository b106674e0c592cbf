"""Results of a protocol: per-seed evaluations of each row, their mean and 95 % confidence interval,
and the tables (docs/results.md).

Layout of a protocol's results directory (``docs/results/<protocol>/`` for the committed ones)::

    <row key>/row.json          the row, the protocol's train config, wall-clock of training/evaluation
    <row key>/config.json       the run's resolved TrainConfig
    <row key>/metrics.csv       the training curve (every seed)
    <row key>/eval-s<seed>.json each seed's evaluation on the test scenes (eval.json of fsaavn_jax.evaluate)
    tables.md                   every table of the protocol, the claims judged, the seeds they need
    tables.tex                  the tables' SPLT, SSPLT and SRT as LaTeX, laid out like the paper's

A row is *complete* when every seed's eval file is there; ``experiments/paper_tables.py`` skips
complete rows, so a protocol can be finished over several sittings.

Every cell is ``mean ± h`` over the seeds, each seed contributing its evaluation's mean over
trials, with ``h`` the half-width of the Student-t 95 % interval, ``t_{0.975, n-1} s / sqrt(n)``
(``s`` the sample standard deviation, ddof = 1). The random policy has no training seed: its
values are its trials' (independent action draws on the same episodes).

CMHM's DSPL and DSNA (``metrics.py``) are tabulated where the eval files have them: in the
controls' table of every metric, and in a table of their own beside each other table that has a
row with them. Eval files written before them have the paper's 8 metrics only; their cells are
``–``.
"""

from __future__ import annotations

import glob
import json
import math
import os
import re
from typing import Sequence

import numpy as np
from scipy import stats

from fsaavn_jax.latex import escape, metric_header
from fsaavn_jax.metrics import CMHM_METRIC_NAMES, HIGHER_IS_BETTER, METRIC_NAMES
from fsaavn_jax.protocol import TABLE_TITLES, Protocol, Row
from fsaavn_jax.run_files import atomic_write_text

LEVEL = 0.95
# Every metric an eval file may have: the paper's, then CMHM's (absent from older files).
ALL_METRICS = METRIC_NAMES + CMHM_METRIC_NAMES


def mean_ci(values: Sequence[float], level: float = LEVEL) -> tuple[float, float]:
    """(mean, half-width of the Student-t ``level`` interval) of ``values``; the half-width is nan
    for fewer than two values (no interval without a spread estimate)."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        raise ValueError("mean_ci needs at least one value")
    if x.size < 2:
        return float(x.mean()), math.nan
    t = stats.t.ppf(0.5 + level / 2, df=x.size - 1)
    return float(x.mean()), float(t * x.std(ddof=1) / math.sqrt(x.size))


def row_dir(results_dir: str, row: Row) -> str:
    return os.path.join(results_dir, row.key)


def eval_files(results_dir: str, row: Row) -> list[str]:
    """The row's per-seed evaluation files, in seed order."""
    found = glob.glob(os.path.join(row_dir(results_dir, row), "eval-s*.json"))
    return sorted(found, key=lambda p: int(re.search(r"eval-s(\d+)\.json$", p).group(1)))


def is_complete(results_dir: str, row: Row, seeds: int) -> bool:
    return len(eval_files(results_dir, row)) >= (1 if row.random else seeds)


def _read_json(path: str) -> dict:
    try:
        with open(path) as fh:
            return json.load(fh)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON ({e})") from None


def row_values(results_dir: str, row: Row) -> dict[str, list[float]]:
    """Metric -> one value per seed (a trained row) or per trial (the random policy).

    Every metric of ``ALL_METRICS`` that all of the row's eval files have; DSPL and DSNA are left
    out when any file lacks them (older files), so that no cell averages over a part of the seeds.
    """
    reports = [_read_json(p) for p in eval_files(results_dir, row)]
    if not reports:
        return {}
    if row.random:
        trials = [t for r in reports for t in r["trials"]]
        return {m: [t[m] for t in trials] for m in ALL_METRICS if all(m in t for t in trials)}
    return {m: [r["metrics"][m]["mean"] for r in reports] for m in ALL_METRICS if all(m in r["metrics"] for r in reports)}


def seed_count(values: dict[str, list[float]]) -> int:
    """How many seeds (trials for the random policy) a ``row_values`` result holds; 0 for none."""
    return len(next(iter(values.values()))) if values else 0


def fmt_cell(values: Sequence[float], decimals: int = 3) -> str:
    """``mean ± h`` (``h`` the 95 % half-width), ``mean`` alone for one value, ``–`` for none."""
    if len(values) == 0:
        return "–"
    m, h = mean_ci(values)
    if math.isnan(m):
        return "nan"
    return f"{m:.{decimals}f}" if math.isnan(h) else f"{m:.{decimals}f} ± {h:.{decimals}f}"


_DECIMALS = {"SPLT": 3, "SSPLT": 3, "SRT": 3, "R_mean": 2, "NAT": 1, "SNAT": 3, "DTGT": 2, "NDTGT": 2, "DSPL": 3,
             "DSNA": 3}
_SPLIT_LABEL = {"telephone": "Telephone", "heard": "Multiple heard", "unheard": "Multiple unheard"}
_ENV_LABEL = {"replica": "Replica", "mp3d": "Matterport3D"}


def column_label(env: str, split: str) -> str:
    """A table column's family and sound split as the paper names them: "Replica Telephone"."""
    return f"{_ENV_LABEL.get(env, env)} {_SPLIT_LABEL.get(split, split)}"


def _table_cells(protocol: Protocol, table: str, results_dir: str, metrics: Sequence[str]):
    """(columns [(env, split)], lines [(label, {(env, split, metric): seed values}, seeds per column)]) of
    ``table``: one line per row label, in table order."""
    rows = protocol.rows(table)
    cols = list(dict.fromkeys((r.env, r.split) for r in rows))
    by = {(r.label, r.env, r.split): r for r in rows}
    lines = []
    for label in dict.fromkeys(r.label for r in rows):
        cells, ns = {}, []
        for e, s in cols:
            r = by.get((label, e, s))
            vals = row_values(results_dir, r) if r is not None else {}
            ns.append(seed_count(vals))
            cells.update({(e, s, m): vals.get(m, []) for m in metrics})
        lines.append((label, cells, ns))
    return cols, lines


def table_md(protocol: Protocol, table: str, results_dir: str, metrics: Sequence[str] = ("SPLT", "SSPLT", "SRT")) -> str:
    """One table of ``protocol``: a line per row (fusion/modality/encoder), a column per
    (family, sound split) x metric, each cell mean ± 95 % CI over the seeds; n = seeds found."""
    cols, lines = _table_cells(protocol, table, results_dir, metrics)
    head = ["row"] + [f"{column_label(e, s)} {m}" for e, s in cols for m in metrics] + ["n"]
    out = [f"**{TABLE_TITLES[table]}** ({protocol.name} protocol; mean ± 95 % CI over seeds, test scenes)", "",
           "| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for label, cells, ns in lines:
        row = [fmt_cell(cells[(e, s, m)], _DECIMALS.get(m, 3)) for e, s in cols for m in metrics]
        out.append(f"| {label} | " + " | ".join(row) + f" | {'/'.join(map(str, ns))} |")
    return "\n".join(out)


def table_tex(protocol: Protocol, table: str, results_dir: str, metrics: Sequence[str] = ("SPLT", "SSPLT", "SRT")) -> str:
    """``table_md``'s table as a LaTeX ``table*`` laid out like the paper's (a column group per
    family and sound split, ``mean $\\pm$ h`` cells, the best mean of each column in bold, ``--`` where
    a row has no seeds), with the protocol, the seeds and the interval in its caption."""
    cols, lines = _table_cells(protocol, table, results_dir, metrics)
    k = len(metrics)
    best = {}
    for e, s in cols:
        for m in metrics:
            means = [(mean_ci(cells[(e, s, m)])[0], i) for i, (_, cells, _) in enumerate(lines) if cells[(e, s, m)]]
            if len(means) > 1:  # ties: the first row
                sign = 1.0 if HIGHER_IS_BETTER.get(m, True) else -1.0
                best[(e, s, m)] = max(means, key=lambda t: (sign * t[0], -t[1]))[1]

    def cell(i, cells, key):
        text = fmt_cell(cells[key], _DECIMALS.get(key[2], 3)).replace("–", "--").replace(" ± ", " $\\pm$ ")
        return f"\\textbf{{{text}}}" if best.get(key) == i else text

    caption = (f"{TABLE_TITLES[table]}: the {protocol.name} protocol, test scenes; mean $\\pm$ half-width of the "
               f"Student-t 95 % interval over {protocol.seeds} seeds"
               + (", the random policy's over its trials" if any(r.random for r in protocol.rows(table)) else "")
               + " (docs/results.md).")
    body = [" & ".join([escape(label)] + [cell(i, cells, (e, s, m)) for e, s in cols for m in metrics]) + " \\\\"
            for i, (label, cells, _) in enumerate(lines)]
    return "\n".join([
        "\\begin{table*}[ht!]", "\\centering", f"\\caption{{{escape(caption)}}}",
        "\\resizebox{1.0\\linewidth}{!}{", "\\begin{tabular}{l|" + "|".join(["c" * k] * len(cols)) + "}", "\\hline",
        " & " + " & ".join(f"\\multicolumn{{{k}}}{{c}}{{{escape(column_label(e, s))}}}" for e, s in cols) + " \\\\",
        "Method & " + " & ".join(metric_header(m) for _ in cols for m in metrics) + " \\\\", "\\hline",
        *body, "\\hline", "\\end{tabular}", "}", "\\end{table*}", ""])


def has_metrics(protocol: Protocol, table: str, results_dir: str, metrics: Sequence[str]) -> bool:
    """Whether any row of ``table`` has every one of ``metrics`` in its eval files."""
    return any(set(metrics) <= set(row_values(results_dir, r)) for r in protocol.rows(table))


def walls_md(protocol: Protocol, tables: Sequence[str], results_dir: str) -> str:
    """Wall-clock per row, from each stored row.json's ``walls`` (what ``experiments/paper_tables.py``
    measured around each seed's training and evaluation): a line per row of ``tables`` with stored
    results, the hours of training of each seed as stored, marked where the seed was resumed part-way
    (then the figure covers only the part after resuming), the median evaluation minutes, and the CPUs
    recorded; "not recorded" for row.json files older than per-seed walls. "" where no row has a row.json."""
    lines = []
    seen = set()
    for t in tables:
        for r in protocol.rows(t):
            path = os.path.join(row_dir(results_dir, r), "row.json")
            if r.key in seen or not os.path.exists(path):
                continue
            seen.add(r.key)
            walls = _read_json(path).get("walls", {})
            column = column_label(r.env, r.split)
            if not walls:  # row.json files written before per-seed walls
                lines.append(f"| {r.label} | {column} | not recorded | not recorded | | |")
                continue
            train = []
            for part, w in sorted(walls.items()):
                h = f"{w['train_s'] / 3600:.2f}"
                resumed = w.get("resumed_from", 0.0) or 0.0
                train.append(f"{h} (from {resumed:.0%})" if resumed > 0 else h)
            evals = float(np.median([w["eval_s"] for w in walls.values()])) / 60
            cpus = sorted({w["cpu"] for w in walls.values() if w.get("cpu")})
            what = "all seeds in one program" if set(walls) == {"all"} else f"{len(walls)} seed(s)"
            lines.append(f"| {r.label} | {column} | {what} | {', '.join(train)} | {evals:.1f} | "
                         f"{'; '.join(cpus) if cpus else 'not recorded'} |")
    if not lines:
        return ""
    return "\n".join([
        f"**Wall-clock per row** ({protocol.name} protocol, from each row.json): hours of training per seed as "
        "stored (\"from k %\": resumed from a checkpoint k % of the way, the figure covers the rest), median minutes "
        "of evaluation per seed, and the CPUs recorded (one process per core unless the CPU says otherwise; "
        "docs/results-log.md says what else ran beside each).", "",
        "| row | column | trained as | training h per seed | evaluation min (median) | CPU |",
        "|---|---|---|---|---:|---|",
        *lines])


def write_tables(protocol: Protocol, tables: Sequence[str], results_dir: str, sections: Sequence[str] = ()) -> str:
    """Write ``results_dir/tables.md`` with every table (SPLT, SSPLT, SRT; then every metric of the
    controls, CMHM's DSPL and DSNA included; and DSPL and DSNA of each other table that has them),
    then ``sections`` (markdown: ``paper_reported.beside_md``, Tables 1-3 beside the paper's;
    ``claims.claims_md``, the paper's claims judged on these results,
    and ``seed_power.seeds_md``, the seeds they would need), and ``results_dir/tables.tex`` with each
    table's SPLT, SSPLT and SRT (``table_tex``); returns the markdown."""
    parts = [f"# Results: the {protocol.name} protocol", "",
             "Generated by `python experiments/paper_tables.py --protocol " + protocol.name + "` from the eval-s*.json "
             "files beside this one (docs/results.md explains the protocol).", ""]
    for t in tables:
        parts += [table_md(protocol, t, results_dir), ""]
        if t == "controls":
            parts += [table_md(protocol, t, results_dir, metrics=ALL_METRICS), ""]
        elif has_metrics(protocol, t, results_dir, CMHM_METRIC_NAMES):
            parts += [table_md(protocol, t, results_dir, metrics=CMHM_METRIC_NAMES), ""]
    for section in filter(None, sections):  # "" where a section has nothing for these tables
        parts += [section, ""]
    text = "\n".join(parts)
    os.makedirs(results_dir, exist_ok=True)
    # atomically: a sitting can end while a finishing seed's process rewrites them
    atomic_write_text(os.path.join(results_dir, "tables.md"), text)
    atomic_write_text(os.path.join(results_dir, "tables.tex"), "\n".join(table_tex(protocol, t, results_dir)
                                                                        for t in tables))
    return text
