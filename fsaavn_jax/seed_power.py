"""How many seeds a comparison of two rows needs: the power of the two-sample t-test, from the seed
spread a protocol's stored results show.

``claims.py`` says whether a difference is resolved by the seeds there are; this module says how
many it would take. For two rows of n seeds each whose seed values spread with standard deviation
``sd``, the two-sided two-sample t-test at 95 % (pooled variance, 2n - 2 degrees of freedom) finds
a true difference ``d`` with probability

    power(d) = P(|T| > t_{0.975, 2n-2}),  T ~ noncentral t(2n - 2, d / (sd sqrt(2 / n)))

(exact, from scipy's noncentral t). With equal seeds and equal spreads this is the test behind
Welch's interval in ``claims.py``; with unequal spreads Welch's is a little wider, so the figures
here are a lower bound on the seeds needed. ``sd`` is the pooled sample deviation of the two rows:
from 2-3 seeds it is itself uncertain by a factor of about 2, so read the seed counts as orders of
magnitude, not as a budget to the seed.

``seeds_md`` puts the paper's claims (Tables 1-3, ``claims.CLAIMS`` with the literal Eq. 1) beside
this: for each claimed row and rival with at least 2 seeds each, the pooled deviation, the
smallest difference the protocol's seeds find 4 times in 5, the seeds per row the observed
difference would need, and the same for the difference the paper reports between the two rows
(its Tables 1-3, ``paper_reported``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np
from scipy import optimize, stats

from fsaavn_jax import paper_reported
from fsaavn_jax.claims import CLAIMS, Claim, judge
from fsaavn_jax.protocol import Protocol, Row
from fsaavn_jax.results import LEVEL

TARGET_POWER = 0.8  # the usual planning figure: a real difference found 4 times in 5
MOST_SEEDS = 1000  # seeds_needed gives up above this (None: effectively not resolvable)
PLANNED = ("fsa-best", "depth-best", "cnn-best")  # the claims planned: the literal Eq. 1 row against its rivals


def pooled_sd(a: Sequence[float], b: Sequence[float]) -> float:
    """sqrt(((n_a - 1) s_a^2 + (n_b - 1) s_b^2) / (n_a + n_b - 2)), s the ddof-1 deviation; nan
    unless both have at least 2 values."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.size < 2 or y.size < 2:
        return math.nan
    return math.sqrt(((x.size - 1) * x.var(ddof=1) + (y.size - 1) * y.var(ddof=1)) / (x.size + y.size - 2))


def power(diff: float, sd: float, n: int, level: float = LEVEL) -> float:
    """Probability that the two-sided two-sample t-test at ``level`` finds a true difference
    ``diff`` between two rows of ``n`` seeds each with seed deviation ``sd`` (module docstring)."""
    if n < 2:
        raise ValueError(f"power needs at least 2 seeds per row, got n={n}")
    df = 2 * n - 2
    crit = float(stats.t.ppf(0.5 + level / 2, df))
    if sd == 0.0:
        return 1.0 if diff != 0.0 else 1.0 - level
    ncp = abs(diff) / (sd * math.sqrt(2.0 / n))
    upper, lower = float(stats.nct.sf(crit, df, ncp)), float(stats.nct.cdf(-crit, df, ncp))
    # scipy's noncentral t gives nan far in its tails (ncp of 10 and more): there the upper tail
    # is all but 1 and the lower all but 0.
    if math.isnan(upper):
        upper = 1.0 if ncp > crit else 0.0
    if math.isnan(lower):
        lower = 0.0
    return min(1.0, upper + lower)


def seeds_needed(diff: float, sd: float, target: float = TARGET_POWER, level: float = LEVEL,
                 most: int = MOST_SEEDS) -> int | None:
    """The fewest seeds per row (at least 2) at which ``power(diff, sd, n) >= target``; None if
    more than ``most`` (a zero difference is never resolved)."""
    if power(diff, sd, most, level) < target:
        return None
    lo, hi = 2, most  # power rises with n: bisect for the first n that reaches the target
    if power(diff, sd, lo, level) >= target:
        return lo
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if power(diff, sd, mid, level) >= target:
            hi = mid
        else:
            lo = mid
    return hi


def detectable(sd: float, n: int, target: float = TARGET_POWER, level: float = LEVEL) -> float:
    """The smallest true difference that two rows of ``n`` seeds with deviation ``sd`` resolve with
    probability ``target``: the inverse of ``power`` in the difference."""
    if sd == 0.0:
        return 0.0
    top = sd
    while power(top, sd, n, level) < target:  # bracket the root: power rises with the difference
        top *= 2.0
    return float(optimize.brentq(lambda d: power(d, sd, n, level) - target, 0.0, top, xtol=1e-9 * sd))


@dataclasses.dataclass(frozen=True)
class Plan:
    """One claimed row against one rival on one metric: what its seeds resolve and what it needs."""

    claim: Claim
    claimed: Row
    rival: Row
    metric: str
    n_claimed: int
    n_rival: int
    diff: float  # claimed minus rival, seed means
    sd: float  # pooled seed deviation
    detectable: float  # smallest difference found with TARGET_POWER at the protocol's seeds per row
    seeds_for_diff: int | None  # seeds per row to find ``diff`` with TARGET_POWER
    paper_diff: float | None  # claimed minus rival in the paper's Table 1 (None elsewhere)
    seeds_for_paper: int | None


def planned_claims(tables: Sequence[str]) -> list[Claim]:
    """The claims of ``tables`` that ``plans`` plans for (``PLANNED``)."""
    return [c for c in CLAIMS if c.table in tables and c.key in PLANNED]


def plans(protocol: Protocol, tables: Sequence[str], results_dir: str) -> list[Plan]:
    """A ``Plan`` for every claimed row and rival of the paper's claims (the literal Eq. 1) in
    ``tables`` where both rows have at least 2 seeds."""
    out = []
    for claim in planned_claims(tables):
        for j in judge(protocol, claim, results_dir):
            for d in j.diffs:
                sd = pooled_sd(d.mine, d.theirs)
                if math.isnan(sd):
                    continue
                a = paper_reported.reported_for(j.claimed, j.metric)
                b = paper_reported.reported_for(d.rival, j.metric)
                paper = None if a is None or b is None else round(a - b, 6)
                out.append(Plan(claim, j.claimed, d.rival, j.metric, d.n_claimed, d.n_rival, d.diff, sd,
                                detectable(sd, protocol.seeds), seeds_needed(d.diff, sd),
                                paper, None if paper is None else seeds_needed(paper, sd)))
    return out


def _seeds(n: int | None) -> str:
    return f"> {MOST_SEEDS}" if n is None else f"{n:,}"


def seeds_md(protocol: Protocol, tables: Sequence[str], results_dir: str) -> str:
    """The ``plans`` of ``tables`` as a markdown table (fsaavn_jax/seed_power.py); "" where ``tables``
    hold none of the claims it plans for (the controls)."""
    if not planned_claims(tables):
        return ""
    lines = [f"**Seeds to resolve the claims** ({protocol.name} protocol): for the claimed row and each rival, the "
             f"pooled seed deviation of the two; the smallest difference {protocol.seeds} seeds per row find with "
             f"power {TARGET_POWER:.0%} (two-sided t-test, 95 %); the seeds per row that power needs for the "
             "observed difference and for the paper's (its Tables 1-3). Deviations from 2-3 seeds are uncertain by "
             "about 2x: read the seed counts as orders of magnitude (fsaavn_jax/seed_power.py).", "",
             "| claim | column | metric | claimed vs rival | seeds | difference | pooled sd "
             f"| found at {protocol.seeds} seeds | seeds for it | paper's difference | seeds for the paper's |",
             "|---|---|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for p in plans(protocol, tables, results_dir):
        column = p.claim.column(p.claimed)
        paper = "–" if p.paper_diff is None else f"{p.paper_diff:+.3f}"
        paper_n = "–" if p.paper_diff is None else _seeds(p.seeds_for_paper)
        lines.append(f"| {p.claim.text} | {column} | {p.metric} | {p.claim.name(p.claimed)} vs {p.claim.name(p.rival)} "
                     f"| {p.n_claimed}/{p.n_rival} | {p.diff:+.3f} | {p.sd:.3f} | {p.detectable:.3f} "
                     f"| {_seeds(p.seeds_for_diff)} | {paper} | {paper_n} |")
    if len(lines) == 4:
        lines.append("| no claimed row and rival have 2 seeds each yet | | | | | | | | | | |")
    return "\n".join(lines)
