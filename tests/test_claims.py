"""The paper's claims judged on stored results: Welch's interval against scipy, verdicts on hand-made seeds."""

import math

import pytest
from scipy import stats

from fsaavn_jax import protocol as protocols
from fsaavn_jax.claims import CLAIMS, Difference, claims_md, judge, verdict, welch_interval
from fsaavn_jax.protocol import Row


def test_welch_interval_is_scipys_unequal_variance_interval():
    a, b = [0.70, 0.76, 0.85], [0.40, 0.52, 0.47, 0.61]
    d, low, high = welch_interval(a, b)
    ci = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert d == pytest.approx(sum(a) / 3 - sum(b) / 4)
    assert (low, high) == (pytest.approx(ci.low), pytest.approx(ci.high))
    assert welch_interval([0.5, 0.5], [0.2, 0.2]) == (pytest.approx(0.3), pytest.approx(0.3), pytest.approx(0.3))
    d, low, high = welch_interval([0.8], [0.2, 0.3])
    assert d == pytest.approx(0.55) and math.isnan(low) and math.isnan(high)
    with pytest.raises(ValueError, match="at least one value"):
        welch_interval([], [0.1])


def _diff(low, high, complete=True):
    seeds = (0.0, 0.0, 0.0)  # the verdict reads only the interval
    return Difference(Row("replica", "telephone", fusion="concat"), seeds, seeds, (low + high) / 2, low, high, complete)


def test_verdict_rules():
    better, worse, noise = _diff(0.01, 0.2), _diff(-0.3, -0.05), _diff(-0.1, 0.1)
    assert [better.outcome, worse.outcome, noise.outcome] == ["better", "worse", "within noise"]
    assert _diff(math.nan, math.nan).outcome == "untested"
    assert verdict([better, better], complete=True) == "reproduced"
    assert verdict([better, noise], complete=True) == "within noise"
    assert verdict([better, worse, noise], complete=True) == "not reproduced"
    assert verdict([better, better], complete=False) == "open"
    # a complete comparison the claimed row loses settles it; one short of seeds does not
    assert verdict([worse, better], complete=False) == "not reproduced"
    assert verdict([_diff(-0.3, -0.05, complete=False), better], complete=False) == "open"
    assert verdict([], complete=True) == "within noise"  # nothing to beat is not a reproduction




def test_fsa_claim_on_stored_seeds(tmp_path, store_seeds):
    p = protocols.get("cpu")
    claim = next(c for c in CLAIMS if c.key == "fsa-best")
    tel = [r for r in p.rows("table1") if r.split == "telephone"]
    fsa = next(r for r in tel if r.agent == "fsaavn" and r.fusion == "fsa")
    rivals = [r for r in tel if claim.rival(r)]
    # the paper's five rivals; this project's other readings of Eq. 1 are not among them
    assert sorted(r.agent if r.agent != "fsaavn" else r.fusion for r in rivals) == ["avwan", "cmhm", "concat",
                                                                                     "em", "emul"]
    store_seeds(tmp_path, fsa, [0.80, 0.82, 0.84], others=0.1)
    for r in rivals:
        store_seeds(tmp_path, r, [0.40, 0.45, 0.50], others=0.1)
    srt = next(j for j in judge(p, claim, str(tmp_path)) if j.claimed.split == "telephone" and j.metric == "SRT")
    assert srt.verdict == "reproduced" and not srt.missing and len(srt.diffs) == 5
    assert srt.diffs[0].diff == pytest.approx(0.37)
    splt = next(j for j in judge(p, claim, str(tmp_path)) if j.claimed.split == "telephone" and j.metric == "SPLT")
    assert splt.verdict == "within noise"  # every seed 0.1: zero differences
    # one rival better than FSA: not reproduced; one rival short of seeds: open, intervals still shown
    store_seeds(tmp_path, rivals[0], [0.90, 0.92, 0.95], others=0.1)
    srt = next(j for j in judge(p, claim, str(tmp_path)) if j.claimed.split == "telephone" and j.metric == "SRT")
    assert srt.verdict == "not reproduced" and srt.diffs[0].outcome == "worse"
    (tmp_path / rivals[1].key / "eval-s2.json").unlink()
    srt = next(j for j in judge(p, claim, str(tmp_path)) if j.claimed.split == "telephone" and j.metric == "SRT")
    assert srt.verdict == "not reproduced" and srt.missing == (rivals[1],)  # Concat, complete, settles it
    text = claims_md(p, ["table1"], str(tmp_path))
    assert claims_md(p, ["controls"], str(tmp_path)) == ""  # the controls claim nothing
    line = next(t for t in text.splitlines() if "Replica Telephone | SRT" in t)
    assert "| not reproduced |" in line and "SoundSpaces (Concat) -0.103" in line and "worse" in line
    store_seeds(tmp_path, rivals[0], [0.40, 0.45, 0.50], others=0.1)  # Concat behind again: one short rival keeps it open
    srt = next(j for j in judge(p, claim, str(tmp_path)) if j.claimed.split == "telephone" and j.metric == "SRT")
    assert srt.verdict == "open"
    line = next(t for t in claims_md(p, ["table1"], str(tmp_path)).splitlines() if "Replica Telephone | SRT" in t)
    assert "open: 1 row(s) short of 3 seeds" in line


def test_each_reading_of_eq1_is_judged_against_the_same_rivals(tmp_path, store_seeds):
    p = protocols.get("cpu")
    claim = next(c for c in CLAIMS if c.key == "fsa-best-fsa2")
    tel = [r for r in p.rows("table1") if r.split == "telephone"]
    fsa2 = next(r for r in tel if claim.claimed(r))
    assert fsa2.fusion == "fsa2" and sum(map(claim.claimed, tel)) == 1
    rivals = [r for r in tel if claim.rival(r)]
    assert rivals == [r for r in tel if next(c for c in CLAIMS if c.key == "fsa-best").rival(r)]
    assert {c.key for c in CLAIMS} >= {"fsa-best", "fsa-best-fsa2", "fsa-best-fsa-cat", "fsa-best-fsa4", "fsa-best-fsa8"}
    store_seeds(tmp_path, fsa2, [0.94, 0.985, 0.97], others=0.1)
    store_seeds(tmp_path, rivals[0], [0.835, 0.885, 0.835], others=0.1)  # Concat
    srt = next(j for j in judge(p, claim, str(tmp_path)) if j.claimed.split == "telephone" and j.metric == "SRT")
    d = srt.diffs[0]
    # Welch by hand: means 0.965 and 0.851667, variances 0.000525 and 0.000833 over 3 each.
    se = math.sqrt(0.000525 / 3 + 0.000833333 / 3)
    dof = se**4 / ((0.000525 / 3) ** 2 / 2 + (0.000833333 / 3) ** 2 / 2)
    assert d.diff == pytest.approx(0.113333, abs=1e-5)
    assert d.low == pytest.approx(0.113333 - stats.t.ppf(0.975, dof) * se, abs=1e-4) and d.outcome == "better"
    assert srt.verdict == "open" and len(srt.missing) == 4  # EMul, EM, AV-WaN, CMHM have no results here


def test_depth_claim_compares_modalities_within_each_fusion(tmp_path):
    p = protocols.get("cpu")
    claim = next(c for c in CLAIMS if c.key == "depth-best")
    judgements = [j for j in judge(p, claim, str(tmp_path)) if j.metric == "SRT"]
    assert sorted(j.claimed.fusion for j in judgements) == ["concat", "fsa"]
    for j in judgements:
        assert j.verdict == "open" and j.diffs == ()  # nothing stored
        assert {r.modality for r in j.missing} == {"depth", "rgb", "rgbd", "blind"}
        assert {r.fusion for r in j.missing} == {j.claimed.fusion}


def test_plot_table_draws_the_stored_rows_and_refuses_an_empty_column(tmp_path, experiment, store_seeds):
    import numpy as np
    from PIL import Image

    plot_table = experiment("plot_table")
    p = protocols.get("cpu")
    tel = [r for r in p.rows("table1") if r.split == "telephone"]
    store_seeds(tmp_path, tel[0], [0.70, 0.76, 0.80], others=0.1)
    store_seeds(tmp_path, tel[1], [0.85], others=0.1)
    out = tmp_path / "t1.png"
    argv = ["--protocol", "cpu", "--table", "table1", "--results", str(tmp_path), "--out", str(out)]
    assert plot_table.main(argv) == 0
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert img.shape[1] > 800 and img.shape[0] > 200
    # the claimed row's bars are drawn in matplotlib's C1 orange (alpha 0.6 over white)
    orange = np.array([255, 178, 110])
    assert np.any(np.all(np.abs(img - orange) < 12, axis=-1))
    # the paper's values of FSA and Concat (Table 1) as red diamonds, none with --no-paper
    red = np.array([214, 39, 40])
    assert np.sum(np.all(np.abs(img - red) < 30, axis=-1)) > 50
    assert plot_table.main(argv + ["--no-paper"]) == 0
    img = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert not np.any(np.all(np.abs(img - red) < 30, axis=-1))
    with pytest.raises(SystemExit, match="no row of table1"):
        plot_table.main(argv[:-4] + ["--split", "unheard", "--results", str(tmp_path), "--out", str(out)])
