"""Evaluation (the package fsaavn_jax/evaluate/): metrics recomputed from episodes.jsonl with the paper's own
formulas, determinism, identical episode sets across models, the episode loop's bookkeeping, the
comparison table, and (slow) a smoke-trained run evaluated end to end.

The runs here are untrained tiny-preset runs: a config.json and the checkpoint of update 0 written
exactly as ``train.py`` writes them (``Checkpointer``), which ``load_run`` restores. They are blind
(audio only): the evaluation program then compiles in about 15 s instead of 25, and initialising
the run in 5 s instead of 30. Most evaluations share one shape (episodes x trials, slots), so the
persistent compile cache of conftest.py serves the repeated programs.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from fsaavn_jax import evaluate as ev
from fsaavn_jax.checkpoint import Checkpointer
from fsaavn_jax.ppo import make_train
from fsaavn_jax.runs import TrainConfig, build, build_env, load_run, read_config, resolve

EPISODES, TRIALS, SLOTS = 12, 3, 8
MAX_STEPS = 20


def make_run(root, name: str, **overrides) -> str:
    """An untrained tiny-preset run directory: config.json and the checkpoint of update 0."""
    config = resolve(TrainConfig(preset="tiny", out=str(root), name=name, num_envs=2, num_steps=4, num_updates=1,
                                 max_episode_steps=MAX_STEPS, modality="blind", **overrides))
    run_dir = os.path.join(config.out, config.name)
    os.makedirs(run_dir)
    with open(os.path.join(run_dir, "config.json"), "w") as fh:
        json.dump(dataclasses.asdict(config), fh, indent=2)
    env, env_params, policy, ppo, _ = build(config)
    trainer = make_train(ppo, env, env_params, policy)
    runner = trainer.init(jax.random.PRNGKey(config.seed))  # eager: 5 s for the blind net, jit takes longer
    ckpt = Checkpointer(run_dir)
    ckpt.save(0, runner)
    ckpt.close()
    return run_dir


def evaluate(run_dir, out, **kw):
    args = dict(split="test", episodes=EPISODES, trials=TRIALS, batch_size=SLOTS, out_dir=str(out), progress=False)
    args.update(kw)
    return ev.evaluate_run(run_dir, **args)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    return {"fsa": make_run(root, "fsa", fusion="fsa", seed=0), "concat": make_run(root, "concat", fusion="concat", seed=1)}


@pytest.fixture(scope="module")
def evaluated(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval-fsa")
    report = evaluate(runs["fsa"], out)
    return out, report


# ------------------------------------------------------------- the paper's formulas, written out here
def _ratio(num, den):
    """num / den with the zero-denominator conventions documented in metrics.py (l/max(p,l) := 1 at
    0/0) -- only reachable when the target finishes on the agent's start node."""
    return 1.0 if den == 0 else num / den


def paper_metrics(records: list[dict]) -> dict[str, float]:
    """Section 5 eq. (metrics) and appendix B.1, one episode at a time, plain Python."""
    n = len(records)
    out = dict.fromkeys(ev.METRIC_NAMES, 0.0)
    for r in records:
        s = 1.0 if r["success"] else 0.0
        l, p = r["shortest_path_length"], r["path_length"]  # l_i, p_i (metres)
        d_a, d = r["final_distance"], r["shortest_path_length"]  # d^a_i; d_i = start -> target's final position
        la, pa = r["shortest_num_actions"], r["num_actions"]  # l^a_i, p^a_i
        if d > 0:
            nd = d_a / d
        else:  # metrics.py: 0/0 := 0, x/0 := 1
            nd = 0.0 if d_a == 0 else 1.0
        out["SPLT"] += s * _ratio(l, max(p, l)) / n
        out["SSPLT"] += _ratio(l, max(p, l)) * max(0.0, 1.0 - nd) / n
        out["SRT"] += s / n
        out["R_mean"] += r["episode_return"] / n
        out["NAT"] += pa / n
        out["SNAT"] += s * _ratio(la, max(pa, la)) / n
        out["DTGT"] += d_a / n
        out["NDTGT"] += nd / n
        if "dynamic_shortest_path_length" in r:
            # CMHM (Dav-Nav dav_metrics.py): the path and the hop count to the intercept node instead.
            l_dyn, h_dyn = r["dynamic_shortest_path_length"], r["dynamic_shortest_num_actions"]
            out["DSPL"] = out.get("DSPL", 0.0) + s * _ratio(l_dyn, max(p, l_dyn)) / n
            out["DSNA"] = out.get("DSNA", 0.0) + s * _ratio(h_dyn, max(pa, h_dyn)) / n
    return out


ALL_METRICS = ev.METRIC_NAMES + ("DSPL", "DSNA")


def test_every_metric_recomputes_from_episodes_jsonl(evaluated):
    out, report = evaluated
    records = ev.read_records(os.path.join(out, "episodes.jsonl"))
    assert len(records) == EPISODES * TRIALS
    with open(os.path.join(out, "eval.json")) as fh:
        saved = json.load(fh)
    assert saved["metrics"] == json.loads(json.dumps(report["metrics"]))
    per_trial = [paper_metrics([r for r in records if r["trial"] == t]) for t in range(TRIALS)]
    assert list(saved["metrics"]) == list(ALL_METRICS)  # the evaluation measures CMHM's intercept too
    for t in range(TRIALS):
        assert list(saved["trials"][t]) == list(ALL_METRICS)
        for m in ALL_METRICS:
            assert math.isclose(saved["trials"][t][m], per_trial[t][m], rel_tol=1e-9, abs_tol=1e-9), (t, m)
    for m in ALL_METRICS:
        vals = [p[m] for p in per_trial]
        mean = sum(vals) / TRIALS
        std = math.sqrt(sum((v - mean) ** 2 for v in vals) / TRIALS)  # population std, as documented
        assert math.isclose(saved["metrics"][m]["mean"], mean, rel_tol=1e-9, abs_tol=1e-9), m
        assert math.isclose(saved["metrics"][m]["std"], std, rel_tol=1e-7, abs_tol=1e-9), m
    # The untrained policy does different things in different episodes: the check is not vacuous.
    assert len({r["num_actions"] for r in records}) > 3
    for name in ("eval.md", "eval.tex", "episode_set.npz", "trajectories.npz"):
        assert os.path.getsize(os.path.join(out, name)) > 0
    md = open(os.path.join(out, "eval.md")).read()
    assert "| FSAAVN | Blind | Telephone |" in md and "SPLT (↑)" in md and "NAT (↓)" in md and "DSNA (↑)" in md
    tex = open(os.path.join(out, "eval.tex")).read()
    assert "\\begin{tabular}{lll|cccccccc|cc}" in tex and "$\\pm$" in tex


def test_trajectories_agree_with_the_env_measurements(evaluated, runs):
    """The recorded paths reproduce the env's own path length, final distance and action count."""
    out, _ = evaluated
    records = ev.read_records(os.path.join(out, "episodes.jsonl"))
    traj = np.load(os.path.join(out, "trajectories.npz"))
    _, env_params, _ = build_env(read_config(runs["fsa"]), "test")
    bank = jax.device_get(env_params.bank)
    intercepted_early = 0
    for r in records:
        t, e = r["trial"], r["episode"]
        n = r["num_actions"]
        agent, target = traj["agent_node"][t, e], traj["target_node"][t, e]
        actions, heading = traj["action"][t, e], traj["heading"][t, e]
        assert np.all(actions[:n] >= 0) and np.all(actions[n:] == -1) and np.all(agent[n + 1:] == -1)
        assert agent[0] == r["start_node"] and heading[0] == r["start_heading"]
        assert target[0] == r["target_start_node"] and target[n] == r["target_final_node"]
        s, grid = r["scene_idx"], float(bank.grid_size[r["scene_idx"]])
        moves = int(np.sum(agent[1 : n + 1] != agent[:n]))
        assert math.isclose(r["path_length"], moves * grid, abs_tol=1e-5)
        assert math.isclose(r["final_distance"], float(bank.dist[s, agent[n], target[n]]) * grid, abs_tol=1e-5)
        for i in range(n):  # every move follows the graph
            if agent[i + 1] != agent[i]:
                assert actions[i] == 1 and bank.neighbors[s, agent[i], heading[i]] == agent[i + 1]
        assert r["success"] == (actions[n - 1] == 0 and agent[n] == target[n])
        assert r["truncated"] == (actions[n - 1] != 0 and n == MAX_STEPS)
        # CMHM's intercept from the recorded target: the hops from the start to target[k] (after action
        # k) at the first k >= 1 with hops <= k, else to the final node (metrics.py).
        hops = [int(bank.dist[s, agent[0], g]) for g in target[1 : n + 1]]
        want = next((h for k, h in enumerate(hops, start=1) if h <= k), hops[-1])
        assert r["dynamic_shortest_num_actions"] == want, (t, e)
        assert math.isclose(r["dynamic_shortest_path_length"], want * grid, abs_tol=1e-5)
        intercepted_early += int(want != hops[-1])
    assert intercepted_early > 0  # some intercepts are not the final node: the check is not the static one


def test_same_checkpoint_and_seed_give_the_same_numbers(evaluated, runs, tmp_path):
    out, report = evaluated
    again = evaluate(runs["fsa"], tmp_path / "again")
    assert again["metrics"] == report["metrics"] and again["trials"] == report["trials"]
    assert open(tmp_path / "again" / "episodes.jsonl").read() == open(os.path.join(out, "episodes.jsonl")).read()
    # Another episode-set seed is another set (so the equality above is not a constant).
    other = ev.make_episode_set("replica", "test", "telephone", EPISODES, TRIALS, seed=1)
    assert other.fingerprint() != report["episode_set"]["fingerprint"]


def test_episode_sets_are_identical_across_models(evaluated, runs, tmp_path):
    out_a, rep_a = evaluated
    # Untrained policies are near uniform (actor gain 0.01), and sampled with the set's shared keys they
    # would act alike; the greedy one does not.
    rep_b = evaluate(runs["concat"], tmp_path / "concat", greedy=True)
    assert rep_b["model"]["method"] == "SoundSpaces" and rep_a["model"]["method"] == "FSAAVN"
    assert rep_a["episode_set"]["fingerprint"] == rep_b["episode_set"]["fingerprint"]
    a = ev.read_records(os.path.join(out_a, "episodes.jsonl"))
    b = ev.read_records(tmp_path / "concat" / "episodes.jsonl")
    start = ("trial", "episode", "scene", "sound", "start_node", "start_heading", "target_start_node")
    assert [[r[k] for k in start] for r in a] == [[r[k] for k in start] for r in b]
    # The target moves the same way for both models, step for step, until either agent stops: its
    # positions before each of the first n actions agree (n: the shorter episode; after a STOP it stays).
    ta = np.load(os.path.join(out_a, "trajectories.npz"))["target_node"]
    tb = np.load(tmp_path / "concat" / "trajectories.npz")["target_node"]
    moved = 0
    for ra, rb in zip(a, b, strict=True):
        n = min(ra["num_actions"], rb["num_actions"])
        pa, pb = ta[ra["trial"], ra["episode"], :n], tb[rb["trial"], rb["episode"], :n]
        assert np.array_equal(pa, pb), (ra["trial"], ra["episode"])
        moved += int(np.any(pa != pa[0]))
    assert moved > 0  # some targets did move within the compared prefixes
    # ... while the two models act differently.
    assert [r["num_actions"] for r in a] != [r["num_actions"] for r in b]


def test_episode_set_is_seeded_stored_and_distinct_per_split(tmp_path):
    s1 = ev.make_episode_set("replica", "test", "telephone", 10, 2, seed=0)
    s2 = ev.make_episode_set("replica", "test", "telephone", 10, 2, seed=0)
    assert s1.fingerprint() == s2.fingerprint()
    s1.save(str(tmp_path / "set.npz"))
    back = ev.EpisodeSet.load(str(tmp_path / "set.npz"))
    assert back.fingerprint() == s1.fingerprint() and back.spec == s1.spec
    for args in [("replica", "val", "telephone"), ("replica", "test", "unheard"), ("mp3d", "test", "telephone")]:
        assert not np.array_equal(ev.make_episode_set(*args, 10, 2).reset_draws, s1.reset_draws), args
    assert s1.reset_draws.shape == (10, ev.avnav.NUM_DRAWS) and s1.step_keys.shape == (2, 10, 2)
    # The trials replay the same starts with their own motion keys.
    assert len({tuple(k) for k in s1.step_keys[:, 0]}) == 2
    (tmp_path / "bad.npz").write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="bad.npz"):
        ev.EpisodeSet.load(str(tmp_path / "bad.npz"))


def _loaded(run_dir):
    """(env, env_params, policy, params) of a run, on its test split: evaluate_run's very program."""
    loaded = load_run(run_dir)
    env, env_params, _ = build_env(loaded.config, "test")
    return env, env_params, loaded.policy, loaded.params(0)


@pytest.fixture(scope="module")
def tiny_env(runs, evaluated):
    return _loaded(runs["fsa"])


def _with_stop_bias(params, bias):
    """The policy with the STOP logit's bias moved by ``bias`` (huge: never / always STOP)."""
    actor = dict(params["actor"])
    actor["bias"] = actor["bias"].at[0].add(bias)
    return {**params, "actor": actor}


def _same(a, b):
    return all(np.array_equal(a.data[k], b.data[k]) for k in a.data)


def test_greedy_ignores_the_policy_keys(runs):
    """Greedy results do not depend on the set's policy keys (the concat run's greedy program again)."""
    env, env_params, policy, params = _loaded(runs["concat"])
    eset = ev.make_episode_set("replica", "test", "telephone", EPISODES, TRIALS)
    shuffled = dataclasses.replace(eset, policy_keys=eset.policy_keys[:, ::-1].copy())
    g1 = ev.run_episodes(env, env_params, policy, params, eset, greedy=True, batch_size=SLOTS, progress=False)
    g2 = ev.run_episodes(env, env_params, policy, params, shuffled, greedy=True, batch_size=SLOTS, progress=False)
    assert _same(g1, g2)


def test_sampling_reads_the_policy_keys(tiny_env):
    env, env_params, policy, params = tiny_env
    eset = ev.make_episode_set("replica", "test", "telephone", EPISODES, TRIALS)
    shuffled = dataclasses.replace(eset, policy_keys=eset.policy_keys[:, ::-1].copy())
    a = ev.run_episodes(env, env_params, policy, params, eset, batch_size=SLOTS, progress=False)
    b = ev.run_episodes(env, env_params, policy, params, shuffled, batch_size=SLOTS, progress=False)
    assert not np.array_equal(a.data["action"], b.data["action"])


@pytest.mark.slow
def test_results_do_not_depend_on_the_number_of_slots(tiny_env):
    """A job's result depends on its draws and keys only (another slot count compiles anew: ~15 s)."""
    env, env_params, policy, params = tiny_env
    eset = ev.make_episode_set("replica", "test", "telephone", EPISODES, TRIALS)
    a = ev.run_episodes(env, env_params, policy, params, eset, batch_size=SLOTS, progress=False)
    b = ev.run_episodes(env, env_params, policy, params, eset, batch_size=EPISODES * TRIALS, progress=False)
    assert _same(a, b)


def test_step_limit_and_immediate_stop(tiny_env):
    env, env_params, policy, params = tiny_env
    eset = ev.make_episode_set("replica", "test", "telephone", EPISODES, TRIALS)
    never = ev.run_episodes(env, env_params, policy, _with_stop_bias(params, -1e4), eset, batch_size=SLOTS,
                            progress=False)
    assert np.all(never.data["num_actions"] == MAX_STEPS) and np.all(never.data["truncated"])
    assert not never.data["success"].any() and np.all(never.data["action"] != 0)
    at_once = ev.run_episodes(env, env_params, policy, _with_stop_bias(params, 1e4), eset, batch_size=SLOTS,
                              progress=False)
    assert np.all(at_once.data["num_actions"] == 1) and np.all(at_once.data["path_length"] == 0)
    # Starts are at least one hop from the target, so stopping at once never succeeds.
    assert at_once.trial_metrics()[0]["SRT"] == 0.0
    # The target does not move on STOP: its final node is its start node.
    assert np.array_equal(at_once.data["target_final_node"], at_once.data["target_start_node"])


def _fake_report(method, fusion, env, split, splt, fingerprint="f"):
    metrics = {m: {"mean": splt, "std": 0.001} for m in ev.METRIC_NAMES}
    return {"model": {"method": method, "fusion": fusion, "modality": "depth"}, "env": env, "sound_split": split,
            "scene_split": "test", "metrics": metrics, "run_name": method, "scenes": ["s"], "max_steps": 500,
            "episode_set": {"fingerprint": fingerprint}}


def test_compare_table_bolds_the_best_and_warns_on_different_sets():
    reps = [_fake_report("FSAAVN", "fsa", "replica", "telephone", 0.5),
            _fake_report("SoundSpaces", "concat", "replica", "telephone", 0.4),
            _fake_report("FSAAVN", "fsa", "mp3d", "heard", 0.2)]
    table = ev.compare_table(reps)
    lines = table.splitlines()
    assert "Replica Telephone SPLT (↑)" in lines[2] and "Matterport3D Multiple heard SRT (↑)" in lines[2]
    fsa = next(line for line in lines if line.startswith("| FSAAVN"))
    ss = next(line for line in lines if line.startswith("| SoundSpaces"))
    assert "**0.500**" in fsa and "**" not in ss and "–" in ss  # SoundSpaces has no mp3d column
    assert "0.200" in fsa and "**0.200**" not in fsa  # a column with a single entry is not "best"
    assert "warning" not in table
    # NAT is lower-better: the smaller mean is bold.
    nat = ev.compare_table(reps[:2], metrics=("NAT",))
    assert "**0.4**" in next(line for line in nat.splitlines() if line.startswith("| SoundSpaces"))
    reps[1]["episode_set"]["fingerprint"] = "g"
    assert "warning" in ev.compare_table(reps)
    assert "\\textbf{0.500}" in ev.compare_table(reps, latex=True)


def test_older_eval_files_without_dspl_give_tables_with_a_dash():
    """eval.json files written before DSPL/DSNA have the paper's 8 metrics only: every table still
    renders, with a dash in their columns, and a table of old files alone has no such columns."""
    new = _fake_report("FSAAVN", "fsa", "replica", "telephone", 0.5)
    new["metrics"].update({"DSPL": {"mean": 0.25, "std": 0.01}, "DSNA": {"mean": 0.125, "std": 0.02}})
    old = _fake_report("SoundSpaces", "concat", "replica", "telephone", 0.4)
    md = ev.appendix_table_md([new, old])
    head, _, row_new, row_old = md.splitlines()
    assert head.endswith("| NDTGT (↓) | DSPL (↑) | DSNA (↑) |")
    assert row_new.endswith("| **0.250±0.010** | **0.125±0.020** |") and row_old.endswith("| – | – |")
    tex = ev.appendix_table_tex([new, old], "caption")
    assert "\\begin{tabular}{lll|cccccccc|cc}" in tex and "& -- & -- \\\\" in tex
    assert "DSPL" not in ev.appendix_table_md([old]) and "{lll|cccccccc}" in ev.appendix_table_tex([old], "c")
    table = ev.compare_table([new, old], metrics=ev.table_metrics([new, old]))
    assert "Replica Telephone DSNA (↑)" in table.splitlines()[2]
    old_row = next(line for line in table.splitlines() if line.startswith("| SoundSpaces"))
    assert old_row.endswith("| – | – |")
    assert ev.table_metrics([old]) == ev.METRIC_NAMES


def test_compare_cli_on_evaluated_runs(evaluated, runs, tmp_path):
    out, _ = evaluated
    other = tmp_path / "concat-eval"
    evaluate(runs["concat"], other, greedy=True)
    res = subprocess.run([sys.executable, "-m", "fsaavn_jax.evaluate", "--compare", str(out), str(other),
                          "--metrics", "all"], capture_output=True, text=True, check=True)
    assert "| FSAAVN | FSA | Blind |" in res.stdout and "| SoundSpaces | Concat | Blind |" in res.stdout
    assert "NDTGT" in res.stdout and "DSPL" in res.stdout and "warning" not in res.stdout
    with pytest.raises(FileNotFoundError, match="no evaluation under"):
        ev.find_eval(str(tmp_path / "nothing"))


@pytest.mark.slow
def test_smoke_trained_run_end_to_end(tmp_path):
    """python -m fsaavn_jax.train --preset smoke, then python -m fsaavn_jax.evaluate on it (about 3 min)."""
    subprocess.run([sys.executable, "-m", "fsaavn_jax.train", "--preset", "smoke", "--out", str(tmp_path),
                    "--name", "smoke"], check=True, capture_output=True)
    run_dir = tmp_path / "smoke"
    res = subprocess.run([sys.executable, "-m", "fsaavn_jax.evaluate", "--run", str(run_dir), "--episodes", "16",
                          "--trials", "2", "--batch-size", "16", "--render", "1", "--no-progress"],
                         capture_output=True, text=True, check=True)
    assert "| FSAAVN | Depth | Telephone |" in res.stdout
    out = run_dir / "eval" / "test-u8-sample"
    report = json.loads((out / "eval.json").read_text())
    assert report["checkpoint_update"] == 8 and report["scene_split"] == "test"
    assert len(report["scenes"]) == 2 and all(s.startswith("replica/") for s in report["scenes"])
    records = ev.read_records(out / "episodes.jsonl")
    assert len(records) == 32
    for t in range(2):
        got = paper_metrics([r for r in records if r["trial"] == t])
        assert all(math.isclose(report["trials"][t][m], got[m], rel_tol=1e-9, abs_tol=1e-9) for m in got)
    assert (out / "render" / "trial0_ep0000.png").exists() and (out / "render" / "trial0_ep0000.gif").exists()


def _stored_eval(path, values: dict, trials: list | None = None):
    """An eval-s*.json as results.py reads it: metric -> mean (std 0), and per-trial values."""
    report = {"metrics": {m: {"mean": v, "std": 0.0} for m, v in values.items()}, "trials": trials or [values]}
    path.write_text(json.dumps(report))


def test_results_tables_have_dspl_where_present_and_a_dash_for_older_files(tmp_path):
    """fsaavn_jax/results.py: DSPL and DSNA in the controls' all-metric table and in a table of their
    own beside table 1 once a row has them; stored eval files without them give dashes, not errors."""
    from fsaavn_jax import protocol as protocols
    from fsaavn_jax.protocol import Row
    from fsaavn_jax.results import row_values, table_md, write_tables

    p = protocols.get("cpu")
    paper = dict.fromkeys(ev.METRIC_NAMES, 0.0)
    fsa = Row("replica", "telephone", fusion="fsa", audio="table")  # table 1's FSAAVN row
    rnd = Row("replica", "telephone", random=True)
    (tmp_path / fsa.key).mkdir()
    (tmp_path / rnd.key).mkdir()
    _stored_eval(tmp_path / rnd.key / "eval-s0.json", paper, trials=[paper, paper])  # an older file: no DSPL
    for seed in range(3):  # written before DSPL/DSNA too
        _stored_eval(tmp_path / fsa.key / f"eval-s{seed}.json", paper)
    old = write_tables(p, ["table1", "controls"], str(tmp_path))
    assert "DSPL" not in old.split("**Controls")[0]  # no DSPL table beside table 1 ...
    controls_all = old.split("**Controls")[-1]
    assert "Replica Telephone DSPL" in controls_all  # ... but the columns of the all-metric table,
    rnd_line = next(line for line in controls_all.splitlines() if line.startswith("| uniform random policy"))
    cells = [c.strip() for c in rnd_line.split("|")[1:-1]]  # row, 10 Telephone metrics, 10 unheard, n
    assert cells[9:11] == ["–", "–"] and cells[1] == "0.000 ± 0.000"  # dashes for the files without them
    assert cells[-1] == "2/0"  # n: 2 trials on Telephone, nothing stored on unheard
    # Seeds with DSPL 0.2, 0.25, 0.3 and DSNA 0.1, 0.1, 0.1: mean 0.25, s = 0.05, h = t(0.975, 2) 0.05/sqrt(3).
    for seed, (dspl, dsna) in enumerate([(0.2, 0.1), (0.25, 0.1), (0.3, 0.1)]):
        _stored_eval(tmp_path / fsa.key / f"eval-s{seed}.json", {**paper, "DSPL": dspl, "DSNA": dsna})
    assert row_values(str(tmp_path), fsa)["DSPL"] == [0.2, 0.25, 0.3] and "DSPL" not in row_values(str(tmp_path), rnd)
    h = 4.302653 * 0.05 / math.sqrt(3)
    text = table_md(p, "table1", str(tmp_path), metrics=("DSPL", "DSNA"))
    fsa_line = next(line for line in text.splitlines()
                    if line.startswith("| FSAAVN (FSA), depth, trained on audio tables |"))
    assert f"| 0.250 ± {h:.3f} | 0.100 ± 0.000 |" in fsa_line
    new = write_tables(p, ["table1", "controls"], str(tmp_path))
    assert f"0.250 ± {h:.3f}" in new.split("**Controls")[0]  # now table 1 has its DSPL/DSNA table
    # A seed without them (an older file among newer ones): no DSPL cell from a part of the seeds.
    _stored_eval(tmp_path / fsa.key / "eval-s3.json", paper)
    assert "DSPL" not in row_values(str(tmp_path), fsa)


def test_waypoint_agents_env_measures_the_intercept_at_every_low_level_step():
    """``with_dynamic_metrics`` reaches a waypoint agent's low-level env: a macro step's ``info`` (its
    last low-level step's) carries the intercept, tracked in the low-level state, and the checkpointed
    (training) wrapper is left as it was."""
    from fsaavn_jax.agents import wrap_env
    from fsaavn_jax.envs import AVNavEnv
    from fsaavn_jax.envs.avnav import DynamicEnvState, EnvState
    from fsaavn_jax.scenes import SceneBank, from_ascii

    scene = from_ascii("#######\n#.....#\n#.....#\n#######", grid_size=1.0, image_size=8)
    base = AVNavEnv(SceneBank.stack([scene]))
    wenv, params = wrap_env("cmhm", "replica", base, base.default_params)
    dyn = ev.with_dynamic_metrics(wenv)
    assert type(dyn) is type(wenv) and dyn.env.config.dynamic_metrics and not wenv.env.config.dynamic_metrics
    assert ev.with_dynamic_metrics(dyn) is dyn
    draws = jax.random.uniform(jax.random.PRNGKey(0), (ev.avnav.NUM_DRAWS,))
    assert type(wenv.reset_from_draws(draws, params).env) is EnvState
    state = dyn.reset_from_draws(draws, params)
    assert type(state.env) is DynamicEnvState
    step = jax.jit(dyn.step_from_draws)
    dist = np.asarray(params.bank.dist[0])
    start, target0 = int(state.env.start_node), int(state.env.target_node)
    # The centre cell is one low-level STOP: k = 1, the target has not moved, h = h(start, g_0).
    _, _, _, done, info = step(draws, state, np.int32(dyn.waypoint_config.stop_index), params)
    assert bool(done) and int(info["num_actions"]) == 1
    assert int(info["dynamic_shortest_num_actions"]) == dist[start, target0]
    # A waypoint: up to 10 low-level steps, each one tested (the state carries the intercept on).
    _, state2, _, done, info = step(draws, state, np.int32(0), params)
    n, hops = int(info["num_actions"]), int(info["dynamic_shortest_num_actions"])
    assert n >= 1 and float(info["dynamic_shortest_path_length"]) == hops * 1.0
    if not bool(done):
        assert int(state2.env.intercept_hops) == hops and int(state2.env.step_count) == n
    if hops > n:  # not intercepted yet: the hops follow the target
        assert hops == dist[start, int(info["target_final_node"])]
