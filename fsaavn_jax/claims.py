"""The paper's claims, tested on a protocol's stored results: reproduced, not reproduced, within noise.

The paper draws three conclusions from its tables (Sec. 5):

* Table 1: "FSAAVN using FSA fusion constantly performs the best ... in all splitting settings",
  against SoundSpaces (Concat), SoundSpaces-EMul, SoundSpaces-EM, CMHM and AV-WaN. The other
  readings of Eq. 1 (``fsa2``, ``fsa-cat``, ``fsa4``, ``fsa8``) are this project's, not rivals
  in the paper's claim, so they are left out of it; the same claim is judged with each of them as
  the claimed row instead of the literal ``fsa`` (``fsa-best-<reading>``): does the claim hold
  under another reading of the paper's equation?
* Table 2: "depth works the best with sound input", against RGB, RGBD and blind, for each fusion.
* Table 3: the CNN encoder is the best choice (with Concat), against ViTScratch-V and Capsule-V.

Each claim is judged per column (family, sound split), per metric (SPLT, SSPLT, SRT), and for
Table 2 per fusion. For each rival, the difference of the seed means, claimed minus rival, gets
Welch's 95 % interval (unequal variances, Welch-Satterthwaite degrees of freedom): ``better``
when the interval lies above 0, ``worse`` below 0, ``within noise`` when it holds 0. A claim is

* **reproduced** when the claimed row is better than every rival,
* **not reproduced** when it is worse than any rival,
* **within noise** when it is worse than none and not better than all,

and **open** while any of its rows has fewer seeds than the protocol's: its intervals are shown
(from 2 seeds on) but no verdict is drawn. One exception: a rival better than the claimed row, both
with the protocol's seeds, settles the claim as not reproduced whatever the other rows show (no
other row can make the claimed one best). Every metric here is higher-is-better.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Sequence

import numpy as np
from scipy import stats

from fsaavn_jax.protocol import TABLE1_READINGS, Protocol, Row
from fsaavn_jax.results import LEVEL, column_label, row_values, seed_count

METRICS = ("SPLT", "SSPLT", "SRT")
PAPER_TABLE1_FUSIONS = ("concat", "emul", "em")


@dataclasses.dataclass(frozen=True)
class Claim:
    """One conclusion of the paper over one table.

    Attributes:
      key, text: a short name, and the claim as the paper states it.
      table: the protocol table it is judged on.
      claimed: whether a row of the table is the one claimed best.
      rival: whether a row of the table is one it is claimed to beat.
      group: the rows compared with each other (a column; for Table 2 a column and a fusion).
      name: what tells a row from the others of its group, for the results page.
    """

    key: str
    text: str
    table: str
    claimed: Callable[[Row], bool]
    rival: Callable[[Row], bool]
    group: Callable[[Row], tuple]
    name: Callable[[Row], str]

    def column(self, row: Row) -> str:
        """The group of ``row`` as the results page names it: its column (family and sound split), and
        in Table 2, whose groups are per fusion, the fusion too."""
        column = column_label(row.env, row.split)
        return f"{column}, {row.method}" if self.table == "table2" else column


def _fsa_best(fusion: str, text: str) -> Claim:
    """Table 1's claim with Eq. 1 read as ``fusion``, against the paper's five rivals."""
    return Claim("fsa-best" if fusion == "fsa" else f"fsa-best-{fusion}", text, "table1",
                 claimed=lambda r: r.agent == "fsaavn" and r.fusion == fusion,
                 rival=lambda r: r.agent != "fsaavn" or r.fusion in PAPER_TABLE1_FUSIONS,
                 group=lambda r: (r.env, r.split), name=lambda r: r.method)


CLAIMS = (
    _fsa_best("fsa", "FSA fusion performs best (Table 1)"),
    *(_fsa_best(f, f"FSA fusion performs best, Eq. 1 read as {f} (Table 1, docs/fusion.md)") for f in TABLE1_READINGS),
    Claim("depth-best", "depth works best with sound (Table 2)", "table2",
          claimed=lambda r: r.modality == "depth", rival=lambda r: r.modality != "depth",
          group=lambda r: (r.env, r.split, r.fusion), name=lambda r: r.modality),
    Claim("cnn-best", "the CNN encoder works best (Table 3, Concat)", "table3",
          claimed=lambda r: r.encoder == "cnn", rival=lambda r: r.encoder != "cnn",
          group=lambda r: (r.env, r.split), name=lambda r: r.encoder),
)


@dataclasses.dataclass(frozen=True)
class Difference:
    """claimed - rival on one metric: the two rows' seed values, the difference of their means and
    its Welch interval."""

    rival: Row
    mine: tuple[float, ...]  # the claimed row's seeds
    theirs: tuple[float, ...]  # the rival's
    diff: float
    low: float  # nan when either row has fewer than 2 seeds
    high: float
    complete: bool = False  # both rows have the protocol's seeds

    @property
    def n_claimed(self) -> int:
        return len(self.mine)

    @property
    def n_rival(self) -> int:
        return len(self.theirs)

    @property
    def outcome(self) -> str:
        if math.isnan(self.low):
            return "untested"
        if self.low > 0:
            return "better"
        if self.high < 0:
            return "worse"
        return "within noise"


def welch_interval(a: Sequence[float], b: Sequence[float], level: float = LEVEL) -> tuple[float, float, float]:
    """(mean(a) - mean(b), low, high): Welch's ``level`` interval for the difference of means.

    Standard error sqrt(s_a^2/n_a + s_b^2/n_b), Student-t quantile at the Welch-Satterthwaite
    degrees of freedom. Two rows with no spread at all give a zero-width interval. low/high are nan
    unless both have at least 2 values.
    """
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.size == 0 or y.size == 0:
        raise ValueError("welch_interval needs at least one value on each side")
    d = float(x.mean() - y.mean())
    if x.size < 2 or y.size < 2:
        return d, math.nan, math.nan
    va, vb = x.var(ddof=1) / x.size, y.var(ddof=1) / y.size
    se = math.sqrt(va + vb)
    if se == 0.0:
        return d, d, d
    dof = (va + vb) ** 2 / (va**2 / (x.size - 1) + vb**2 / (y.size - 1))
    h = float(stats.t.ppf(0.5 + level / 2, df=dof)) * se
    return d, d - h, d + h


def verdict(diffs: Sequence[Difference], complete: bool) -> str:
    """The claim's verdict from its differences against every rival (see the module docstring);
    ``complete``: every row of the comparison has the protocol's seeds."""
    if any(d.outcome == "worse" and d.complete for d in diffs):
        return "not reproduced"
    if not complete:
        return "open"
    outcomes = [d.outcome for d in diffs]  # complete: every difference is, so none is worse
    if outcomes and all(o == "better" for o in outcomes):
        return "reproduced"
    return "within noise"


@dataclasses.dataclass(frozen=True)
class Judgement:
    """One claim in one group on one metric."""

    claim: Claim
    claimed: Row
    metric: str
    diffs: tuple[Difference, ...]
    verdict: str
    missing: tuple[Row, ...]  # rows with fewer than the protocol's seeds (the claimed one included)


def judge(protocol: Protocol, claim: Claim, results_dir: str, metrics: Sequence[str] = METRICS) -> list[Judgement]:
    """Every (group, metric) judgement of ``claim`` on the results stored in ``results_dir``."""
    rows = protocol.rows(claim.table)
    out = []
    for claimed in (r for r in rows if claim.claimed(r)):
        rivals = [r for r in rows if claim.rival(r) and claim.group(r) == claim.group(claimed)]
        values = {r.key: row_values(results_dir, r) for r in [claimed, *rivals]}
        missing = tuple(r for r in [claimed, *rivals] if seed_count(values[r.key]) < protocol.seeds)
        for m in metrics:
            mine = values[claimed.key].get(m, [])
            diffs = []
            for r in rivals:
                theirs = values[r.key].get(m, [])
                if mine and theirs:
                    full = min(len(mine), len(theirs)) >= protocol.seeds
                    diffs.append(Difference(r, tuple(mine), tuple(theirs), *welch_interval(mine, theirs), complete=full))
            out.append(Judgement(claim, claimed, m, tuple(diffs), verdict(diffs, not missing), missing))
    return out


def _fmt_diff(claim: Claim, d: Difference) -> str:
    name = claim.name(d.rival)
    if math.isnan(d.low):
        return f"{name} {d.diff:+.3f} ({d.n_claimed}/{d.n_rival} seeds)"
    return f"{name} {d.diff:+.3f} [{d.low:+.3f}, {d.high:+.3f}] {d.outcome} ({d.n_claimed}/{d.n_rival})"


def claims_md(protocol: Protocol, tables: Sequence[str], results_dir: str) -> str:
    """The claims of ``tables`` as a markdown table: one line per claim, group and metric; "" where
    ``tables`` hold no claim (the controls)."""
    claims = [c for c in CLAIMS if c.table in tables]
    if not claims:
        return ""
    lines = [f"**The paper's claims** ({protocol.name} protocol): claimed row minus each rival, difference of seed "
             "means with Welch's 95 % interval; `better`/`worse` where the interval excludes 0 (fsaavn_jax/claims.py). "
             f"A claim stays open until each of its rows has {protocol.seeds} seeds.", "",
             "| claim | column | metric | verdict | claimed row minus rival |", "|---|---|---|---|---|"]
    for claim in claims:
        for j in judge(protocol, claim, results_dir):
            column = claim.column(j.claimed)
            against = "; ".join(_fmt_diff(claim, d) for d in j.diffs) or "no rival has results yet"
            status = j.verdict if j.verdict != "open" else f"open: {len(j.missing)} row(s) short of {protocol.seeds} seeds"
            lines.append(f"| {claim.text} | {column} | {j.metric} | {status} | {against} |")
    return "\n".join(lines)
