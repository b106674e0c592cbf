"""Table 1 beside the paper's: the paper's values, this protocol's cells and the rows' order, on hand-made seeds."""

import json

from fsaavn_jax import paper_table1
from fsaavn_jax import protocol as protocols
from fsaavn_jax.metrics import METRIC_NAMES
from fsaavn_jax.protocol import Row


def _store(results_dir, row, values):
    """Seeds of ``row`` whose every metric is the seed's value."""
    d = results_dir / row.key
    d.mkdir(exist_ok=True)
    for seed, v in enumerate(values):
        metrics = {m: {"mean": v, "std": 0.0} for m in METRIC_NAMES}
        (d / f"eval-s{seed}.json").write_text(json.dumps({"metrics": metrics, "trials": []}))


def test_beside_md_sets_the_paper_beside_stored_seeds(tmp_path):
    p = protocols.get("cpu")
    tel = [r for r in p.rows("table1") if r.split == "telephone"]
    by = {(r.agent if r.waypoint else r.fusion): r for r in tel}
    # seeds whose order reverses the paper's FSA > Concat > EMul > EM > CMHM > AV-WaN in two places
    for name, v in {"fsa": 0.5, "concat": 0.6, "emul": 0.4, "em": 0.3, "cmhm": 0.2, "avwan": 0.1}.items():
        _store(tmp_path, by[name], [v - 0.01, v, v + 0.01])
    _store(tmp_path, by["fsa2"], [0.9, 0.9, 0.9])  # another reading: the paper has no such row
    text = paper_table1.beside_md(p, str(tmp_path))
    lines = text.splitlines()
    fsa = next(t for t in lines if t.startswith("| FSAAVN (FSA) |"))
    # paper SPLT 0.541, SSPLT 0.635, SRT 0.925 (Replica Telephone); here 0.500 +- t(2) * 0.01 / sqrt(3)
    assert fsa == "| FSAAVN (FSA) | 0.541 | 0.500 ± 0.025 | 0.635 | 0.500 ± 0.025 | 0.925 | 0.500 ± 0.025 | 3 |"
    assert not any("2 modality tokens" in t for t in lines)
    srt = next(t for t in lines if t.startswith("- SRT") and "CMHM" in t)
    # tau over 6 rows, one discordant pair of 15 (FSA, Concat): (14 - 1) / 15
    assert ("paper FSA > Concat > EMul > EM > CMHM > AV-WaN; here Concat > FSA > EMul > EM > CMHM > AV-WaN "
            "(Kendall's tau +0.87 over 6 rows)") in srt
    # the unheard column has no seeds: the paper's values and empty cells, no order line
    unheard = text[text.index("*Replica Multiple unheard*"):]
    assert "| SoundSpaces (Concat) | 0.152 | – | 0.255 | – | 0.317 | – | 0 |" in unheard
    assert "best first" not in unheard


def test_beside_md_is_empty_without_table1_rows(tmp_path):
    assert paper_table1.beside_md(protocols.get("smoke"), str(tmp_path)) == ""
    assert paper_table1.reported_for(Row("replica", "telephone", fusion="fsa", modality="rgb"), "SRT") is None
