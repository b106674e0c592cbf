"""The paper's Tables 1-3 as transcribed, which of them a row's setting names, and the tables beside them on
hand-made seeds."""


from fsaavn_jax import paper_reported
from fsaavn_jax import protocol as protocols
from fsaavn_jax.protocol import Row




def test_beside_md_sets_the_paper_beside_stored_seeds(tmp_path, store_seeds):
    p = protocols.get("cpu")
    tel = [r for r in p.rows("table1") if r.split == "telephone"]
    by = {(r.agent if r.waypoint else r.fusion): r for r in tel}
    # seeds whose order reverses the paper's FSA > Concat > EMul > EM > CMHM > AV-WaN in two places
    for name, v in {"fsa": 0.5, "concat": 0.6, "emul": 0.4, "em": 0.3, "cmhm": 0.2, "avwan": 0.1}.items():
        store_seeds(tmp_path, by[name], [v - 0.01, v, v + 0.01])
    store_seeds(tmp_path, by["fsa2"], [0.9, 0.9, 0.9])  # another reading: the paper has no such row
    text = paper_reported.beside_md(p, str(tmp_path), "table1")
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


def test_paper_values_are_whole_and_soft_spl_is_never_below_spl():
    for table, rows in ((paper_reported.TABLE1, 6), (paper_reported.TABLE2, 6), (paper_reported.TABLE3, 3)):
        assert len(table) == rows * 6 * 3
        for (name, env, split, metric), v in table.items():
            assert 0.0 <= v <= 1.0
            if metric == "SPLT":
                assert v <= table[(name, env, split, "SSPLT")]
    assert paper_reported.reported("fsa", "replica", "unheard", "SRT") == 0.358


def test_a_rows_setting_names_one_paper_value():
    rf = paper_reported.reported_for
    # Table 1: the CNN with depth, by fusion or agent, whichever audio source trained it
    assert rf(Row("replica", "telephone", fusion="concat", audio="table"), "SPLT") == 0.531
    assert rf(Row("replica", "heard", agent="avwan"), "SRT") == 0.533
    assert rf(Row("mp3d", "heard", agent="avwan"), "SRT") == 0.093
    # Table 2: the CNN with another input, FSA and Concat
    assert rf(Row("replica", "telephone", modality="rgb"), "SRT") == 0.872
    assert rf(Row("replica", "unheard", fusion="concat", modality="blind"), "SRT") == 0.331
    assert rf(Row("mp3d", "telephone", fusion="concat", modality="rgbd", audio="table"), "SSPLT") == 0.502
    # Table 3: Concat with depth and another encoder (the protocols' ViT-V is the paper's ViTScratch-V)
    assert rf(Row("replica", "telephone", fusion="concat", encoder="vit-v"), "SRT") == 0.700
    assert rf(Row("replica", "telephone", fusion="concat", encoder="capsule-v"), "SPLT") == 0.426
    assert rf(Row("mp3d", "unheard", fusion="concat", encoder="vit-v"), "SRT") == 0.422
    # settings the paper does not report
    for row in (Row("replica", "telephone", fusion="fsa2"), Row("replica", "telephone", fusion="emul", modality="rgb"),
                Row("replica", "telephone", fusion="fsa", encoder="vit-v"),
                Row("replica", "telephone", fusion="concat", encoder="vit-v", modality="rgb"),
                Row("replica", "telephone", hearing="deaf"), Row("replica", "telephone", random=True),
                Row("replica", "telephone", agent="avwan", modality="rgb")):
        assert rf(row, "SRT") is None, row
    assert rf(Row("replica", "telephone"), "DTGT") is None


def test_beside_md_of_tables_2_and_3_names_rows_by_input_and_encoder(tmp_path, store_seeds):
    p = protocols.get("cpu")
    t3 = p.rows("table3")
    for r, v in zip(t3, (0.8, 0.6, 0.7)):  # CNN, ViTScratch-V, Capsule-V: the paper's order is CNN > Capsule > ViT
        store_seeds(tmp_path, r, [v, v, v])
    text = paper_reported.beside_md(p, str(tmp_path), "table3")
    assert "| SoundSpaces (Concat), ViTScratch-V | 0.293 | 0.600 ± 0.000 |" in text
    assert ("- SRT, best first: paper CNN > Capsule-V > ViTScratch-V; here CNN > Capsule-V > ViTScratch-V "
            "(Kendall's tau +1.00 over 3 rows)") in text
    t2 = p.rows("table2")
    assert {(r.fusion, r.modality) for r in t2} >= {("fsa", "rgb"), ("concat", "blind")}
    store_seeds(tmp_path, next(r for r in t2 if (r.fusion, r.modality) == ("fsa", "rgb")), [0.3, 0.3])
    text = paper_reported.beside_md(p, str(tmp_path), "table2")
    assert "| FSAAVN (FSA), rgb | 0.530 | 0.300 ± 0.000 |" in text
    # Table 3's CNN row is Table 2's Concat depth row: two rows with seeds, in the paper's order
    assert ("- SRT, best first: paper Concat depth > FSA rgb; here Concat depth > FSA rgb "
            "(Kendall's tau +1.00 over 2 rows)") in text


def test_beside_md_is_empty_for_the_controls_and_without_paper_rows(tmp_path):
    assert paper_reported.beside_md(protocols.get("cpu"), str(tmp_path), "controls") == ""
    assert paper_reported.beside_md(protocols.get("smoke"), str(tmp_path), "table1") == ""
