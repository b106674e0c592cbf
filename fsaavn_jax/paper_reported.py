"""The values the paper reports in its Tables 1-3 ("averaged over 5 trials", its Sec. 5 says, "5 test
runs" its appendix captions), to set this project's results beside them.

Transcribed from the paper: Table 1 ("Overall performance comparison (STDEV <= 0.01) using depth and
sound input"), Table 2 ("... of different vision modalities": FSA and Concat with RGBD, RGB and blind;
its depth rows are Table 1's) and Table 3 ("... of different visual/audio encoder backbones": Concat
with ViT-V, Capsule and ViTScratch-V; its CNN rows are Table 1's). Per row, per (family, sound
split), (SPLT, SSPLT, SRT). A row's setting names one paper value: Table 1 by fusion or waypoint
agent (CNN, depth), Table 2 by fusion and input (CNN), Table 3 by encoder (Concat, depth).
"""

from __future__ import annotations

from scipy import stats

from fsaavn_jax.protocol import TABLE_TITLES, Protocol, Row
from fsaavn_jax.results import column_label, fmt_cell, mean_ci, row_values, seed_count

COLUMNS = (("replica", "telephone"), ("replica", "heard"), ("replica", "unheard"),
           ("mp3d", "telephone"), ("mp3d", "heard"), ("mp3d", "unheard"))
METRICS = ("SPLT", "SSPLT", "SRT")
PAPER_TABLES = ("table1", "table2", "table3")

# One line per row, the 18 numbers in the paper's column order (COLUMNS x METRICS).
_TABLE1_ROWS = {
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
# Table 2's rows other than depth, by (fusion, input).
_TABLE2_ROWS = {
    ("fsa", "rgbd"): (0.532, 0.611, 0.837, 0.402, 0.485, 0.792, 0.185, 0.285, 0.349,
                      0.454, 0.510, 0.834, 0.440, 0.492, 0.827, 0.191, 0.281, 0.373),
    ("concat", "rgbd"): (0.527, 0.605, 0.835, 0.393, 0.475, 0.756, 0.182, 0.276, 0.339,
                         0.435, 0.502, 0.798, 0.412, 0.469, 0.809, 0.186, 0.277, 0.369),
    ("fsa", "rgb"): (0.530, 0.601, 0.872, 0.413, 0.500, 0.767, 0.166, 0.295, 0.305,
                     0.449, 0.505, 0.820, 0.393, 0.453, 0.781, 0.196, 0.270, 0.417),
    ("concat", "rgb"): (0.522, 0.593, 0.829, 0.386, 0.477, 0.741, 0.140, 0.260, 0.267,
                        0.397, 0.451, 0.815, 0.371, 0.429, 0.772, 0.193, 0.269, 0.375),
    ("fsa", "blind"): (0.470, 0.544, 0.833, 0.328, 0.425, 0.703, 0.141, 0.229, 0.294,
                       0.369, 0.424, 0.787, 0.339, 0.387, 0.766, 0.162, 0.241, 0.356),
    ("concat", "blind"): (0.472, 0.545, 0.839, 0.334, 0.425, 0.725, 0.142, 0.229, 0.331,
                          0.385, 0.443, 0.790, 0.319, 0.372, 0.724, 0.163, 0.257, 0.370),
}
# Table 3's rows other than the CNN, by this project's encoder name: the paper's "ViT-V" (pretrained
# weights) is "vit-v" with a weights file, its "ViTScratch-V" the same encoder without; its "Capsule"
# row (Concat, the capsule encoder on the views) is "capsule-v".
_TABLE3_ROWS = {
    "vit-v-pretrained": (0.521, 0.584, 0.871, 0.329, 0.415, 0.713, 0.138, 0.233, 0.304,
                         0.412, 0.465, 0.797, 0.012, 0.188, 0.027, 0.013, 0.170, 0.020),
    "capsule-v": (0.426, 0.503, 0.810, 0.262, 0.372, 0.580, 0.154, 0.278, 0.330,
                  0.317, 0.382, 0.742, 0.246, 0.302, 0.623, 0.178, 0.255, 0.445),
    "vit-v": (0.293, 0.375, 0.700, 0.220, 0.321, 0.529, 0.089, 0.199, 0.189,
              0.325, 0.388, 0.762, 0.265, 0.312, 0.691, 0.167, 0.232, 0.422),
}


def _by_column(rows: dict) -> dict:
    return {(name, env, split, metric): values[3 * c + k]
            for name, values in rows.items()
            for c, (env, split) in enumerate(COLUMNS)
            for k, metric in enumerate(METRICS)}


TABLE1: dict[tuple[str, str, str, str], float] = _by_column(_TABLE1_ROWS)
TABLE2: dict[tuple[tuple[str, str], str, str, str], float] = _by_column(_TABLE2_ROWS)
TABLE3: dict[tuple[str, str, str, str], float] = _by_column(_TABLE3_ROWS)


def reported(name: str, env: str, split: str, metric: str) -> float | None:
    """The paper's Table 1 value for row ``name`` ("fsa", "concat", "emul", "em", "cmhm",
    "avwan"), or None where the paper has none (another reading of Eq. 1, another metric)."""
    return TABLE1.get((name, env, split, metric))


def reported_for(row: Row, metric: str) -> float | None:
    """The paper's value for a protocol row's setting, whichever audio source trained it: Table 1's
    for the CNN with depth, Table 2's for the CNN with another input (FSA and Concat), Table 3's for
    Concat with depth and another encoder (a ViT-V row is the paper's ViTScratch-V: the protocols
    train it without pretrained weights). None for a setting the paper does not report (another
    reading of Eq. 1, the deaf control, the random policy, another metric)."""
    if row.random or row.hearing != "binaural":
        return None
    key = (row.env, row.split, metric)
    if row.encoder == "cnn" and row.modality == "depth":
        return reported(row.agent if row.waypoint else row.fusion, *key)
    if row.waypoint:
        return None
    if row.encoder == "cnn":
        return TABLE2.get(((row.fusion, row.modality), *key))
    if row.fusion == "concat" and row.modality == "depth":
        return TABLE3.get((row.encoder, *key))
    return None


def _short(row: Row, table: str) -> str:
    """A row's name in the order lines: "FSA", "AV-WaN"; "Concat rgb" in Table 2; "Capsule-V" in Table 3."""
    name = row.method
    method = name[name.index("(") + 1: name.rindex(")")] if "(" in name else name
    if table == "table2":
        return f"{method} {row.modality}"
    return row.table_label(table).split(", ")[1] if table == "table3" else method


def beside_md(protocol: Protocol, results_dir: str, table: str) -> str:
    """The rows of the protocol's ``table`` ("table1" | "table2" | "table3") that the paper reports, its values
    beside this protocol's (seed mean ± 95 % CI), one markdown table per (family, sound split) column, then each
    metric's order of the rows in both (best first; only rows with stored seeds) and Kendall's tau between the two
    orders. "" for the controls (they reproduce no table of the paper) and where the table has no such row.
    Absolute values are not comparable across protocols (the paper trains 30M env steps at 128 px); the order is
    what a reduced protocol can compare."""
    if table not in PAPER_TABLES:
        return ""
    rows = [r for r in protocol.rows(table) if reported_for(r, "SRT") is not None]
    if not rows:
        return ""
    title = TABLE_TITLES[table].split(":")[0]
    lines = [f"**{title} beside the paper's** ({protocol.name} protocol against the paper's {title}; here: mean ± "
             "95 % CI over seeds, test scenes). The protocols differ in budget and view size, so compare the order "
             "of the rows, not their values; the order is of seed means, untested (the claims below say which "
             "differences are beyond noise).", ""]
    for env, split in dict.fromkeys((r.env, r.split) for r in rows):
        col = [r for r in rows if (r.env, r.split) == (env, split)]
        values = {r: row_values(results_dir, r) for r in col}
        lines += [f"*{column_label(env, split)}*", "",
                  "| row | " + " | ".join(f"{m} paper | {m} here" for m in METRICS) + " | seeds |",
                  "|---|" + "---:|" * (2 * len(METRICS) + 1)]
        for r in col:
            cells = [f"{reported_for(r, m):.3f} | {fmt_cell(values[r].get(m, []))}" for m in METRICS]
            lines.append(f"| {r.table_label(table)} | " + " | ".join(cells) + f" | {seed_count(values[r])} |")
        lines.append("")
        seeded = [r for r in col if seed_count(values[r])]
        for m in METRICS:
            if len(seeded) < 2:
                break
            paper = [reported_for(r, m) for r in seeded]
            here = [mean_ci(values[r][m])[0] for r in seeded]
            order = lambda v: " > ".join(_short(r, table)  # noqa: E731
                                         for _, r in sorted(zip(v, seeded), key=lambda p: -p[0]))
            tau = stats.kendalltau(paper, here).statistic
            lines.append(f"- {m}, best first: paper {order(paper)}; here {order(here)} (Kendall's tau {tau:+.2f} "
                         f"over {len(seeded)} rows)")
        lines.append("")
    return "\n".join(lines).rstrip("\n")
