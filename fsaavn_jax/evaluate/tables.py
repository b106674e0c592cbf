"""The tables of evaluation reports (eval.json dicts): the appendix's Tables 5/6 in Markdown and
LaTeX, and a Table-1-style comparison of several runs; display names, formats and which way is
better."""

from __future__ import annotations

from typing import Sequence

from fsaavn_jax.latex import escape, metric_header
from fsaavn_jax.metrics import CMHM_METRIC_NAMES, HIGHER_IS_BETTER, METRIC_NAMES

# Display names of the paper's tables.
_FUSION_METHOD = {"fsa": "FSAAVN", "concat": "SoundSpaces", "emul": "SoundSpaces-EMul", "em": "SoundSpaces-EM",
                  "fsa2": "FSAAVN (2 tokens)"}
_FUSION_LABEL = {"fsa": "FSA", "concat": "Concat", "emul": "EMul", "em": "EM", "fsa2": "FSA2"}
_ENCODER_LABEL = {"vit-v": "ViT-V", "vit": "ViT", "capsule-v": "Capsule-V", "capsule": "Capsule"}
_VISION_LABEL = {"depth": "Depth", "rgb": "RGB", "rgbd": "RGBD", "blind": "Blind"}
_AUDIO_LABEL = {"telephone": "Telephone", "heard": "Multiple heard", "unheard": "Multiple unheard"}
_ENV_LABEL = {"replica": "Replica", "mp3d": "Matterport3D"}
# The decimals the appendix tables print (which way is better: metrics.HIGHER_IS_BETTER).
DECIMALS = {"SPLT": 3, "SSPLT": 3, "SRT": 3, "R_mean": 1, "NAT": 1, "SNAT": 3, "DTGT": 2, "NDTGT": 1, "DSPL": 3,
            "DSNA": 3}
TABLE1_METRICS = ("SPLT", "SSPLT", "SRT")

_COLUMN_ORDER = [(e, s) for e in ("replica", "mp3d") for s in ("telephone", "heard", "unheard")]


def method_name(fusion: str, encoder: str) -> str:
    """The row name the paper's tables give a (fusion, encoder) pair: FSAAVN, SoundSpaces-EM, ViT-V, ..."""
    if encoder == "cnn":
        return _FUSION_METHOD.get(fusion, fusion)
    base = _ENCODER_LABEL.get(encoder, encoder)
    return base if fusion == "concat" else f"{base}-{_FUSION_LABEL.get(fusion, fusion)}"


def fmt(metric: str, mean: float, std: float | None = None) -> str:
    """``0.541±0.004`` with the appendix's decimals for ``metric``."""
    d = DECIMALS.get(metric, 3)
    return f"{mean:.{d}f}" if std is None else f"{mean:.{d}f}±{std:.{d}f}"


def _arrow(metric: str) -> str:
    return "↑" if HIGHER_IS_BETTER[metric] else "↓"


def table_metrics(rows: Sequence[dict]) -> tuple[str, ...]:
    """The paper's 8 metrics, then CMHM's DSPL and DSNA when any of ``rows`` (eval.json dicts) has them."""
    return METRIC_NAMES + tuple(m for m in CMHM_METRIC_NAMES if any(m in r["metrics"] for r in rows))


def _cell(r: dict, m: str, dash: str = "–") -> str:
    """``mean±std`` of ``m`` in the report ``r``, or ``dash`` for a report without it (older eval files
    have no DSPL/DSNA)."""
    if m not in r["metrics"]:
        return dash
    return fmt(m, r["metrics"][m]["mean"], r["metrics"][m]["std"])


def appendix_table_md(rows: Sequence[dict]) -> str:
    """Markdown table like the appendix's Tables 5/6: Method, Vision, Audio, the 8 metrics as mean±std,
    then DSPL and DSNA where measured (``table_metrics``; a dash for a report without them).

    ``rows``: eval.json dicts. The best mean of each column is bold when there are several rows.
    """
    names = table_metrics(rows)
    head = ["Method", "Vision", "Audio"] + [f"{m} ({_arrow(m)})" for m in names]
    best = _best(rows, names)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 3 + "---:|" * len(names)]
    for r in rows:
        cells = [r["model"]["method"], _VISION_LABEL.get(r["model"]["modality"], r["model"]["modality"]),
                 _AUDIO_LABEL.get(r["sound_split"], r["sound_split"])]
        for m in names:
            v = _cell(r, m)
            cells.append(f"**{v}**" if len(rows) > 1 and best.get(m) == id(r) else v)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def appendix_table_tex(rows: Sequence[dict], caption: str) -> str:
    """The same table as LaTeX (``lll|cccccccc``, as the appendix, and ``|cc`` for DSPL and DSNA where
    measured; ``\\pm`` for ±)."""
    names = table_metrics(rows)
    best = _best(rows, names)
    head = " & ".join(["Method", "Vision", "Audio"] + [metric_header(m) for m in names])
    body = []
    for r in rows:
        cells = [escape(r["model"]["method"]), _VISION_LABEL.get(r["model"]["modality"], r["model"]["modality"]),
                 _AUDIO_LABEL.get(r["sound_split"], r["sound_split"])]
        for m in names:
            v = _cell(r, m, "--").replace("±", "$\\pm$")
            cells.append(f"\\textbf{{{v}}}" if len(rows) > 1 and best.get(m) == id(r) else v)
        body.append(" & ".join(cells) + " \\\\")
    extra = len(names) - len(METRIC_NAMES)
    spec = "lll|" + "c" * len(METRIC_NAMES) + ("|" + "c" * extra if extra else "")
    return "\n".join([
        "\\begin{table*}[ht!]", "\\centering", f"\\caption{{{escape(caption)}}}",
        "\\resizebox{1.0\\linewidth}{!}{", f"\\begin{{tabular}}{{{spec}}}", "\\hline", head + " \\\\", "\\hline",
        *body, "\\hline", "\\end{tabular}", "}", "\\end{table*}", ""])


def _best(rows: Sequence[dict], metrics: Sequence[str]) -> dict:
    """metric -> id() of the row with the best mean (ties: the first); rows lacking it are skipped."""
    out = {}
    for m in metrics:
        cands = [(r["metrics"][m]["mean"], i, r) for i, r in enumerate(rows) if m in r.get("metrics", {})]
        if cands:
            sign = -1.0 if HIGHER_IS_BETTER[m] else 1.0
            out[m] = id(min(cands, key=lambda c: (sign * c[0], c[1]))[2])
    return out



def compare_table(reports: Sequence[dict], metrics: Sequence[str] = TABLE1_METRICS, latex: bool = False) -> str:
    """One table like the paper's Table 1: rows are models, columns (dataset, sound split) x metrics,
    the best mean of each column in bold; a caption line gives the largest std, as Table 1's does."""
    cols = sorted({(r["env"], r["sound_split"]) for r in reports},
                  key=lambda c: _COLUMN_ORDER.index(c) if c in _COLUMN_ORDER else 99)
    row_keys: list[tuple] = []
    cell: dict[tuple, dict] = {}
    for r in reports:
        key = (r["model"]["method"], _FUSION_LABEL.get(r["model"]["fusion"], r["model"]["fusion"]),
               _VISION_LABEL.get(r["model"]["modality"], r["model"]["modality"]))
        if (key, r["env"], r["sound_split"]) in cell:  # the same model twice in a column: keep both, by run name
            key = key[:2] + (f"{key[2]} ({r['run_name']})",)
        if key not in row_keys:
            row_keys.append(key)
        cell[(key, r["env"], r["sound_split"])] = r
    best = {}
    for c in cols:
        col_reports = [cell[(k,) + c] for k in row_keys if (k,) + c in cell]
        best[c] = _best(col_reports, metrics)
    warnings = []
    for c in cols:
        sets = {(cell[(k,) + c]["episode_set"]["fingerprint"], tuple(cell[(k,) + c]["scenes"]),
                 cell[(k,) + c]["max_steps"]) for k in row_keys if (k,) + c in cell}
        if len(sets) > 1:
            warnings.append(f"warning: the {_ENV_LABEL.get(c[0], c[0])} {_AUDIO_LABEL.get(c[1], c[1])} runs were "
                            f"evaluated on different episode sets, scenes or step limits: not comparable")
    max_std = max((r["metrics"][m]["std"] for r in reports for m in metrics if m in r["metrics"]), default=0.0)
    splits = sorted({r["scene_split"] for r in reports})
    caption = (f"Overall performance comparison (STDEV <= {max_std:.3f}) on the {'/'.join(splits)} split, "
               f"mean over trials")

    def value(k, c, m):
        r = cell.get((k,) + c)
        if r is None or m not in r["metrics"]:  # no run there, or an older eval file without DSPL/DSNA
            return "–" if not latex else "--"
        v = fmt(m, r["metrics"][m]["mean"])
        if len([1 for kk in row_keys if (kk,) + c in cell]) > 1 and best[c].get(m) == id(r):
            return f"\\textbf{{{v}}}" if latex else f"**{v}**"
        return v

    if latex:
        spec = "l|l|l|" + "|".join("c" * len(metrics) for _ in cols)
        groups = " & ".join(f"\\multicolumn{{{len(metrics)}}}{{c|}}{{{_ENV_LABEL.get(e, e)} {_AUDIO_LABEL.get(s, s)}}}"
                            for e, s in cols)
        sub = " & ".join(metric_header(m) for _ in cols for m in metrics)
        lines = ["\\begin{table*}[t!]", "\\centering", f"\\caption{{{caption}}}", "\\resizebox{1\\linewidth}{!}{",
                 f"\\begin{{tabular}}{{{spec}}}", "\\hline", f"Model & Fusion & Vision & {groups} \\\\",
                 f" & & & {sub} \\\\", "\\hline"]
        for k in row_keys:
            lines.append(" & ".join([escape(x) for x in k] + [value(k, c, m) for c in cols for m in metrics]) + " \\\\")
        lines += ["\\hline", "\\end{tabular}", "}", "\\end{table*}"]
        return "\n".join(warnings + lines)
    head = ["Model", "Fusion", "Vision"] + [f"{_ENV_LABEL.get(e, e)} {_AUDIO_LABEL.get(s, s)} {m} ({_arrow(m)})"
                                            for e, s in cols for m in metrics]
    lines = [caption + ".", "", "| " + " | ".join(head) + " |", "|---|---|---|" + "---:|" * (len(cols) * len(metrics))]
    for k in row_keys:
        lines.append("| " + " | ".join(list(k) + [value(k, c, m) for c in cols for m in metrics]) + " |")
    return "\n".join(warnings + lines)
