"""The values the paper reports in its Table 1 (depth and sound; "averaged over 5 trials", its
Sec. 5 says, "5 test runs" its appendix captions), to set this project's results beside them.

Transcribed from the paper's Table 1 ("Overall performance comparison (STDEV <= 0.01) using depth
and sound input"): per row, per (family, sound split), (SPLT, SSPLT, SRT). The keys are the
protocol's row names: the step agents by fusion, the waypoint agents by agent.
"""

from __future__ import annotations

from scipy import stats

from fsaavn_jax.protocol import Protocol, Row
from fsaavn_jax.results import column_label, fmt_cell, mean_ci, row_values, seed_count

COLUMNS = (("replica", "telephone"), ("replica", "heard"), ("replica", "unheard"),
           ("mp3d", "telephone"), ("mp3d", "heard"), ("mp3d", "unheard"))
METRICS = ("SPLT", "SSPLT", "SRT")

# One line per row, the 18 numbers in the paper's column order (COLUMNS x METRICS).
_ROWS = {
    "fsa": (0.541, 0.635, 0.925, 0.438, 0.541, 0.812, 0.182, 0.316, 0.358,
            0.520, 0.585, 0.832, 0.438, 0.496, 0.844, 0.207, 0.299, 0.391),
    "concat": (0.531, 0.604, 0.892, 0.354, 0.462, 0.764, 0.152, 0.255, 0.317,
               0.454, 0.511, 0.797, 0.431, 0.475, 0.818, 0.180, 0.254, 0.350),
    "emul": (0.493, 0.597, 0.861, 0.430, 0.522, 0.770, 0.168, 0.304, 0.326,
             0.457, 0.523, 0.801, 0.433, 0.481, 0.821, 0.182, 0.258, 0.355),
    "em": (0.487, 0.592, 0.816, 0.435, 0.531, 0.796, 0.154, 0.258, 0.319,
           0.481, 0.543, 0.817, 0.435, 0.492, 0.832, 0.183, 0.266, 0.375),
    "cmhm": (0.335, 0.338, 0.791, 0.259, 0.302, 0.692, 0.121, 0.202, 0.314,
             0.114, 0.125, 0.606, 0.086, 0.099, 0.528, 0.052, 0.085, 0.267),
    "avwan": (0.218, 0.224, 0.764, 0.220, 0.271, 0.533, 0.010, 0.189, 0.233,
              0.111, 0.114, 0.409, 0.012, 0.034, 0.093, 0.010, 0.043, 0.057),
}

TABLE1: dict[tuple[str, str, str, str], float] = {
    (name, env, split, metric): values[3 * c + k]
    for name, values in _ROWS.items()
    for c, (env, split) in enumerate(COLUMNS)
    for k, metric in enumerate(METRICS)
}


def reported(name: str, env: str, split: str, metric: str) -> float | None:
    """The paper's Table 1 value for row ``name`` ("fsa", "concat", "emul", "em", "cmhm",
    "avwan"), or None where the paper has none (another reading of Eq. 1, another metric)."""
    return TABLE1.get((name, env, split, metric))


def reported_for(row: Row, metric: str) -> float | None:
    """The paper's Table 1 value for a protocol row: rows with the CNN encoder, depth and binaural
    audio only (the table's setting), whichever audio source trained them; None for any other."""
    if row.random or row.encoder != "cnn" or row.modality != "depth" or row.hearing != "binaural":
        return None
    return reported(row.agent if row.waypoint else row.fusion, row.env, row.split, metric)


def _short(row: Row) -> str:
    """A row's method as the order lines name it: "FSA", "Concat", "AV-WaN"."""
    name = row.label.split(",")[0]
    return name[name.index("(") + 1: name.rindex(")")] if "(" in name else name


def beside_md(protocol: Protocol, results_dir: str) -> str:
    """The protocol's Table 1 rows that the paper reports, its values beside this protocol's (seed mean ± 95 % CI),
    one markdown table per (family, sound split) column, then each metric's order of the rows in both (best
    first; only rows with stored seeds). "" where the protocol has no such row. Absolute values are not
    comparable across protocols (the paper trains 30M env steps at 128 px); the order is what a reduced
    protocol can compare."""
    rows = [r for r in protocol.rows("table1") if reported_for(r, "SRT") is not None]
    if not rows:
        return ""
    lines = [f"**Table 1 beside the paper's** ({protocol.name} protocol against the paper's Table 1, depth and "
             "sound; here: mean ± 95 % CI over seeds, test scenes). The protocols differ in budget and view size, so "
             "compare the order of the rows, not their values; the order is of seed means, untested (the claims "
             "below say which differences are beyond noise).", ""]
    for env, split in dict.fromkeys((r.env, r.split) for r in rows):
        col = [r for r in rows if (r.env, r.split) == (env, split)]
        values = {r: row_values(results_dir, r) for r in col}
        lines += [f"*{column_label(env, split)}*", "",
                  "| row | " + " | ".join(f"{m} paper | {m} here" for m in METRICS) + " | seeds |",
                  "|---|" + "---:|" * (2 * len(METRICS) + 1)]
        for r in col:
            cells = [f"{reported_for(r, m):.3f} | {fmt_cell(values[r].get(m, []))}" for m in METRICS]
            lines.append(f"| {r.label.split(',')[0]} | " + " | ".join(cells) + f" | {seed_count(values[r])} |")
        lines.append("")
        seeded = [r for r in col if seed_count(values[r])]
        for m in METRICS:
            if len(seeded) < 2:
                break
            paper = [reported_for(r, m) for r in seeded]
            here = [mean_ci(values[r][m])[0] for r in seeded]
            order = lambda v: " > ".join(_short(r) for _, r in sorted(zip(v, seeded), key=lambda p: -p[0]))  # noqa: E731
            tau = stats.kendalltau(paper, here).statistic
            lines.append(f"- {m}, best first: paper {order(paper)}; here {order(here)} (Kendall's tau {tau:+.2f} "
                         f"over {len(seeded)} rows)")
        lines.append("")
    return "\n".join(lines).rstrip("\n")
