"""``--agent`` (agents.py): the flag and its checks, the waypoint agents' env interface, and (slow)
tiny-room training, resume and evaluation of AV-WaN and CMHM through the real CLI."""

import csv
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax import agents
from fsaavn_jax.envs.waypoint import WaypointState
from fsaavn_jax.models.avwan import AVWaNPolicy
from fsaavn_jax.models.cmhm import CMHMPolicy
from fsaavn_jax.runs import build_env, resolve
from fsaavn_jax.train import main, parse_args, run

# Small runs: 2 environments x 8 macro steps, a narrow network, 64 px (the tiny preset's room).
SMALL = ["--preset", "tiny", "--num-envs", "2", "--num-steps", "8", "--hidden-size", "32",
         "--updates-per-chunk", "1", "--checkpoint-every", "2"]


# The smoke preset (procedural scenes, rendered audio), cut to 2 environments x 4 macro steps x 2
# updates on one scene: the whole CLI path (train, checkpoint, evaluate) in the fast suite.
SMOKE = ["--preset", "smoke", "--num-envs", "2", "--num-steps", "4", "--num-updates", "2", "--hidden-size", "16",
         "--updates-per-chunk", "1", "--checkpoint-every", "2", "--num-scenes", "1"]
PAPER_METRICS = ("SPLT", "SSPLT", "SRT", "R_mean", "NAT", "SNAT", "DTGT", "NDTGT")


def _cli(capsys, argv):
    """(exit status, stderr) of ``python -m fsaavn_jax.train argv``, run in this process."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    return info.value.code, capsys.readouterr().err


def test_agent_is_a_flag_with_help_and_a_bad_value_is_one_line(capsys, tmp_path):
    with pytest.raises(SystemExit):
        parse_args(["--help"])
    text = capsys.readouterr().out
    assert "--agent {fsaavn,avwan,cmhm}" in text and "AV-WaN" in text
    status, err = _cli(capsys, ["--agent", "nope", "--out", str(tmp_path)])
    assert status == 2 and len(err.strip().splitlines()) == 1 and "--agent" in err and "nope" in err
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("flags,flag", [
    (["--agent", "avwan", "--fusion", "concat"], "--agent"),
    (["--agent", "cmhm", "--encoder", "vit-v"], "--agent"),
    (["--agent", "cmhm", "--modality", "blind"], "--modality"),
    (["--agent", "avwan", "--encoder-chunk", "4"], "--encoder-chunk"),
    (["--agent", "avwan", "--sweep", "fusion=fsa,concat"], "--sweep"),
    (["--agent", "avwan", "--gm-pool", "3"], "--gm-pool"),
    (["--agent", "cmhm", "--precision", "bf16"], "--precision"),
    (["--gm-pool", "2"], "--gm-pool"),  # FSAAVN has no map to pool
])
def test_agent_cross_checks_are_one_line_before_anything_is_built(flags, flag, capsys, tmp_path):
    status, err = _cli(capsys, [*SMALL, *flags, "--out", str(tmp_path), "--name", "r"])
    assert status == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith("fsaavn_jax: error: " + flag), err
    assert not os.path.exists(tmp_path / "r")


def test_agent_defaults_resolve():
    for agent, scale in (("fsaavn", 1.0), ("avwan", 0.25), ("cmhm", 0.25)):
        c = resolve(parse_args(["--agent", agent]))
        assert c.distance_reward_scale == scale and c.reward == "soundspaces", agent
        assert c.name.startswith(f"replica-{'fsa' if agent == 'fsaavn' else agent}-")
    explicit = resolve(parse_args(["--agent", "avwan", "--distance-reward-scale", "1.0"]))
    assert explicit.distance_reward_scale == 1.0
    # Linear lr and clip decay: on for the baselines (their train yamls), off for FSAAVN (Table 4);
    # an explicit flag wins either way, and the PPOConfig gets the resolved value.
    from fsaavn_jax.runs import ppo_config

    for agent, on in (("fsaavn", False), ("avwan", True), ("cmhm", True)):
        ppo = ppo_config(resolve(parse_args(["--agent", agent])))
        assert (ppo.anneal_lr, ppo.anneal_clip) == (on, on), agent
    off = resolve(parse_args(["--agent", "cmhm", "--no-anneal-lr"]))
    assert (off.anneal_lr, off.anneal_clip) == (False, True)
    assert resolve(parse_args(["--anneal-clip"])).anneal_clip is True
    assert agents.map_config("avwan", "replica").gm_size == 200 and agents.map_config("avwan", "mp3d").gm_size == 400
    cm = agents.map_config("cmhm", "mp3d")
    assert (cm.gm_size, cm.action_map_size) == (200, 3)


@pytest.fixture(scope="module")
def tiny_avwan():
    env, params, _ = build_env(resolve(parse_args([*SMALL, "--agent", "avwan", "--name", "x"])))
    return env, params


def test_waypoint_agent_env_reads_as_the_step_level_env(tiny_avwan):
    env, params = tiny_avwan
    assert isinstance(env, agents.WaypointAgentEnv) and isinstance(params, agents.WaypointAgentParams)
    assert float(params.distance_reward_scale) == 0.25 and int(params.max_steps) == 60  # the low-level env's
    moved = params.replace(p_move=0.5, distance_reward_scale=2.0)
    assert type(moved) is agents.WaypointAgentParams and float(moved.env.p_move) == 0.5
    assert float(moved.distance_reward_scale) == 2.0 and moved.geometry is params.geometry
    net = agents.make_network("avwan", env, 32)
    assert isinstance(net, AVWaNPolicy) and net.config.gm_size == 200 and net.config.num_actions == 81
    cnet = agents.make_network("cmhm", agents.wrap_env("cmhm", "replica", env.env, params.env)[0], 32)
    assert isinstance(cnet, CMHMPolicy) and cnet.config.num_actions == 9 and cnet.config.visual_shape == (64, 64)

    draws = jax.random.uniform(jax.random.PRNGKey(0), (9,))
    state = env.reset_from_draws(draws, params)
    obs_reset, state_reset = env.waypoint.reset_from_draws(draws, params)
    obs = env.observe(state, params)
    assert set(obs) == set(obs_reset) >= {"gm", "am", "action_map", "spectrogram", "depth"}
    for k in obs:
        np.testing.assert_array_equal(obs[k], obs_reset[k], err_msg=k)
    assert int(state.agent_node) == int(state_reset.env.agent_node) and int(state.heading) == int(state.env.heading)
    # step_from_draws(f32[9]) is the macro step of macro_draws(those draws): same draws, same step
    step_draws = jax.random.uniform(jax.random.PRNGKey(1), (9,))
    a = jnp.int32(env.waypoint_config.stop_index - 9)  # one cell ahead
    o1, s1, r1, d1, _ = jax.jit(env.step_from_draws)(step_draws, state, a, params)
    o2, s2, r2, d2, _ = env.macro_step_from_draws(env.macro_draws(step_draws), state, a, params)
    assert type(s1) is agents.WaypointAgentState and float(r1) == float(r2) and bool(d1) == bool(d2)
    for x, y in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2)):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(o1["gm"], env.observe(s1, params)["gm"])
    assert env.macro_draws(step_draws).shape == (10, 10)
    assert not np.array_equal(env.macro_draws(step_draws), env.macro_draws(draws))
    assert isinstance(agents._as_waypoint_state(s1), WaypointState)


@pytest.mark.slow
def test_ppo_scores_the_masked_distribution(tiny_avwan):
    """The rollout's stored log-probs are the masked policy's, recomputed from the stored observations
    (what the loss does), and every stored action is selectable in its observation's action map."""
    from fsaavn_jax.ppo import PPOConfig, make_train

    env, params = tiny_avwan
    net = agents.make_network("avwan", env, 32)
    trainer = make_train(PPOConfig(num_envs=2, num_steps=4, num_updates=1), env, params, net)
    runner = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    *_, traj = jax.jit(trainer.rollout)(runner)
    _, logits, value = net.apply({"params": runner.train_state.params}, runner.hidden, (traj.obs, traj.first))
    logp = jax.nn.log_softmax(logits)
    np.testing.assert_allclose(np.take_along_axis(logp, traj.action[..., None], -1)[..., 0], traj.log_prob, atol=1e-5)
    np.testing.assert_allclose(value, traj.value, atol=1e-5)
    mask = np.asarray(env.waypoint.action_mask(traj.obs))
    assert np.take_along_axis(mask, np.asarray(traj.action)[..., None], -1).all()
    assert np.all(np.asarray(jnp.exp(logp))[~mask] == 0.0)


@pytest.mark.slow
def test_tiny_avwan_trains_resumes_and_evaluates(tmp_path, capsys):
    from fsaavn_jax.analysis import plots
    from fsaavn_jax.evaluate import evaluate_run, read_records

    run_dir = tmp_path / "avwan"
    main([*SMALL, "--agent", "avwan", "--num-updates", "2", "--out", str(tmp_path), "--name", "avwan"])
    saved = json.load(open(run_dir / "config.json"))
    assert saved["agent"] == "avwan" and saved["distance_reward_scale"] == 0.25
    assert os.listdir(run_dir / "checkpoints") == ["2"]
    main(["--resume", str(run_dir), "--num-updates", "4"])
    assert sorted(os.listdir(run_dir / "checkpoints")) == ["2", "4"]
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    assert [int(r["update"]) for r in rows] == [1, 2, 3, 4]
    assert all(0 < float(r["entropy"]) <= np.log(81) + 1e-4 for r in rows)  # over at most the 81 waypoints
    report = evaluate_run(str(run_dir), episodes=4, trials=1, batch_size=2, progress=False)
    assert report["model"]["method"] == "AV-WaN" and report["checkpoint_update"] == 4
    assert report["metrics"]["NAT"]["mean"] >= 1  # measured in low-level steps
    # --render replays the waypoints at the low level: one GIF frame per low-level step and the start.
    out_dir = tmp_path / "render-eval"
    evaluate_run(str(run_dir), episodes=2, trials=1, batch_size=2, progress=False, render=1, out_dir=str(out_dir))
    [record] = [r for r in read_records(str(out_dir / "episodes.jsonl")) if r["episode"] == 0]
    frames = plots.read_gif(str(out_dir / "render" / "trial0_ep0000.gif"))
    assert len(frames) == record["num_actions"] + 1 and (out_dir / "render" / "trial0_ep0000.png").exists()


@pytest.mark.slow
def test_tiny_cmhm_trains(tmp_path):
    main([*SMALL, "--agent", "cmhm", "--num-updates", "2", "--out", str(tmp_path), "--name", "cmhm"])
    assert os.listdir(tmp_path / "cmhm" / "checkpoints") == ["2"]
    rows = list(csv.DictReader(open(tmp_path / "cmhm" / "metrics.csv")))
    assert len(rows) == 2 and all(0 < float(r["entropy"]) <= np.log(9) + 1e-4 for r in rows)


# CMHM's run is the slow one (67 s on an idle 2-core machine, against AV-WaN's 45): it runs outside CI
# (experiments/run_slow_tests.sh), as does test_tiny_cmhm_trains; the fast suite builds and applies
# CMHM's network (tests/test_baseline_models.py) but does not train it.
@pytest.mark.parametrize("agent,actions", [("avwan", 81), pytest.param("cmhm", 9, marks=pytest.mark.slow)])
def test_smoke_preset_trains_checkpoints_and_evaluates(agent, actions, tmp_path):
    """``--preset smoke --agent avwan|cmhm`` end to end: config (the baselines' 0.25 reward scale and
    linear decay), a checkpoint, a metrics row per update, and ``evaluate --run``'s eval.json with
    every paper metric finite; the episodes' NAT counts low-level steps, so it is at least the number
    of macro steps the trajectory records and, summed, more (a waypoint takes several steps)."""
    from fsaavn_jax.evaluate import evaluate_run, read_records

    run_dir = run(parse_args([*SMOKE, "--agent", agent, "--out", str(tmp_path), "--name", agent]))
    saved = json.load(open(os.path.join(run_dir, "config.json")))
    assert (saved["agent"], saved["preset"], saved["distance_reward_scale"]) == (agent, "smoke", 0.25)
    assert saved["anneal_lr"] is True and saved["anneal_clip"] is True and saved["max_episode_steps"] == 100
    assert os.listdir(os.path.join(run_dir, "checkpoints")) == ["2"]
    rows = list(csv.DictReader(open(os.path.join(run_dir, "metrics.csv"))))
    assert [int(r["update"]) for r in rows] == [1, 2]
    assert all(0 < float(r["entropy"]) <= np.log(actions) + 1e-4 and np.isfinite(float(r["total_loss"]))
               for r in rows)

    report = evaluate_run(run_dir, episodes=4, trials=1, batch_size=2, progress=False)
    assert report["checkpoint_update"] == 2 and report["model"]["method"] == agents.METHOD_NAMES[agent]
    [out_dir] = [os.path.join(run_dir, "eval", d) for d in os.listdir(os.path.join(run_dir, "eval"))]
    written = json.load(open(os.path.join(out_dir, "eval.json")))
    for m in PAPER_METRICS:
        assert np.isfinite(written["metrics"][m]["mean"]), m
    records = read_records(os.path.join(out_dir, "episodes.jsonl"))
    macro = (np.load(os.path.join(out_dir, "trajectories.npz"))["action"][0] >= 0).sum(-1)  # decisions per episode
    nat = np.array([r["num_actions"] for r in records])
    assert len(records) == 4 and np.all((1 <= macro) & (macro <= nat) & (nat <= 100)), (macro, nat)
    assert nat.sum() > macro.sum()
    assert written["metrics"]["NAT"]["mean"] == pytest.approx(nat.mean())


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["avwan", "cmhm"])
def test_tiny_room_learning_check(agent, tmp_path, experiment):
    """``python experiments/learning_check.py --agent AGENT``: the tiny preset's 160 updates beat the
    agent's own uniform random policy on the same 100 tiny-room episodes by learning_check's margins
    (return gain >= 1.0, DTGT <= 0.5 x random's)."""
    lc = experiment("learning_check")
    res = lc.check(lc.parse(["--agent", agent, "--out", str(tmp_path)]))
    figures = {k: (res["trained"][k]["mean"], res["random"][k]["mean"]) for k in ("SRT", "R_mean", "DTGT", "NAT")}
    assert res["gain"] >= 1.0 and res["dtgt_ratio"] <= 0.5, figures
    assert res["ok"]
