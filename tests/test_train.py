"""The trainer's CLI and host loop: presets, flags, run directory, metrics.csv."""

import csv
import dataclasses
import json
import os
import signal

import numpy as np
import pytest

from fsaavn_jax.cli_errors import UsageError
from fsaavn_jax.metrics import METRIC_NAMES
from fsaavn_jax.runs import resolve
from fsaavn_jax.train import TrainConfig, parse_args, run


def test_every_config_field_is_a_flag_with_help(capsys):
    with pytest.raises(SystemExit):
        parse_args(["--help"])
    text = capsys.readouterr().out
    for name in TrainConfig.__dataclass_fields__:
        assert "--" + name.replace("_", "-") in text, name


def test_the_ppo_flags_are_ppoconfigs_fields():
    """TrainConfig's PPO fields take their default and help from ppo.PPOConfig, their owner (None
    where the preset decides), and ppo_config reads every one of them back."""
    from fsaavn_jax.envs import EnvParams
    from fsaavn_jax.ppo import FLAGS, TRACED, PPOConfig
    from fsaavn_jax.runs import ppo_config

    train_fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    for f in dataclasses.fields(PPOConfig):
        if f.name not in FLAGS:
            assert f.name not in train_fields, f.name  # adam_eps: not a flag
            continue
        t, preset = train_fields[f.name], f.metadata["preset"]
        assert t.metadata == {"help": f.metadata["help"]}, f.name
        assert (t.type, t.default) == ((f"{f.type} | None", None) if preset else (f.type, f.default)), f.name
    # The paper preset on Replica is Table 4, PPOConfig's defaults; flags reach PPOConfig.
    assert ppo_config(resolve(TrainConfig())) == PPOConfig()
    ppo = ppo_config(resolve(parse_args(["--gamma", "0.9", "--num-envs", "6", "--encoder-chunk", "150"])))
    assert (ppo.gamma, ppo.num_envs, ppo.encoder_chunk, ppo.adam_eps) == (0.9, 6, 150, PPOConfig().adam_eps)
    # What a sweep varies: flags whose values are PPOConfig's or the env's (p_move's default too).
    env_fields = {f.name: f.default for f in dataclasses.fields(EnvParams)}
    assert all(n in train_fields and (n in FLAGS or n in env_fields) for n in TRACED)
    assert TrainConfig().p_move == env_fields["p_move"]


def test_choices_are_their_owners_lists():
    from fsaavn_jax.agents import AGENTS
    from fsaavn_jax.audio.sounds import SPLITS
    from fsaavn_jax.envs.avnav import HEARINGS, MODALITIES
    from fsaavn_jax.models.fusion import FUSIONS
    from fsaavn_jax.models.policy import ENCODERS
    from fsaavn_jax.runs import PRESETS
    from fsaavn_jax.scenes.sets import ENVS

    choices = {f.name: f.metadata.get("choices") for f in dataclasses.fields(TrainConfig)}
    assert choices["preset"] == tuple(PRESETS) and choices["agent"] is AGENTS and choices["env"] is ENVS
    assert choices["split"] is SPLITS and choices["fusion"] is FUSIONS and choices["encoder"] is ENCODERS
    assert choices["modality"] is MODALITIES and choices["hearing"] is HEARINGS


def test_presets_and_overrides_resolve():
    paper = resolve(parse_args(["--env", "mp3d"]))
    assert (paper.num_envs, paper.num_steps, paper.num_updates) == (10, 150, 60_000)
    assert (paper.lr, paper.hidden_size, paper.image_size, paper.max_episode_steps) == (2.5e-4, 512, 128, 500)
    assert resolve(parse_args([])).num_envs == 5 and resolve(parse_args([])).num_updates == 40_000
    over = resolve(parse_args(["--num-envs", "7", "--total-steps", "10000", "--fusion", "concat"]))
    assert over.num_envs == 7 and over.num_updates == 10  # ceil(10000 / (7 * 150))
    assert over.fusion == "concat"
    assert parse_args(["--anneal-lr"]).anneal_lr is True
    assert parse_args(["--seeds", "3"]).num_seeds == 3 == parse_args(["--num-seeds", "3"]).num_seeds
    with pytest.raises(SystemExit):
        parse_args(["--fusion", "nope"])


def test_the_encoder_decides_the_fusion_and_the_reward_its_scale():
    # Table 3 compares the encoders under Concat; FSA is the default with the SoundSpaces CNNs.
    assert resolve(parse_args([])).fusion == "fsa"
    for enc in ("vit-v", "vit", "capsule-v", "capsule"):
        assert resolve(parse_args(["--encoder", enc])).fusion == "concat"
    assert resolve(parse_args(["--encoder", "vit-v", "--fusion", "fsa"])).fusion == "fsa"
    # soundspaces: 1.0 per metre (Table 4); cmhm: the same form at 0.25; an explicit scale wins.
    assert resolve(parse_args([])).distance_reward_scale == 1.0
    assert resolve(parse_args(["--reward", "cmhm"])).distance_reward_scale == 0.25
    assert resolve(parse_args(["--reward", "cmhm", "--distance-reward-scale", "0.5"])).distance_reward_scale == 0.5
    from fsaavn_jax.runs import build_env
    env, params, _ = build_env(resolve(parse_args(["--preset", "tiny", "--reward", "cmhm"])))
    assert env.config.reward == "soundspaces" and float(params.distance_reward_scale) == 0.25
    env, _, _ = build_env(resolve(parse_args(["--preset", "tiny", "--reward", "paper"])))
    assert env.config.reward == "paper"


def test_smoke_run_writes_config_and_metrics(tmp_path):
    cfg = parse_args(["--preset", "smoke", "--env", "mp3d", "--modality", "blind", "--num-updates", "4",
                      "--out", str(tmp_path), "--name", "smoke"])
    run_dir = run(cfg)
    assert run_dir == os.path.join(str(tmp_path), "smoke")
    saved = json.load(open(os.path.join(run_dir, "config.json")))
    assert saved["num_updates"] == 4 and saved["modality"] == "blind" and saved["num_envs"] == 4
    rows = list(csv.DictReader(open(os.path.join(run_dir, "metrics.csv"))))
    assert [int(r["update"]) for r in rows] == [2, 4]
    assert int(rows[-1]["env_steps"]) == 4 * 4 * 16
    for r in rows:
        assert np.isfinite(float(r["total_loss"])) and float(r["steps_per_s"]) > 0
        assert set(METRIC_NAMES) <= set(r)
    # TensorBoard: the event file holds the same losses at the same env-step counts.
    events = _read_scalars(os.path.join(run_dir, "tb", "seed0"))
    assert [s for s, _ in events["train/total_loss"]] == [128, 256]
    np.testing.assert_allclose([v for _, v in events["train/total_loss"]], [float(r["total_loss"]) for r in rows],
                               rtol=1e-5)
    assert "metrics/NAT" in events


def _read_scalars(tb_dir):
    """Parse TFRecord event files directly: u64 length, u32 crc, payload, u32 crc."""
    import struct

    from tensorboardX.proto import event_pb2

    out = {}
    for fname in sorted(os.listdir(tb_dir)):
        data = open(os.path.join(tb_dir, fname), "rb").read()
        i = 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            ev = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            i += 12 + n + 4
            for v in ev.summary.value:
                out.setdefault(v.tag, []).append((ev.step, v.simple_value))
    return out


def _blind_smoke(tmp_path, name, *extra):
    return parse_args(["--preset", "smoke", "--env", "mp3d", "--modality", "blind", "--updates-per-chunk", "2",
                       "--checkpoint-every", "2", "--out", str(tmp_path), "--name", name, *extra])


def _params(run_dir, update):
    from fsaavn_jax.checkpoint import Checkpointer

    ck = Checkpointer(run_dir)
    try:
        restored = ck.restore(update=update)
    finally:
        ck.close()
    return restored["train_state"]["params"]


def test_resume_continues_exactly(tmp_path):
    import jax

    straight = run(_blind_smoke(tmp_path, "straight", "--num-updates", "4"))
    first = run(_blind_smoke(tmp_path, "split", "--num-updates", "2"))
    # As if the first attempt had trained for 1000 s: the resumed rows' wall-clock goes on from it.
    log = os.path.join(first, "metrics.csv")
    rows = list(csv.DictReader(open(log)))
    rows[-1]["wall_s"] = "1000.0"
    with open(log, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    resumed = run(parse_args(["--resume", first, "--num-updates", "4"]))
    assert resumed == first
    a, b = _params(straight, 4), _params(resumed, 4)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)  # bitwise on CPU
    rows_a = list(csv.DictReader(open(os.path.join(straight, "metrics.csv"))))
    rows_b = list(csv.DictReader(open(os.path.join(resumed, "metrics.csv"))))
    assert [r["update"] for r in rows_b] == ["2", "4"]
    assert 1000.0 < float(rows_b[1]["wall_s"]) < 1000.0 + float(rows_a[1]["wall_s"]) + 600
    for ra, rb in zip(rows_a, rows_b):
        assert ra["total_loss"] == rb["total_loss"] and ra["SRT"] == rb["SRT"]
    with pytest.raises(FileExistsError, match="--resume"):
        run(_blind_smoke(tmp_path, "split", "--num-updates", "2"))
    with pytest.raises(UsageError, match="--resume .*nothing: no such directory"):
        run(parse_args(["--resume", str(tmp_path / "nothing")]))


def test_interrupt_and_nan_leave_a_checkpoint(tmp_path, monkeypatch):
    import fsaavn_jax.train as train_mod

    real = train_mod.chunk_summary
    calls = {"n": 0}

    def interrupt_second(metrics):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(metrics)

    monkeypatch.setattr(train_mod, "chunk_summary", interrupt_second)
    with pytest.raises(SystemExit) as exit_info:
        run(_blind_smoke(tmp_path, "ctrl-c", "--num-updates", "6", "--checkpoint-every", "6"))
    assert exit_info.value.code == 130
    # The first chunk (2 updates) finished; Ctrl-C during the second saved update 2.
    assert os.listdir(tmp_path / "ctrl-c" / "checkpoints") == ["2"]

    def nan_second(metrics):
        calls["n"] += 1
        losses, paper = real(metrics)
        if calls["n"] == 4:
            losses["total_loss"] = float("nan")
        return losses, paper

    monkeypatch.setattr(train_mod, "chunk_summary", nan_second)
    with pytest.raises(FloatingPointError, match="last good state is the checkpoint of update 2"):
        run(_blind_smoke(tmp_path, "nan", "--num-updates", "6", "--checkpoint-every", "6"))
    assert os.listdir(tmp_path / "nan" / "checkpoints") == ["2"]

    # A SIGTERM that lands while a chunk runs (here: sent as the second chunk starts; Python takes it
    # when XLA returns) waits for that chunk: its updates are recorded and saved, not thrown away.
    real_loop = train_mod._loop

    def sigterm_in_second_chunk(t, config, chunk, signals):
        calls = {"n": 0}

        def chunk_under_sigterm(runner, k):
            calls["n"] += 1
            if calls["n"] == 2:
                os.kill(os.getpid(), signal.SIGTERM)
            return chunk(runner, k)

        return real_loop(t, config, chunk_under_sigterm, signals)

    monkeypatch.setattr(train_mod, "chunk_summary", real)
    monkeypatch.setattr(train_mod, "_loop", sigterm_in_second_chunk)
    with pytest.raises(SystemExit) as exit_info:
        run(_blind_smoke(tmp_path, "term", "--num-updates", "6", "--checkpoint-every", "6"))
    assert exit_info.value.code == 143
    assert os.listdir(tmp_path / "term" / "checkpoints") == ["4"]
    rows = list(csv.DictReader(open(tmp_path / "term" / "metrics.csv")))
    assert [r["update"] for r in rows] == ["2", "4"]


def test_seeds_train_together_in_one_program(tmp_path):
    run_dir = run(_blind_smoke(tmp_path, "seeds", "--num-updates", "2", "--num-seeds", "2", "--seed", "5"))
    rows = list(csv.DictReader(open(os.path.join(run_dir, "metrics.csv"))))
    assert [(r["seed"], r["update"]) for r in rows] == [("5", "2"), ("6", "2")]
    assert rows[0]["total_loss"] != rows[1]["total_loss"]  # the seeds really differ
    assert sorted(os.listdir(os.path.join(run_dir, "tb"))) == ["seed5", "seed6"]
    params = _params(run_dir, 2)
    import jax

    leaf = jax.tree_util.tree_leaves(params)[0]
    assert leaf.shape[0] == 2 and not np.array_equal(leaf[0], leaf[1])


def test_build_env_serves_rendered_audio_of_the_sound_split():
    from fsaavn_jax.audio.sounds import split_sounds
    from fsaavn_jax.runs import build_env

    cfg = resolve(parse_args(["--preset", "smoke", "--env", "mp3d", "--split", "unheard", "--image-size", "16"]))
    _, train_params, where = build_env(cfg)
    _, test_params, _ = build_env(cfg, "test")
    assert train_params.audio.sound_names == tuple(split_sounds("unheard", "train"))
    assert test_params.audio.sound_names == tuple(split_sounds("unheard", "test"))
    assert not set(train_params.audio.sound_names) & set(test_params.audio.sound_names)
    assert "rendered binaural audio" in where


def test_smoke_run_on_soundspaces_layout(tmp_path, capsys):
    """--scenes soundspaces --data-dir: train on an exported piece of a procedural scene."""
    from fsaavn_jax.scenes import sets
    from fsaavn_jax.data import soundspaces as ss

    # 64 px: the SoundSpaces visual CNN needs at least 64 x 64 views.
    ps = ss.subscene(sets.load_procedural("mp3d", "train", image_size=64, indices=[0])[0], 8)
    ss.export_soundspaces(ps, tmp_path / "data", "mp3d", sounds=("telephone",))
    # The same scene as the test split too, with its own 6 episodes, for the evaluation below.
    ss.export_soundspaces(ps, tmp_path / "data", "mp3d", sounds=("telephone",), split="test",
                          episodes_per_scene=6, seed=1)
    cfg = parse_args(["--preset", "smoke", "--env", "mp3d", "--modality", "depth", "--num-updates", "2",
                      "--scenes", "soundspaces", "--data-dir", str(tmp_path / "data"), "--image-size", "64",
                      "--out", str(tmp_path), "--name", "ss"])
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FSAAVN_CACHE", str(tmp_path / "cache"))
        run_dir = run(cfg)
    out = capsys.readouterr().out
    assert "1 SoundSpaces mp3d train scenes" in out and "RIR pairs missing (masked): 0" in out
    assert "10 dataset episodes" in out  # training resets play the split's episodes
    rows = list(csv.DictReader(open(os.path.join(run_dir, "metrics.csv"))))
    assert [int(r["update"]) for r in rows] == [2] and np.isfinite(float(rows[0]["total_loss"]))
    # Evaluation plays the test split's 6 episodes in the file's order (not --episodes 50 draws),
    # and the same set gives the same metrics twice.
    import gzip

    from fsaavn_jax.evaluate import evaluate_run

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("FSAAVN_CACHE", str(tmp_path / "cache"))
        reports = [evaluate_run(run_dir, "test", episodes=50, trials=1, out_dir=str(tmp_path / f"eval{i}"),
                                progress=False) for i in range(2)]
    assert reports[0]["metrics"] == reports[1]["metrics"] and reports[0]["episode_set"]["episodes"] == 6
    files = sorted((tmp_path / "data" / "datasets" / "audionav" / "mp3d" / "v1").glob("*test*/content/*.json.gz"))
    with gzip.open(files[0], "rt") as fh:
        eps = json.load(fh)["episodes"]
    recs = [json.loads(line) for line in open(tmp_path / "eval0" / "episodes.jsonl")]
    pos = {tuple(np.round(ss.habitat_from_plane(p[None].astype(np.float64))[0], 4)): i
           for i, p in enumerate(np.asarray(ps.scene.positions))}
    for ep, rec in zip(eps, recs, strict=True):
        assert rec["start_node"] == pos[tuple(np.round(ep["start_position"], 4))]
        assert rec["target_start_node"] == pos[tuple(np.round(ep["goals"][0]["position"], 4))]
        assert rec["start_heading"] == ss.heading_of_rotation(ss.rotation_of_quaternion(ep["start_rotation"]))
    with pytest.raises(FileNotFoundError, match="--data-dir"):
        from fsaavn_jax.runs import build_env

        build_env(resolve(parse_args(["--preset", "smoke", "--scenes", "soundspaces"])))
