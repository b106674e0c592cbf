"""Sweeps: --sweep parsing and its errors, the variants of one program equal separate runs, the
run-directory layout, resume, Ctrl-C and NaN; the fusion switch's parameter superset equals the
standalone policies (outputs, PPO training, load_run of a variant directory)."""

import csv
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax.checkpoint import Checkpointer
from fsaavn_jax.models.policy import (
    ActorCritic,
    PolicyConfig,
    embed_in_switch,
    extract_from_switch,
    init_policy,
    switch_residue,
)
from fsaavn_jax.sweep import grid_variants, parse_sweep, variant_dir_name
from fsaavn_jax.runs import CONFIG_FIELDS, load_run
from fsaavn_jax.train import parse_args, run

LRS = ("1e-4", "1e-3")


def _smoke(tmp_path, name, *extra):
    """The smallest CLI runs: blind, built-in text maps, 4 envs x 16 steps, 2 updates per chunk."""
    return parse_args(["--preset", "smoke", "--env", "mp3d", "--modality", "blind", "--scenes", "builtin",
                       "--updates-per-chunk", "2", "--checkpoint-every", "2", "--out", str(tmp_path),
                       "--name", name, *extra])


SWEEP = ["--sweep", "lr=" + ",".join(LRS)]
DIRS = ["lr=0.0001", "lr=0.001"]


@pytest.fixture(scope="module")
def lr_sweep(tmp_path_factory):
    """A 2-variant lr sweep of 2 updates (tests that resume it work on a copy)."""
    return run(_smoke(tmp_path_factory.mktemp("lr-sweep"), "sweep", "--num-updates", "2", *SWEEP))


def _restore(run_dir, update):
    ck = Checkpointer(run_dir)
    try:
        return ck.restore(update=update)  # as orbax stored it: nested dicts of arrays
    finally:
        ck.close()


def _rows(run_dir):
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as fh:
        return list(csv.DictReader(fh))


def _flat(tree):
    return np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(tree)])


# --------------------------------------------------------------------------------------- parsing
def test_sweep_flags_make_a_grid_of_variants():
    grid = parse_sweep(["lr=1e-4,3e-4", "fusion=fsa,em", "ent-coef=0.01"], CONFIG_FIELDS)
    assert grid == {"lr": (1e-4, 3e-4), "fusion": ("fsa", "em"), "ent_coef": (0.01,)}
    variants = grid_variants(grid)
    assert len(variants) == 4 and variants[1] == {"lr": 1e-4, "fusion": "em", "ent_coef": 0.01}
    assert [variant_dir_name(v) for v in variants[:2]] == ["lr=0.0001,fusion=fsa,ent_coef=0.01",
                                                          "lr=0.0001,fusion=em,ent_coef=0.01"]
    assert parse_args(["--sweep", "lr=1e-4,3e-4", "--sweep", "gamma=0.9"]).sweep == ("lr=1e-4,3e-4", "gamma=0.9")
    assert parse_args([]).sweep == ()


@pytest.mark.parametrize("specs, problem", [
    (["lr"], "expected FIELD=V1,V2"),
    (["=1,2"], "no field before"),
    (["lr="], "empty value"),
    (["lr=1e-4,,1e-3"], "empty value"),
    (["lr=fast"], "'fast' is not a number"),
    (["lr=nan"], "not a finite number"),
    (["fusion=fsa,sum"], "'sum' is not a fusion"),
    (["lr=1e-4,0.0001"], "0.0001 is repeated"),
    (["lr=1e-4", "lr=1e-3"], "lr is given twice"),
    (["hidden_size=16,32"], "hidden_size cannot vary inside one program"),
    (["num-envs=2,4"], "num_envs cannot vary inside one program"),
    (["seed=1,2"], "use --num-seeds"),
    (["learning_rate=1e-4"], "unknown field 'learning_rate'"),
])
def test_sweep_flag_errors_name_the_flag_and_the_problem(specs, problem, capsys):
    with pytest.raises(ValueError, match="--sweep") as err:
        parse_sweep(specs, CONFIG_FIELDS)
    assert problem in str(err.value)
    argv = [a for spec in specs for a in ("--sweep", spec)]
    with pytest.raises(SystemExit):
        parse_args(argv)
    assert problem in capsys.readouterr().err


def test_sweep_refuses_resume_and_an_unused_reward_term(tmp_path):
    with pytest.raises(ValueError, match="--sweep cannot be combined with --resume"):
        run(parse_args(["--resume", str(tmp_path), "--sweep", "lr=1e-4"]))
    with pytest.raises(ValueError, match="paper reward does not use it"):
        run(_smoke(tmp_path, "r", "--reward", "paper", "--sweep", "distance_reward_scale=0.5,1"))
    assert not os.path.exists(tmp_path / "r")  # refused before writing anything


# ------------------------------------------------------------------------ hyper-parameter sweeps
def test_lr_sweep_in_one_program_equals_separate_runs_and_writes_ordinary_run_dirs(lr_sweep, tmp_path):
    from fsaavn_jax.runs import hyperparams

    root = lr_sweep
    singles = [run(_smoke(tmp_path, f"lr{lr}", "--num-updates", "2", "--lr", lr)) for lr in LRS]

    # The layout: sweep.json, and one ordinary run directory per variant.
    spec = json.load(open(os.path.join(root, "sweep.json")))
    assert spec["grid"] == {"lr": [1e-4, 1e-3]} and spec["seeds"] == [0] and spec["members"] == 2
    dirs = [v["dir"] for v in spec["variants"]]
    assert dirs == ["lr=0.0001", "lr=0.001"] and sorted(os.listdir(root)) == sorted(dirs + ["sweep.json"])
    with pytest.raises(FileNotFoundError, match="is a sweep"):
        load_run(root)
    for d, lr, single in zip(dirs, LRS, singles):
        vdir = os.path.join(root, d)
        saved = json.load(open(os.path.join(vdir, "config.json")))
        plain = json.load(open(os.path.join(single, "config.json")))
        assert saved["lr"] == float(lr) and saved["sweep"] == []
        # The same config as the separate run, but for where it lives.
        assert {k: v for k, v in saved.items() if k not in ("out", "name")} == \
            {k: v for k, v in plain.items() if k not in ("out", "name")}
        assert sorted(os.listdir(vdir)) == ["checkpoints", "config.json", "metrics.csv", "tb"]
        assert os.listdir(os.path.join(vdir, "tb")) == ["seed0"] and os.listdir(os.path.join(vdir, "checkpoints")) == ["2"]
        assert [(r["seed"], r["update"]) for r in _rows(vdir)] == [("0", "2")]
        loaded = load_run(vdir)
        assert loaded.config.lr == float(lr) and loaded.update == 2 and loaded.seeds == [0]
        assert float(loaded.runner.hparams.lr) == np.float32(lr)

        # The variant trained as its separate run did: the same episodes, and the same parameter
        # update up to float reordering under vmap (the tolerance of test_ppo's vmapped seeds).
        a, b = _restore(vdir, 2), _restore(single, 2)
        np.testing.assert_array_equal(a["env_state"]["agent_node"], b["env_state"]["agent_node"])
        np.testing.assert_array_equal(a["env_state"]["target_node"], b["env_state"]["target_node"])
        start = jax.jit(loaded.trainer.init)(jax.random.PRNGKey(0), hyperparams(loaded.config, loaded.env_params))
        p0 = _flat(start.train_state.params)
        d_single, d_sweep = _flat(b["train_state"]["params"]) - p0, _flat(a["train_state"]["params"]) - p0
        assert np.linalg.norm(d_single) > 0
        assert np.linalg.norm(d_sweep - d_single) < 1e-2 * np.linalg.norm(d_single)
    # The two variants really differ.
    assert not np.allclose(_flat(_restore(os.path.join(root, dirs[0]), 2)["train_state"]["params"]),
                           _flat(_restore(os.path.join(root, dirs[1]), 2)["train_state"]["params"]))


def test_sweep_resumes_exactly_and_ctrl_c_and_nan_save_every_variant(lr_sweep, tmp_path, monkeypatch, capsys):
    import shutil

    import fsaavn_jax.train as train_mod

    sweep, dirs = SWEEP, DIRS  # the program of the test above
    straight = run(_smoke(tmp_path, "straight", "--num-updates", "4", *sweep))
    first = shutil.copytree(lr_sweep, tmp_path / "split")  # a sweep stopped after 2 updates
    resumed = run(parse_args(["--resume", str(first), "--num-updates", "4"]))
    assert resumed == str(first)

    def same_as_straight(run_root):
        for d in dirs:
            a, b = _restore(os.path.join(straight, d), 4), _restore(os.path.join(run_root, d), 4)
            for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
                np.testing.assert_array_equal(x, y)  # the whole state, bitwise on CPU
            rows_a, rows_b = _rows(os.path.join(straight, d)), _rows(os.path.join(run_root, d))
            assert [r["update"] for r in rows_b] == ["2", "4"]
            for ra, rb in zip(rows_a, rows_b):
                assert ra["total_loss"] == rb["total_loss"] and ra["SRT"] == rb["SRT"]

    same_as_straight(resumed)
    # Stopped between the saves of two variants: the sweep resumes from the newest update that
    # every variant has, and gets to the same state.
    shutil.rmtree(os.path.join(resumed, dirs[1], "checkpoints", "4"))
    capsys.readouterr()
    run(parse_args(["--resume", resumed, "--num-updates", "4"]))
    assert "resumed from the checkpoint of update 2 of every variant" in capsys.readouterr().out
    same_as_straight(resumed)
    with pytest.raises(FileExistsError, match="--resume"):
        run(_smoke(tmp_path, "straight", "--num-updates", "2", *sweep))

    # Ctrl-C and NaN: every variant keeps the last good state (chunk_summary runs once per member).
    real = train_mod.chunk_summary
    calls = {"n": 0}

    def interrupt_in_second_chunk(metrics):
        calls["n"] += 1
        if calls["n"] == 3:  # the second chunk's first member
            raise KeyboardInterrupt
        return real(metrics)

    monkeypatch.setattr(train_mod, "chunk_summary", interrupt_in_second_chunk)
    with pytest.raises(SystemExit) as exit_info:
        run(_smoke(tmp_path, "ctrl-c", "--num-updates", "6", "--checkpoint-every", "6", *sweep))
    assert exit_info.value.code == 130
    for d in dirs:
        assert os.listdir(tmp_path / "ctrl-c" / d / "checkpoints") == ["2"]

    calls["n"] = 0

    def nan_in_second_variant(metrics):
        calls["n"] += 1
        losses, paper = real(metrics)
        if calls["n"] == 4:  # the second chunk's second member: lr 1e-3
            losses["total_loss"] = float("nan")
        return losses, paper

    monkeypatch.setattr(train_mod, "chunk_summary", nan_in_second_variant)
    with pytest.raises(FloatingPointError, match=r"\(lr=0\.001 seed 0\).*checkpoint of update 2 in the checkpoints/ "
                                                 r"of every variant"):
        run(_smoke(tmp_path, "nan", "--num-updates", "6", "--checkpoint-every", "6", *sweep))
    for d in dirs:
        assert os.listdir(tmp_path / "nan" / d / "checkpoints") == ["2"]


# ---------------------------------------------------------------------------- the fusion switch
SMALL = dict(modality="depth", audio_shape=(65, 26, 2), visual_shape=(36, 36), hidden_size=16)
ALL_FUSIONS = ("fsa", "concat", "emul", "em", "fsa2")


def _obs(t, b, seed=0):
    rng = np.random.default_rng(seed)
    return {"spectrogram": jnp.asarray(rng.uniform(0, 3, (t, b, 65, 26, 2)), jnp.float32),
            "depth": jnp.asarray(rng.uniform(size=(t, b, 36, 36, 1)), jnp.float32)}


def test_fusion_switch_with_embedded_params_is_each_standalone_policy():
    switch = ActorCritic(PolicyConfig(fusion="switch", fusions=ALL_FUSIONS, **SMALL))
    assert switch.config.gru_input == 32 and switch.config.name.startswith("switch(fsa|concat|emul|em|fsa2)")
    # One random superset (from the shapes alone: compiling the initialisers costs more than the
    # test); each fusion's standalone parameters are its slice, a valid standalone tree of random
    # values, embedded back with zeros where that fusion has no weights.
    rng = np.random.default_rng(0)
    shapes = jax.eval_shape(lambda k: init_policy(switch, k), jax.random.key(0, impl="rbg"))["params"]
    superset = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=x.shape) / np.sqrt(x.shape[0]),
                                                            jnp.float32), shapes)
    t, b = 3, 2
    obs, done = _obs(t, b), jnp.zeros((t, b), bool).at[1, 0].set(True)
    h0 = jnp.asarray(np.random.default_rng(1).normal(size=(b, 16)), jnp.float32)
    embedded, want = [], []
    for f in ALL_FUSIONS:
        policy = ActorCritic(PolicyConfig(fusion=f, **SMALL))
        width = policy.config.gru_input
        params = extract_from_switch(superset, f, width)
        assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(
            jax.eval_shape(lambda k: init_policy(policy, k), jax.random.key(0, impl="rbg"))["params"])
        e = embed_in_switch(params, f, superset)
        for x, y in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(extract_from_switch(e, f, width))):
            np.testing.assert_array_equal(x, y)
        # What f does not use: random in the superset, zero once embedded.
        assert any(np.any(x) for x in switch_residue(superset, f, width))
        assert not any(np.any(x) for x in switch_residue(e, f, width))
        embedded.append(e)
        want.append(jax.jit(policy.apply)({"params": params}, h0, (obs, done)))
    # All five branches in one vmapped call, the index batched as in a sweep.
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *embedded)
    got = jax.jit(jax.vmap(lambda p, i: switch.apply({"params": p}, h0, (obs, done), fusion_index=i)))(
        stacked, jnp.arange(len(ALL_FUSIONS), dtype=jnp.int32))
    for i, f in enumerate(ALL_FUSIONS):
        for g, w in zip(got, want[i]):
            np.testing.assert_allclose(g[i], w, rtol=1e-5, atol=1e-5, err_msg=f)
    assert not np.allclose(want[0][1], want[1][1])  # the fusions really differ
    with pytest.raises(ValueError, match="needs fusion_index"):
        switch.apply({"params": superset}, h0, (obs, done))
    with pytest.raises(ValueError, match="fusions"):
        PolicyConfig(fusion="switch", fusions=("fsa", "fsa"))
    with pytest.raises(ValueError, match="only for fusion 'switch'"):
        PolicyConfig(fusion="fsa", fusions=("fsa",))


ROOM = """
#######
#.....#
#.#...#
#.....#
#######
"""


@pytest.mark.slow  # nine compilations of whole PPO programs: minutes on 2 cores
def test_four_fusion_switch_training_equals_the_four_standalone_trainings():
    from fsaavn_jax.envs import AVNavEnv, EnvConfig
    from fsaavn_jax.ppo import Hyperparams, PPOConfig, make_train, policy_config_for
    from fsaavn_jax.scenes import SceneBank, from_ascii
    from fsaavn_jax.sweep import Members

    fusions = ("fsa", "concat", "emul", "em")
    scene = from_ascii(ROOM, grid_size=1.0, image_size=36, sample_rate=16000)
    env = AVNavEnv(SceneBank.stack([scene]), EnvConfig(modality="depth", reward="soundspaces"))
    env_params = env.default_params.replace(max_steps=12)
    ppo = PPOConfig(num_envs=4, num_steps=24, num_updates=3, num_minibatches=2)
    policy = lambda **kw: ActorCritic(policy_config_for(env, hidden_size=16, **kw))  # noqa: E731
    trainers = {f: make_train(ppo, env, env_params, policy(fusion=f)) for f in fusions}
    program = make_train(ppo, env, env_params, policy(fusion="switch", fusions=fusions))
    hp = Hyperparams.from_config(ppo, env_params)
    key = jax.random.PRNGKey(3)
    starts = [jax.jit(trainers[f].init)(key, hp) for f in fusions]
    singles = [trainers[f].chunk(s, 3)[0] for f, s in zip(fusions, starts)]
    members = Members(1, fusions, program, trainers, hp)
    runner = members.join(starts)
    assert runner.train_state.params["gru"]["w_ih"].shape == (4, 32, 48)
    trained, _ = jax.jit(jax.vmap(lambda r: program.chunk(r, 3)))(runner)
    # The weights a variant does not use got exactly zero gradients: still exactly zero, and so are
    # Adam's moments of them (split checks both, and raises otherwise).
    emul = jax.tree_util.tree_map(lambda x: x[2], trained.train_state.params)
    assert not np.any(emul["gru"]["w_ih"][16:]) and not np.any(emul["fusion"]["fsa"]["W1"]["kernel"])
    assert np.any(jax.tree_util.tree_map(lambda x: x[0], trained.train_state.params)["fusion"]["fsa"]["W1"]["kernel"])
    for f, single, start, got in zip(fusions, singles, starts, members.split(trained)):
        np.testing.assert_array_equal(got.env_state.agent_node, single.env_state.agent_node, err_msg=f)
        np.testing.assert_array_equal(got.env_state.target_node, single.env_state.target_node, err_msg=f)
        p0 = _flat(start.train_state.params)
        d_single, d_switch = _flat(single.train_state.params) - p0, _flat(got.train_state.params) - p0
        assert np.linalg.norm(d_single) > 0
        assert np.linalg.norm(d_switch - d_single) < 1e-2 * np.linalg.norm(d_single), f


@pytest.mark.slow  # a switch program and an init program per fusion to compile: 45-90 s each on 2 cores
@pytest.mark.parametrize("modality, seeds", [
    # blind, all fusions are 16 wide: fsa keeps its FSA weights, emul drops them; 2 seeds, so the
    # members are [emul s0, emul s1, fsa s0, fsa s1]
    ("blind", 2),
    ("depth", 2),  # with vision emul's GRU input is padded 16 -> 32
])
def test_fusion_sweep_variant_dirs_load_as_their_standalone_network(tmp_path, monkeypatch, modality, seeds):
    """load_run of each variant directory of a fusion sweep rebuilds its standalone network, with
    the logits and values the switch policy gave with the program's (superset) state that was saved."""
    import fsaavn_jax.sweep as sweep_mod
    from fsaavn_jax.runs import build_env, make_policy

    saved = []
    real_split = sweep_mod.Members.split

    def keep_program_state(self, runner):
        saved.append(runner)
        return real_split(self, runner)

    monkeypatch.setattr(sweep_mod.Members, "split", keep_program_state)
    fusions = ("emul", "fsa")
    root = run(parse_args(["--preset", "smoke", "--env", "mp3d", "--modality", modality, "--scenes", "builtin",
                           "--image-size", "36", "--hidden-size", "16", "--num-envs", "2", "--num-updates", "2",
                           "--updates-per-chunk", "2", "--num-seeds", str(seeds), "--out", str(tmp_path),
                           "--name", "fus", "--sweep", "fusion=" + ",".join(fusions)]))
    program_state = saved[-1]
    assert program_state.train_state.params["gru"]["w_ih"].shape[:2] == (2 * seeds, 16 if modality == "blind" else 32)
    config = load_run(os.path.join(root, "fusion=emul")).config
    env, _, _ = build_env(config)
    switch = make_policy(env, config, fusion="switch", fusions=fusions)
    obs = _obs(2, 3, seed=4)
    if modality == "blind":
        del obs["depth"]
    done = jnp.zeros((2, 3), bool)
    h0 = jnp.zeros((3, 16), jnp.float32)
    for v, f in enumerate(fusions):
        loaded = load_run(os.path.join(root, f"fusion={f}"))
        assert loaded.config.fusion == f and loaded.policy.config.fusion == f
        assert loaded.seeds == list(range(seeds)) and ("fusion" in loaded.params(0)) == (f == "fsa")
        for s in range(seeds):
            params = jax.tree_util.tree_map(lambda x: x[v * seeds + s], program_state.train_state.params)
            _, want, want_v = switch.apply({"params": params}, h0, (obs, done), fusion_index=jnp.int32(v))
            _, got, got_v = loaded.policy.apply({"params": loaded.params(s)}, h0, (obs, done))
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(got_v, want_v, rtol=1e-5, atol=1e-5)
