"""Protocols, their rows and flags, the results' confidence intervals and tables, the uniform policy."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax import protocol as protocols
from fsaavn_jax.metrics import METRIC_NAMES
from fsaavn_jax.protocol import Row
from fsaavn_jax.results import fmt_cell, is_complete, mean_ci, row_values, table_md, table_tex, walls_md
from fsaavn_jax.runs import resolve
from fsaavn_jax.train import parse_args


def test_mean_ci_is_the_student_t_interval():
    # By hand: mean 2, sample std 1, t_{0.975, 2} = 4.302653 -> h = 4.302653 / sqrt(3).
    m, h = mean_ci([1.0, 2.0, 3.0])
    assert m == pytest.approx(2.0)
    assert h == pytest.approx(4.302653 / math.sqrt(3), rel=1e-6)
    # Five values: t_{0.975, 4} = 2.776445.
    x = [0.2, 0.4, 0.1, 0.5, 0.3]
    m, h = mean_ci(x)
    assert h == pytest.approx(2.776445 * np.std(x, ddof=1) / math.sqrt(5), rel=1e-6)
    m, h = mean_ci([0.7])
    assert m == 0.7 and math.isnan(h)
    assert fmt_cell([1.0, 2.0, 3.0]) == "2.000 ± 2.484"
    assert fmt_cell([0.5]) == "0.500" and fmt_cell([]) == "–"
    with pytest.raises(ValueError):
        mean_ci([])


def test_paper_protocol_is_table_4():
    p = protocols.get("paper")
    r, m = Row("replica", "telephone"), Row("mp3d", "unheard")
    cr, cm = p.train_config(r), p.train_config(m)
    assert (cr["num_envs"], cr["num_updates"], cm["num_envs"], cm["num_updates"]) == (5, 40_000, 10, 60_000)
    for c in (cr, cm):
        assert (c["num_steps"], c["image_size"], c["hidden_size"], c["lr"], c["update_epochs"],
                c["num_minibatches"], c["max_episode_steps"]) == (150, 128, 512, 2.5e-4, 4, 1, 500)
    assert p.seeds == 5 and (p.episodes, p.trials) == (1000, 5)
    assert p.env_steps(r) == 5 * 150 * 40_000
    # Every family and sound split in every table: 2 x 3 columns.
    # Table 1: the paper's four fusions, its two waypoint baselines (AV-WaN, CMHM) and the four
    # other readings of Eq. 1 (docs/fusion.md).
    assert len(p.rows("table1")) == 2 * 3 * 10 and len(p.rows("table2")) == 2 * 3 * 8
    assert [r.agent for r in p.rows("table1")[:6]] == ["fsaavn"] * 4 + ["avwan", "cmhm"]
    assert {r.fusion for r in p.rows("table1")} == {"fsa", "concat", "emul", "em", "fsa2", "fsa-cat", "fsa4", "fsa8"}
    # The waypoint baselines keep their reference schedule on both families: 5 envs x 10k updates of
    # 150 decisions (sound-spaces av_wan configs), a quarter of the step agents' updates.
    for env in ("replica", "mp3d"):
        w = p.train_config(Row(env, "telephone", agent="avwan"))
        assert (w["num_envs"], w["num_updates"], w["num_steps"]) == (5, 10_000, 150)
        assert p.train_config(Row(env, "telephone", agent="cmhm"))["num_updates"] == 10_000
    cpu = protocols.get("cpu")
    assert cpu.env_steps(Row("replica", "telephone", agent="avwan")) == protocols.CPU_STEPS_PER_SEED // 4
    assert cpu.env_steps(Row("replica", "telephone")) == protocols.CPU_STEPS_PER_SEED


@pytest.mark.parametrize("name", sorted(protocols.PROTOCOLS))
def test_every_row_of_every_protocol_is_a_valid_training_command(name):
    p = protocols.get(name)
    rows = protocols.unique_rows(p, protocols.TABLES)
    assert len({r.key for r in rows}) == len(rows)
    for r in rows:
        cfg = resolve(parse_args(protocols.as_flags(p.train_config(r))))
        assert (cfg.fusion, cfg.encoder, cfg.modality, cfg.hearing, cfg.split, cfg.audio, cfg.agent) == (
            r.fusion, r.encoder, r.modality, r.hearing, r.split, r.audio, r.agent)
        assert cfg.num_seeds == p.seeds
        if not r.random:
            assert cfg.num_updates == p.num_updates(r)
            assert cfg.num_updates * cfg.num_envs * cfg.num_steps == p.env_steps(r)


def test_table3_encoders_are_planned_at_their_slowdown_and_the_vit_row_runs_its_encoders_in_chunks():
    cpu = protocols.get("cpu")
    rows = {r.encoder: r for r in cpu.rows("table3")}
    assert set(cpu.encoder_slowdown) == {"vit-v", "capsule-v"} <= set(rows)
    for one_core in (False, True):
        cnn = cpu.steps_per_s(rows["cnn"], one_core)
        for enc, factor in cpu.encoder_slowdown.items():
            assert cpu.steps_per_s(rows[enc], one_core) == pytest.approx(cnn / factor)
    vit, capsule = (resolve(parse_args(protocols.as_flags(cpu.train_config(rows[e])))) for e in ("vit-v", "capsule-v"))
    assert vit.encoder_chunk == 50 and capsule.encoder_chunk == 0
    # the capsules see the protocol's own views (64 px), as the paper's see its 128 px ones
    assert capsule.capsule_size == capsule.image_size == 64 and vit.capsule_size == 128
    # the scratch ViT too, without the paper's 224-px upsampling: 16 patches, not 196
    assert vit.vit_size == vit.image_size == 64 and capsule.vit_size == 224
    assert (vit.num_envs * vit.num_steps // vit.num_minibatches) % vit.encoder_chunk == 0


def test_tables_share_rows_and_the_cpu_protocol_covers_the_issue():
    p = protocols.get("cpu")
    t1 = {r.key for r in p.rows("table1")}
    t2 = {r.key for r in p.rows("table2")}
    assert "replica-telephone-fsa-cnn-depth-table" in t1 & t2  # trained once for both tables
    # Tables 1-3's Telephone rows train on float16 audio tables; the many-sound unheard columns and
    # the controls on the render, so the controls' FSAAVN row measures what the tables change.
    assert all(r.audio == "table" for t in ("table1", "table2", "table3") for r in p.rows(t) if r.split == "telephone")
    assert all(r.audio == "render" for r in p.rows("table1") if r.split == "unheard")
    assert all(r.audio == "render" for r in p.rows("controls"))
    assert "replica-telephone-fsa-cnn-depth" in {r.key for r in p.rows("controls")}
    # The unheard controls share Table 1's unheard FSAAVN row (one training for both tables).
    assert "replica-unheard-fsa-cnn-depth" in {r.key for r in p.rows("controls")} & {r.key for r in p.rows("table1")}
    assert {r.split for r in p.rows("controls")} == {"telephone", "unheard"}
    assert p.train["table_dtype"] == "float16"
    table_row = next(r for r in p.rows("table1") if r.audio == "table")
    assert p.steps_per_s(table_row) == p.table_speedup * p.steps_per_s(p.rows("controls")[0]) > p.expected_steps_per_s
    # A process pinned to one core gets the measured one-core rates, not half the machine's.
    render_row = next(r for r in p.rows("table1") if r.split == "unheard" and not r.waypoint)
    assert p.steps_per_s(render_row, one_core=True) == p.one_core_steps_per_s["render"] < p.steps_per_s(render_row)
    assert p.steps_per_s(table_row, one_core=True) == p.one_core_steps_per_s["table"] < p.steps_per_s(table_row)
    assert protocols.get("smoke").steps_per_s(render_row, one_core=True) == protocols.get("smoke").expected_steps_per_s
    # A deaf row renders no audio: it is planned at the audio-free (table) rates, not the render's.
    deaf = next(r for r in p.rows("controls") if r.hearing == "deaf" and r.split == "unheard")
    assert deaf.audio == "render" and p.steps_per_s(deaf) == p.steps_per_s(table_row)
    assert p.steps_per_s(deaf, one_core=True) == p.one_core_steps_per_s["table"]
    # A waypoint row's rate is in decisions/s, per audio source, and its maps are pooled 2 x 2.
    avwan = [r for r in p.rows("table1") if r.agent == "avwan"]
    assert {r.audio: p.steps_per_s(r) for r in avwan} == p.waypoint_decisions_per_s["avwan"]
    cmhm = [r for r in p.rows("table1") if r.agent == "cmhm"]
    assert {r.audio: p.steps_per_s(r) for r in cmhm} == p.waypoint_decisions_per_s["cmhm"]
    assert all(p.train_config(r)["gm_pool"] == 2 for r in avwan)
    assert {r.split for r in p.rows("table1")} == {"telephone", "unheard"}
    assert {r.encoder for r in p.rows("table3")} == {"cnn", "vit-v", "capsule-v"}
    assert all(r.fusion == "concat" for r in p.rows("table3"))
    controls = p.rows("controls")
    assert any(r.random for r in controls) and any(r.hearing == "deaf" for r in controls)
    assert any(r.modality == "blind" for r in controls)
    assert p.seeds >= 3
    with pytest.raises(ValueError, match="unknown table"):
        p.rows("table9")
    with pytest.raises(ValueError, match="unknown protocol"):
        protocols.get("gpu")


def _write_eval(path, srt, trials=None):
    metrics = {m: {"mean": srt if m == "SRT" else 0.0, "std": 0.0} for m in METRIC_NAMES}
    report = {"metrics": metrics, "trials": trials or [{m: (srt if m == "SRT" else 0.0) for m in METRIC_NAMES}]}
    with open(path, "w") as fh:
        json.dump(report, fh)


def test_table_cells_from_stored_evaluations(tmp_path):
    p = protocols.get("cpu")
    row = Row("replica", "telephone", fusion="fsa")
    d = tmp_path / row.key
    d.mkdir()
    for seed, v in enumerate([0.30, 0.40, 0.50]):
        _write_eval(d / f"eval-s{seed}.json", v)
    rnd = Row("replica", "telephone", random=True)
    (tmp_path / rnd.key).mkdir()
    _write_eval(tmp_path / rnd.key / "eval-s0.json", 0.0,
                trials=[{m: (v if m == "SRT" else 0.0) for m in METRIC_NAMES} for v in (0.01, 0.02, 0.03)])
    assert is_complete(str(tmp_path), row, 3) and not is_complete(str(tmp_path), row, 4)
    assert row_values(str(tmp_path), row)["SRT"] == [0.30, 0.40, 0.50]
    assert row_values(str(tmp_path), rnd)["SRT"] == [0.01, 0.02, 0.03]  # the random row's trials
    text = table_md(p, "controls", str(tmp_path))
    h = 4.302653 * 0.1 / math.sqrt(3)
    fsa_line = next(line for line in text.splitlines() if line.startswith("| FSAAVN (FSA), depth |"))
    # n per column (Telephone / Multiple unheard): the unheard column has no seed stored here
    assert f"0.400 ± {h:.3f}" in fsa_line and fsa_line.endswith("| 3/0 |")
    blind_line = next(line for line in text.splitlines() if "blind" in line)
    assert blind_line.endswith("| 0/0 |") and "–" in blind_line  # not run yet
    # the same cells in LaTeX: mean $\pm$ h, the best mean of a column in bold, -- where nothing is stored
    tex = table_tex(p, "controls", str(tmp_path))
    fsa_tex = next(line for line in tex.splitlines() if line.startswith("FSAAVN (FSA), depth &"))
    # SPLT and SSPLT are 0 for both stored rows: the tie goes to the first; SRT 0.400 beats the random 0.020
    assert fsa_tex == ("FSAAVN (FSA), depth & \\textbf{0.000 $\\pm$ 0.000} & \\textbf{0.000 $\\pm$ 0.000} & "
                       f"\\textbf{{0.400 $\\pm$ {h:.3f}}} & -- & -- & -- \\\\")
    assert "{l|ccc|ccc}" in tex and "\\multicolumn{3}{c}{Replica Multiple unheard}" in tex
    assert "95 \\% interval" in tex and "the random policy's over its trials" in tex
    rnd_tex = next(line for line in tex.splitlines() if line.startswith("uniform random policy &"))
    assert "\\textbf" not in rnd_tex and "0.020 $\\pm$" in rnd_tex
    (d / "eval-s3.json").write_text("{not json")
    with pytest.raises(ValueError, match="eval-s3.json is not valid JSON"):
        row_values(str(tmp_path), row)


def test_table_label_keeps_what_tells_the_rows_of_a_table_apart():
    p = protocols.get("cpu")
    for table in protocols.TABLES:
        tel = [r for r in p.rows(table) if r.split == "telephone"]
        labels = [r.table_label(table) for r in tel]
        assert len(set(labels)) == len(labels), table  # still one per row
        assert not any("audio tables" in x for x in labels)
    assert Row("replica", "telephone", fusion="concat", audio="table").table_label("table3") == "SoundSpaces (Concat), CNN"
    assert Row("replica", "telephone", fusion="fsa", modality="rgbd").table_label("table2") == "FSAAVN (FSA), rgbd"
    assert Row("replica", "telephone", hearing="deaf").table_label("controls") == "FSAAVN (FSA), audio zeroed (vision only)"
    assert Row("replica", "telephone", agent="avwan").table_label("table1") == "AV-WaN"


def test_walls_per_row_from_row_json(tmp_path):
    p = protocols.get("cpu")
    fsa = next(r for r in p.rows("table1") if r.split == "telephone" and r.fusion == "fsa")
    concat = next(r for r in p.rows("table1") if r.split == "telephone" and r.fusion == "concat")
    cpu = "AMD EPYC (family 26 model 2, avx512_bf16, 1 of 2 CPUs)"
    walls = {"0": {"train_s": 1800.0, "eval_s": 60.0, "cpu": cpu, "resumed_from": 0.0},
             "1": {"train_s": 720.0, "eval_s": 180.0, "cpu": cpu, "resumed_from": 0.6},
             "2": {"train_s": 3600.0, "eval_s": 120.0}}  # an older part: no CPU recorded
    for row, info in ((fsa, {"walls": walls}), (concat, {"train_wall_s": 16.0})):
        (tmp_path / row.key).mkdir()
        (tmp_path / row.key / "row.json").write_text(json.dumps(info))
    text = walls_md(p, ["table1", "controls"], str(tmp_path))
    line = next(t for t in text.splitlines() if t.startswith(f"| {fsa.label} |"))
    assert line == (f"| {fsa.label} | Replica Telephone | 3 seed(s) | 0.50, 0.20 (from 60%), 1.00 | 2.0 | {cpu} |")
    assert f"| {concat.label} | Replica Telephone | not recorded | not recorded | | |" in text
    assert sum(t.startswith("| ") for t in text.splitlines()) == 3  # header + the two stored rows, once each
    assert walls_md(p, ["table1"], str(tmp_path / "nothing")) == ""


def test_uniform_policy_run_has_exactly_uniform_actions(tmp_path):
    from fsaavn_jax.runs import TrainConfig, load_run
    from fsaavn_jax.uniform_policy import write_uniform_policy_run

    run_dir = write_uniform_policy_run(str(tmp_path / "random"), TrainConfig(preset="tiny", num_updates=1))
    loaded = load_run(run_dir)
    assert loaded.update == 0
    env, params = loaded.env, loaded.env_params
    obs, _ = jax.jit(jax.vmap(lambda k: env.reset(k, params)))(jax.random.split(jax.random.PRNGKey(0), 8))
    xs = (jax.tree_util.tree_map(lambda x: x[None], obs), jnp.zeros((1, 8), bool))
    hidden = jnp.zeros((8, loaded.policy.config.hidden_size))
    _, logits, value = jax.jit(loaded.policy.apply)({"params": loaded.params()}, hidden, xs)  # f32[1,8,4], f32[1,8]
    assert logits.shape == (1, 8, 4)
    np.testing.assert_array_equal(np.asarray(logits), 0.0)  # softmax(0) = 1/4 for every action
    assert np.abs(np.asarray(value)).max() > 0  # only the actor head was zeroed
    assert os.path.exists(os.path.join(run_dir, "config.json"))
    with pytest.raises(FileExistsError):
        write_uniform_policy_run(run_dir, TrainConfig(preset="tiny", num_updates=1))


def test_smoke_protocol_trains_evaluates_tabulates_and_skips_what_is_done(tmp_path, capsys, experiment):
    """The whole pipeline of experiments/paper_tables.py on the smoke protocol: train (2 seeds,
    vmapped), evaluate every seed on the test scenes, store the small results, write tables.md; a
    second call finds every row complete and trains nothing."""
    paper_tables = experiment("paper_tables")
    runs, results = str(tmp_path / "runs"), str(tmp_path / "results")
    argv = ["--protocol", "smoke", "--runs", runs, "--results", results, "--no-progress"]
    assert paper_tables.main(argv) == 0
    p = protocols.get("smoke")
    trained, rnd = p.rows("controls")
    assert not trained.random and rnd.random
    for seed in range(p.seeds):
        report = json.load(open(os.path.join(results, trained.key, f"eval-s{seed}.json")))
        assert report["scene_split"] == "test" and report["train_seed"] == seed
        assert report["episode_set"]["episodes"] == p.episodes
    rows = list(open(os.path.join(results, trained.key, "metrics.csv")))
    assert len(rows) == 1 + p.seeds * p.train["num_updates"] // p.train["updates_per_chunk"]
    row_info = json.load(open(os.path.join(results, rnd.key, "row.json")))
    assert row_info["eval_files"] == ["eval-s0.json"]
    tables = open(os.path.join(results, "tables.md")).read()
    assert "| FSAAVN (FSA), depth |" in tables and "| uniform random policy |" in tables
    capsys.readouterr()
    assert paper_tables.main(argv) == 0
    err = capsys.readouterr().err
    assert f"row {trained.key}: complete" in err and f"row {rnd.key}: complete" in err
    # A later sitting that lost seed 1 (its eval file gone) trains only that seed, as its own run,
    # when asked for --separate-seeds; seed 0's stored evaluation is kept as it was.
    s0 = os.path.join(results, trained.key, "eval-s0.json")
    kept = open(s0).read()
    os.remove(os.path.join(results, trained.key, "eval-s1.json"))
    assert paper_tables.main(argv + ["--separate-seeds", "--hours", "1e-9"]) == 0
    assert f"row {trained.key}: expected to take" in capsys.readouterr().err
    assert not os.path.exists(os.path.join(results, trained.key, "eval-s1.json"))
    # A seed claimed by another live process (pid 1 here) is left to it; a dead process's claim is taken over.
    claim = os.path.join(runs, f"{trained.key}-s1.claim")
    with open(claim, "w") as fh:
        fh.write("1")
    assert paper_tables.main(argv + ["--separate-seeds"]) == 0
    assert f"{trained.key}-s1 is another process's" in capsys.readouterr().err
    assert not os.path.exists(os.path.join(results, trained.key, "eval-s1.json")) and os.path.exists(claim)
    dead = subprocess.Popen(["true"])
    dead.wait()
    with open(claim, "w") as fh:
        fh.write(str(dead.pid))
    assert paper_tables.main(argv + ["--separate-seeds"]) == 0
    assert not os.path.exists(claim)  # taken over, trained, released
    assert os.path.isdir(os.path.join(runs, f"{trained.key}-s1", "checkpoints"))
    assert not os.path.exists(os.path.join(runs, f"{trained.key}-s0"))
    assert open(s0).read() == kept
    report = json.load(open(os.path.join(results, trained.key, "eval-s1.json")))
    assert report["train_seed"] == 1 and report["episode_set"]["episodes"] == p.episodes
    curves = list(csv.DictReader(open(os.path.join(results, trained.key, "metrics.csv"))))
    assert sorted({r["seed"] for r in curves}) == ["0", "1"] and len(curves) == len(rows) - 1
    walls = json.load(open(os.path.join(results, trained.key, "row.json")))["walls"]
    assert set(walls) == {"all", "1"}
    # tables.md holds every table of the protocol whatever --tables trained (here: none of the cpu
    # protocol's rows are stored, the tables are there, empty).
    assert paper_tables.main(["--protocol", "cpu", "--tables", "table1", "--tables-only", "--results", results]) == 0
    cpu_md = open(os.path.join(results, "tables.md")).read()
    assert all(protocols.TABLE_TITLES[t] in cpu_md for t in protocols.TABLES)
    capsys.readouterr()
    assert paper_tables.main(["--protocol", "cpu", "--dry-run", "--results", results]) == 0
    out = capsys.readouterr().out
    assert "expected wall-clock" in out and "replica-telephone-fsa-cnn-depth" in out
    # The one-core plan (the cpu protocol's one process per core) is the same rows at the one-core rates.
    cpu = protocols.get("cpu")
    unheard = next(r for r in cpu.rows("table1") if r.key == "replica-unheard-fsa-cnn-depth")
    assert paper_tables.expected_s(cpu, unheard, 1, one_core=True) > paper_tables.expected_s(cpu, unheard, 1)
    plans = {c: "\n".join(paper_tables.plan(cpu, cpu.rows("table1"), results, one_core=c)) for c in (False, True)}
    assert "of a process on one core" in plans[True] and "of a process on one core" not in plans[False]


def test_a_resumed_seed_is_planned_for_the_training_it_has_left(tmp_path, experiment):
    """--hours plans a seed whose run holds a checkpoint of update k for its remaining updates."""
    from fsaavn_jax.checkpoint import Checkpointer

    paper_tables = experiment("paper_tables")
    cpu = protocols.get("cpu")
    row = next(r for r in cpu.rows("table1") if r.key == "replica-unheard-fsa-cnn-depth")
    run = str(tmp_path / "run")
    assert paper_tables.trained_fraction(cpu, row, run) == 0.0  # no run yet
    ck = Checkpointer(run)
    ck.save(50, {"x": np.zeros(2, np.float32)})
    ck.close()
    assert paper_tables.trained_fraction(cpu, row, run) == 50 / 200  # 480k steps of 16 x 150
    full, eval_only = paper_tables.expected_s(cpu, row, 1), paper_tables.expected_s(cpu, row, 1, trained_fraction=1.0)
    assert paper_tables.expected_s(cpu, row, 1, trained_fraction=0.25) - eval_only == pytest.approx(
        0.75 * (full - eval_only))


def test_hours_plans_at_the_pace_this_sitting_measured(tmp_path, experiment, capsys):
    """A part that took twice its plan makes --hours plan the next ones at twice the protocol's
    rates: a seed that would fit at those rates is not started when it would not at the measured
    pace. A part resumed past half its training does not set the pace."""
    paper_tables = experiment("paper_tables")
    pace = paper_tables.Pace()
    assert pace.planned(100.0) == 100.0
    pace.observe(100.0, 200.0, trained_fraction=0.0)
    assert pace.factor == 2.0 and pace.planned(100.0) == 200.0
    pace.observe(10.0, 100.0, trained_fraction=0.9)  # mostly compile and evaluation: not counted
    assert pace.factor == 2.0
    p = protocols.get("smoke")
    row = p.rows("controls")[0]
    expected = paper_tables.expected_s(p, row, 1, paper_tables.one_core_process())
    runs, results = str(tmp_path / "runs"), str(tmp_path / "results")
    paper_tables.run_row(p, row, results, runs, progress=False, separate_seeds=True,
                         deadline=time.perf_counter() + 1.5 * expected, pace=pace)
    err = capsys.readouterr().err
    assert f"row {row.key}: expected to take" in err and "at this CPU's pace (2.00x" in err
    assert not os.path.exists(runs)  # nothing claimed, nothing trained


def test_hours_plans_the_first_seed_at_the_pace_stored_from_this_cpu(tmp_path, experiment):
    """The seeds stored from this CPU set the pace before any part of the sitting ends: the median
    over fresh seeds of wall-clock / plan; other CPUs' seeds and seeds resumed past half are not
    counted; with none the pace is 1. The dry run's wall-clock is planned at it."""
    import json

    from fsaavn_jax.results import row_dir

    paper_tables = experiment("paper_tables")
    cpu = protocols.get("cpu")
    rows = [r for r in cpu.rows("table1") if r.split == "unheard" and r.agent == "fsaavn"][:2]
    here, other = "AMD EPYC (family 23 model 1, avx2, 1 of 2 CPUs)", "Intel Xeon (family 6 model 143, amx, 1 of 2 CPUs)"
    plans = [paper_tables.expected_s(cpu, r, 1, one_core=True) for r in rows]
    walls = [{"0": {"train_s": 1.5 * plans[0] - 100, "eval_s": 100, "cpu": here},  # ratio 1.5 (older wall: fresh)
              "1": {"train_s": 9 * plans[0], "eval_s": 0, "cpu": other}},  # another CPU
             {"0": {"train_s": 2.5 * plans[1], "eval_s": 0, "cpu": here, "resumed_from": 0.0},
              "1": {"train_s": 3.0 * paper_tables.expected_s(cpu, rows[1], 1, one_core=True, trained_fraction=0.2),
                    "eval_s": 0, "cpu": here, "resumed_from": 0.2},  # planned for the 80 % it had left
              "2": {"train_s": 0.1 * plans[1], "eval_s": 0, "cpu": here, "resumed_from": 0.9}}]  # resumed: not counted
    results = str(tmp_path)
    assert paper_tables.Pace.from_results(cpu, rows, results, here, one_core=True).factor == 1.0  # nothing stored
    for row, w in zip(rows, walls):
        os.makedirs(row_dir(results, row))
        with open(os.path.join(row_dir(results, row), "row.json"), "w") as fh:
            json.dump({"walls": w}, fh)
    pace = paper_tables.Pace.from_results(cpu, rows, results, here, one_core=True)
    assert pace.factor == pytest.approx(2.5) and pace.classes == {"cnn": pytest.approx(2.5)}
    assert paper_tables.Pace.from_results(cpu, rows, results, other, one_core=True).factor == pytest.approx(9.0)
    assert paper_tables.Pace.from_results(cpu, rows, results, "no such CPU", one_core=True).factor == 1.0
    slow = paper_tables.plan(cpu, rows, results, separate_seeds=True, one_core=True, pace=pace)
    assert "times 2.50 (cnn): the pace of the seeds stored from this CPU" in slow[-1]
    todo = [line for line in slow if line.lstrip().startswith("to do")]
    assert [line.rsplit("~", 1)[1] for line in todo] == [  # 3 seeds each to train: no eval file stored
        f"{2.5 * paper_tables.expected_s(cpu, r, 3, one_core=True) / 3600:.1f} h" for r in rows]


def test_each_rate_class_is_planned_at_its_own_pace(tmp_path, experiment):
    """A waypoint agent's rows and the CNN rows gain differently from one CPU to another (CMHM
    3.5x, the CNN rows 4-5x from the first EPYC to Zen 5), so each plans at the pace of its own
    stored seeds; a class with none (Capsule-V here) at the median over every class."""
    import json

    from fsaavn_jax.results import row_dir

    paper_tables = experiment("paper_tables")
    cpu = protocols.get("cpu")
    every = protocols.unique_rows(cpu, ["table1", "table3"])
    cnn = next(r for r in every if r.agent == "fsaavn" and r.encoder == "cnn")
    cmhm = next(r for r in every if r.agent == "cmhm")
    capsule = next(r for r in every if r.encoder == "capsule-v")
    here = "AMD EPYC (family 26 model 2, avx512, 1 of 2 CPUs)"
    for row, ratio in ((cnn, 0.2), (cmhm, 0.45)):
        os.makedirs(row_dir(str(tmp_path), row))
        walls = {"0": {"train_s": ratio * paper_tables.expected_s(cpu, row, 1, one_core=True), "eval_s": 0,
                       "cpu": here, "resumed_from": 0.0}}
        with open(os.path.join(row_dir(str(tmp_path), row), "row.json"), "w") as fh:
            json.dump({"walls": walls}, fh)
    pace = paper_tables.Pace.from_results(cpu, [cnn, cmhm, capsule], str(tmp_path), here, one_core=True)
    assert pace.factor_for(cnn) == pytest.approx(0.2) and pace.factor_for(cmhm) == pytest.approx(0.45)
    assert pace.factor_for(capsule) == pytest.approx(0.325)  # the median of 0.2 and 0.45
    assert pace.planned(100.0, cmhm) == pytest.approx(45.0)
    todo = {line.split()[2]: line for line in paper_tables.plan(cpu, [cnn, cmhm], str(tmp_path), True, True, pace)
            if line.lstrip().startswith("to do")}
    assert todo[cmhm.key].endswith(f"~{0.45 * paper_tables.expected_s(cpu, cmhm, 3, one_core=True) / 3600:.1f} h")
    pace.observe(100.0, 30.0, trained_fraction=0.0, row=cmhm)  # this sitting's own CMHM seed
    assert pace.factor_for(cmhm) == pytest.approx(0.3) and pace.classes["cnn"] == pytest.approx(0.2)


def test_workers_run_the_command_once_per_cpu_each_pinned(tmp_path, experiment, capsys):
    """``--workers N``: the command without the flag, once per CPU, each process on its own CPU and
    logging to <runs>/worker<k>.log; the largest exit status is returned. A count past the CPUs
    this process may use is refused by name before anything runs."""
    import sys

    paper_tables = experiment("paper_tables")
    assert paper_tables.without_workers_flag(["--protocol", "cpu", "--workers", "2", "--hours", "1"]) == [
        "--protocol", "cpu", "--hours", "1"]
    assert paper_tables.without_workers_flag(["--workers=2", "--dry-run"]) == ["--dry-run"]
    cpus = sorted(os.sched_getaffinity(0))
    probe = "import os, sys; print(sorted(os.sched_getaffinity(0))); sys.exit(int(sys.argv[1]))"
    code = paper_tables.run_workers([sys.executable, "-c", probe, "0"], cpus[:2], str(tmp_path))
    assert code == 0
    for k, cpu in enumerate(cpus[:2]):
        assert (tmp_path / f"worker{k}.log").read_text().strip() == f"[{cpu}]"
    assert paper_tables.run_workers([sys.executable, "-c", probe, "3"], cpus[:1], str(tmp_path)) == 3
    with pytest.raises(SystemExit):
        paper_tables.main(["--protocol", "smoke", "--workers", str(len(cpus) + 1), "--dry-run"])
    assert "--workers: must be between 1 and" in capsys.readouterr().err


def test_the_command_line_reports_errors_in_one_line(tmp_path, capsys, experiment, monkeypatch):
    """``python experiments/paper_tables.py`` keeps train's and evaluate's error contract: a bad flag
    or an unusable file is one line naming it (exit 2), Ctrl-C outside training one line (130), and
    ``--debug`` lets the exception through."""
    paper_tables = experiment("paper_tables")

    def fails(argv, status):
        with pytest.raises(SystemExit) as exit_info:
            paper_tables.cli(argv)
        err = capsys.readouterr().err
        assert exit_info.value.code == status and err.count("\n") == 1 and "Traceback" not in err, err
        return err

    assert "--hours: must be positive, got 0" in fails(["--protocol", "smoke", "--hours", "0", "--dry-run"], 2)
    assert "argument --protocol: invalid choice" in fails(["--protocol", "nope"], 2)
    afile = tmp_path / "afile"
    afile.write_text("not a directory")
    err = fails(["--protocol", "smoke", "--tables-only", "--results", str(afile)], 2)
    assert err.startswith("fsaavn_jax: error: ") and str(afile) in err

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(paper_tables, "write_tables", interrupted)
    argv = ["--protocol", "smoke", "--tables-only", "--results", str(tmp_path / "results")]
    assert fails(argv, 130).strip() == "fsaavn_jax: interrupted"
    with pytest.raises(KeyboardInterrupt):
        paper_tables.cli([*argv, "--debug"])
