"""Seeds a comparison needs: the t-test's power against textbook sample sizes and a simulation, its
inverse, and the table over hand-made stored seeds."""

import math

import numpy as np
import pytest
from scipy import stats

from fsaavn_jax import protocol as protocols
from fsaavn_jax.seed_power import detectable, pooled_sd, power, seeds_md, seeds_needed


def test_sample_sizes_match_the_textbook_two_sample_t_test():
    # Cohen's effect sizes at alpha 0.05 two-sided, power 0.8: 64 per group for d = 0.5, 26 for
    # 0.8, 17 for 1.0 (the standard two-sample t-test tables).
    assert seeds_needed(0.5, 1.0) == 64
    assert seeds_needed(0.8, 1.0) == 26
    assert seeds_needed(1.0, 1.0) == 17
    assert power(1.0, 1.0, 17) == pytest.approx(0.807, abs=1e-3)
    assert power(1.0, 1.0, 16) < 0.8 <= power(1.0, 1.0, 17)
    assert seeds_needed(-0.5, 1.0) == 64  # two-sided: the sign does not matter
    assert seeds_needed(0.01, 1.0) is None  # more than MOST_SEEDS
    assert seeds_needed(0.0, 1.0) is None and seeds_needed(0.1, 0.0) == 2
    assert power(0.0, 1.0, 5) == pytest.approx(0.05, abs=1e-9)  # no difference: the test's level
    with pytest.raises(ValueError, match="at least 2 seeds"):
        power(1.0, 1.0, 1)


def test_power_is_the_rejection_rate_of_scipys_t_test():
    rng = np.random.default_rng(7)
    for n, d in ((3, 2.0), (5, 1.2)):
        a = rng.normal(d, 1.0, (40_000, n))
        b = rng.normal(0.0, 1.0, (40_000, n))
        rate = float(np.mean(stats.ttest_ind(a, b, axis=1).pvalue < 0.05))
        assert rate == pytest.approx(power(d, 1.0, n), abs=0.01)


def test_detectable_inverts_power_and_far_tails_stay_finite():
    for sd, n in ((0.05, 3), (0.02, 5), (1.0, 17)):
        d = detectable(sd, n)
        assert power(d, sd, n) == pytest.approx(0.8, abs=1e-6)
        assert power(0.9 * d, sd, n) < 0.8 < power(1.1 * d, sd, n)
    assert detectable(1.0, 17) == pytest.approx(0.991, abs=2e-3)
    assert detectable(0.0, 3) == 0.0
    assert power(30.0, 1.0, 17) == 1.0  # noncentrality ~87, where scipy's nct alone gives nan


def test_pooled_sd_by_hand():
    a, b = [0.70, 0.76, 0.85], [0.40, 0.52, 0.47, 0.61]
    by_hand = math.sqrt((2 * np.var(a, ddof=1) + 3 * np.var(b, ddof=1)) / 5)
    assert pooled_sd(a, b) == pytest.approx(by_hand)
    assert math.isnan(pooled_sd([0.5], [0.1, 0.2]))




def test_seeds_table_on_stored_seeds(tmp_path, store_seeds):
    p = protocols.get("cpu")
    assert "no claimed row and rival have 2 seeds" in seeds_md(p, ["table1"], str(tmp_path))
    assert seeds_md(p, ["controls"], str(tmp_path)) == ""  # no claim there: no section at all
    unheard = [r for r in p.rows("table1") if r.split == "unheard"]
    fsa = next(r for r in unheard if r.agent == "fsaavn" and r.fusion == "fsa")
    concat = next(r for r in unheard if r.agent == "fsaavn" and r.fusion == "concat")
    emul = next(r for r in unheard if r.agent == "fsaavn" and r.fusion == "emul")
    store_seeds(tmp_path, fsa, [0.20, 0.25, 0.30])
    store_seeds(tmp_path, concat, [0.10, 0.15, 0.20])
    store_seeds(tmp_path, emul, [0.3])  # one seed: no deviation, no line
    lines = [t for t in seeds_md(p, ["table1"], str(tmp_path)).splitlines() if "| SRT |" in t]
    assert len(lines) == 1
    cells = [c.strip() for c in lines[0].split("|")[1:-1]]
    sd = 0.05  # both rows' seeds deviate by 0.05
    assert cells[4] == "3/3" and float(cells[5]) == pytest.approx(0.1) and float(cells[6]) == pytest.approx(sd)
    assert float(cells[7]) == pytest.approx(detectable(sd, 3), abs=1e-3)
    assert cells[8] == str(seeds_needed(0.1, sd))
    assert float(cells[9]) == pytest.approx(0.358 - 0.317)  # the paper's unheard SRT, FSA minus Concat
    assert cells[10] == str(seeds_needed(0.358 - 0.317, sd))


def test_table2_plans_name_their_fusion_as_the_claims_do(tmp_path, store_seeds):
    # Table 2 is judged per fusion: without the fusion named, FSA's and Concat's "depth vs rgb" lines
    # would read the same. The seed plan names each group as the claims table does (Claim.column).
    from fsaavn_jax.claims import claims_md

    p = protocols.get("cpu")
    for r in p.rows("table2"):
        if r.modality in ("depth", "rgb") and r.fusion in ("fsa", "concat"):
            store_seeds(tmp_path, r, [0.2, 0.3, 0.4] if r.modality == "depth" else [0.1, 0.2, 0.3])
    columns = {c.strip() for t in seeds_md(p, ["table2"], str(tmp_path)).splitlines()
               if "| SRT |" in t for c in t.split("|")[2:3]}
    assert columns == {"Replica Telephone, FSAAVN (FSA)", "Replica Telephone, SoundSpaces (Concat)"}
    judged = {t.split("|")[2].strip() for t in claims_md(p, ["table2"], str(tmp_path)).splitlines() if "| SRT |" in t}
    assert judged == columns
