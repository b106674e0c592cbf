"""Issue 15: what every kind of stop, corrupt file and bad value leaves behind.

* every CLI value is refused before anything is built, in one line naming the flag, exit 2, and
  no run directory is left behind; ``--debug`` lets the exception through;
* config.json / metrics.csv / checkpoint corruption: errors name the file; metrics.csv is
  repaired (torn row dropped, later rows trimmed) and rewritten atomically; resume falls back to
  the newest checkpoint that restores, naming the one skipped and why;
* signals, through a subprocess on the tiny preset: SIGTERM saves, prints one line, exits 143 and
  resumes bitwise; a run stopped before its first checkpoint starts again;
* the memory estimate refuses ``--num-envs 100000`` before allocating.
"""

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fsaavn_jax import train as train_mod
from fsaavn_jax.checkpoint import Checkpointer, CheckpointError
from fsaavn_jax.cli_errors import UsageError
from fsaavn_jax.run_files import MetricsLog, RunFileError, read_metrics
from fsaavn_jax.runs import resolve
from fsaavn_jax.train import CSV_FIELDS, main, parse_args, run

TINY = ["--preset", "tiny", "--updates-per-chunk", "2", "--checkpoint-every", "2"]
# The runs below: the tiny preset with fewer, shorter environments (the same compiled program for
# every test, in this process and in the subprocesses, which share the compilation cache).
SMALL = [*TINY, "--num-envs", "4", "--num-steps", "8"]


def _cli(capsys, argv):
    """(exit status, stderr) of ``python -m fsaavn_jax.train argv``, run in this process."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    return info.value.code, capsys.readouterr().err


# ------------------------------------------------------------------------------------ CLI values
BAD_VALUES = [
    (["--num-envs", "-1"], "--num-envs must be a positive integer, got -1"),
    (["--num-envs", "0"], "--num-envs must be a positive integer, got 0"),
    (["--num-updates", "-5"], "--num-updates must be a positive integer, got -5"),
    (["--num-updates", "0"], "--num-updates must be a positive integer, got 0"),
    (["--image-size", "0"], "--image-size must be a positive integer, got 0"),
    (["--image-size", "-64"], "--image-size must be a positive integer, got -64"),
    (["--image-size", "20"], "--image-size must be at least 36 for the cnn visual encoder, got 20"),
    (["--num-steps", "0"], "--num-steps must be a positive integer, got 0"),
    (["--checkpoint-every", "0"], "--checkpoint-every must be a positive integer, got 0"),
    (["--num-seeds", "0"], "--num-seeds must be a positive integer, got 0"),
    (["--hidden-size", "0"], "--hidden-size must be a positive integer, got 0"),
    (["--lr", "-1"], "--lr must be positive, got -1.0"),
    (["--lr", "0"], "--lr must be positive, got 0.0"),
    (["--lr", "nan"], "--lr must be a finite number, got nan"),
    (["--max-episode-steps", "0"], "--max-episode-steps must be a positive integer, got 0"),
    (["--updates-per-chunk", "0"], "--updates-per-chunk must be a positive integer, got 0"),
    (["--keep-checkpoints", "0"], "--keep-checkpoints must be a positive integer, got 0"),
    (["--update-epochs", "0"], "--update-epochs must be a positive integer, got 0"),
    (["--total-steps", "-3"], "--total-steps must be a positive integer, got -3"),
    (["--num-scenes", "0"], "--num-scenes must be a positive integer, got 0"),
    (["--encoder-chunk", "-1"], "--encoder-chunk must be 0 or more, got -1"),
    (["--encoder-chunk", "7"], "--encoder-chunk must divide a minibatch's 512 samples"),
    (["--seed", "-1"], "--seed must be 0 or more, got -1"),
    (["--gamma", "1.5"], "--gamma must lie in [0, 1], got 1.5"),
    (["--gae-lambda", "-0.1"], "--gae-lambda must lie in [0, 1], got -0.1"),
    (["--p-move", "2"], "--p-move must lie in [0, 1], got 2.0"),
    (["--clip-eps", "0"], "--clip-eps must be positive, got 0.0"),
    (["--max-grad-norm", "-1"], "--max-grad-norm must be positive, got -1.0"),
    (["--ent-coef", "-0.1"], "--ent-coef must be 0 or more, got -0.1"),
    (["--vf-coef", "inf"], "--vf-coef must be a finite number, got inf"),
    (["--distance-reward-scale", "nan"], "--distance-reward-scale must be a finite number, got nan"),
    (["--num-minibatches", "3"], "--num-minibatches must divide --num-envs (16)"),
    (["--num-minibatches", "0"], "--num-minibatches must be a positive integer, got 0"),
    (["--scenes", "procedural"], "--preset tiny trains in its own text room; --scenes procedural does not apply"),
    (["--name", "a/b"], "--name must be one directory name (no '/'), got 'a/b'"),
    (["--num-envs", "x"], "argument --num-envs: invalid int value: 'x'"),
    (["--fusion", "nope"], "argument --fusion: invalid choice: 'nope'"),
    (["--reward", "nope"], "argument --reward: invalid choice: 'nope'"),
    (["--vit-weights", "w.npz"], "--vit-weights needs a ViT encoder (--encoder vit-v, or vit), got --encoder cnn"),
    (["--vit-weights", "w.npz", "--encoder", "vit-v", "--modality", "blind"],
     "--vit-weights needs a ViT encoder (--encoder vit-v, or vit), got --encoder vit-v with --modality blind"),
    (["--vit-weights", "absent.npz", "--encoder", "vit"], "--vit-weights absent.npz: no such file (nothing is "
                                                          "downloaded"),
    (["--capsule-size", "64"], "--capsule-size is for the capsule encoders (--encoder capsule-v, or capsule with "
                               "audio), got --encoder cnn with --modality depth"),
    (["--capsule-size", "64", "--encoder", "capsule-v", "--modality", "blind"],
     "--capsule-size is for the capsule encoders"),
    (["--capsule-size", "39", "--encoder", "capsule-v"], "--capsule-size must be at least 40 (the stem's output must "
                                                          "hold one 9x9 primary-capsule window), got 39"),
    (["--capsule-size", "0", "--encoder", "capsule-v"], "--capsule-size must be a positive integer, got 0"),
    (["--vit-size", "64"], "--vit-size is for the ViT encoders (--encoder vit-v, or vit with audio), got --encoder "
                           "cnn with --modality depth"),
    (["--vit-size", "72", "--encoder", "vit-v"], "--vit-size must be a multiple of the ViT's 16-px patch, got 72"),
    (["--vit-size", "64", "--encoder", "vit", "--vit-weights", "w.npz"],
     "--vit-size must be 224 with --vit-weights (the pretrained position embeddings hold 14x14 patches), got 64"),
    (["--vit-size", "0", "--encoder", "vit-v"], "--vit-size must be a positive integer, got 0"),
    (["--precision", "fp16"], "argument --precision: invalid choice: 'fp16'"),
    (["--precision", "bf16", "--encoder", "vit-v"], "--precision bf16 covers the CNN encoders only"),
    (["--sweep", "lr=-1,1e-3"], "--sweep lr=-1.0: lr must be positive, got -1.0"),
    (["--sweep", "hidden_size=1,2"], "--sweep 'hidden_size=1,2': hidden_size cannot vary inside one program"),
]


@pytest.mark.parametrize("flags,message", BAD_VALUES, ids=[" ".join(f) for f, _ in BAD_VALUES])
def test_every_bad_value_is_one_line_naming_the_flag(flags, message, tmp_path, capsys):
    status, err = _cli(capsys, [*TINY, "--out", str(tmp_path / "out"), "--name", "r", *flags])
    assert status == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fsaavn_jax: error: ") and message in lines[0], err
    assert "Traceback" not in err
    assert not (tmp_path / "out" / "r").exists()  # nothing left behind


def test_debug_lets_the_exception_through(tmp_path):
    with pytest.raises(UsageError, match="--num-envs must be a positive integer"):
        main([*TINY, "--out", str(tmp_path), "--num-envs", "0", "--debug"])


def test_path_errors_name_the_flag(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    status, err = _cli(capsys, [*TINY, "--out", str(tmp_path / "file")])
    assert status == 2 and "fsaavn_jax: error: --out" in err and "is not a directory" in err
    status, err = _cli(capsys, ["--resume", str(tmp_path / "nothing")])
    assert status == 2 and f"--resume {tmp_path / 'nothing'}: no such directory" in err
    status, err = _cli(capsys, ["--resume", str(tmp_path)])
    assert status == 2 and "not a run directory (it has no config.json)" in err
    status, err = _cli(capsys, ["--preset", "smoke", "--data-dir", str(tmp_path), "--out", str(tmp_path)])
    assert status == 2 and "holds no metadata/ folder" in err
    status, err = _cli(capsys, ["--preset", "smoke", "--data-dir", str(tmp_path / "nope"), "--out", str(tmp_path)])
    assert status == 2 and "--data-dir" in err and "is not a directory" in err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_read_only_out_is_one_line(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        status, err = _cli(capsys, [*TINY, "--out", str(ro)])
    finally:
        ro.chmod(0o755)
    assert status == 2 and f"--out {ro}: cannot write the run directory" in err


def test_read_only_out_mount_is_one_line(capsys):
    # /proc refuses new directories even to root: the error the command sees on a read-only mount.
    status, err = _cli(capsys, [*TINY, "--out", "/proc/fsaavn-test", "--name", "r"])
    assert status == 2 and "fsaavn_jax: error: --out /proc/fsaavn-test: cannot write the run directory" in err


def _soundspaces_layout(tmp_path, keep_rirs=True):
    from fsaavn_jax.scenes import sets
    from fsaavn_jax.data import soundspaces as ss

    ps = ss.subscene(sets.load_procedural("mp3d", "train", image_size=64, indices=[0])[0], 8)
    ss.export_soundspaces(ps, tmp_path / "data", "mp3d", sounds=("telephone",))
    if not keep_rirs:
        for d, _, files in os.walk(tmp_path / "data" / "binaural_rirs"):
            for f in files:
                os.unlink(os.path.join(d, f))
    return tmp_path / "data"


def test_soundspaces_errors_are_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("FSAAVN_CACHE", str(tmp_path / "cache"))
    (tmp_path / "bad" / "metadata").mkdir(parents=True)
    flags = ["--preset", "smoke", "--env", "mp3d", "--scenes", "soundspaces", "--image-size", "64",
             "--out", str(tmp_path / "runs")]
    status, err = _cli(capsys, [*flags, "--data-dir", str(tmp_path / "bad")])
    assert status == 2 and err.startswith(f"fsaavn_jax: error: {tmp_path / 'bad'}") and len(err.splitlines()) == 1
    data = _soundspaces_layout(tmp_path, keep_rirs=False)
    status, err = _cli(capsys, [*flags, "--data-dir", str(data)])
    assert status == 2 and f"fsaavn_jax: error: {data}: all " in err and "RIR pairs of the mp3d train scenes are missing" in err
    assert os.listdir(tmp_path / "runs") == []  # the refused runs left nothing


def test_memory_estimate_refuses_before_allocating(tmp_path, capsys):
    t0 = time.perf_counter()
    status, err = _cli(capsys, [*TINY, "--out", str(tmp_path), "--name", "big", "--num-envs", "100000"])
    assert status == 2 and "the training program needs about" in err and "--num-envs" in err
    assert "--no-memory-check" in err and time.perf_counter() - t0 < 60
    assert not (tmp_path / "big").exists()


def test_compiled_footprint_is_xlas_buffer_assignment():
    from fsaavn_jax.memory import BASE_BYTES, compiled_footprint

    x = jax.ShapeDtypeStruct((1000, 1000), jnp.float32)
    fp = compiled_footprint(jax.jit(lambda a: jnp.sort(a, axis=0).sum()).lower(x).compile())
    # 4 MB in, one float out; the sorted copy is a temporary the program cannot do without.
    assert (fp.arguments, fp.outputs, fp.aliased) == (4_000_000, 4, 0) and fp.temporaries >= 4_000_000
    assert fp.total == fp.arguments + fp.outputs + fp.temporaries + BASE_BYTES
    donated = compiled_footprint(jax.jit(lambda a: a * 2, donate_argnums=0).lower(x).compile())
    assert donated.aliased == 4_000_000 and donated.total == 4_000_000 + donated.temporaries + BASE_BYTES


# ------------------------------------------------------------------------------ config.json
def _fake_run(tmp_path, **changes):
    """A run directory with the tiny preset's config.json, edited."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cfg = json.loads(json.dumps(dataclasses.asdict(resolve(parse_args(
        [*TINY, "--out", str(tmp_path), "--name", "run"])))))
    cfg.update(changes)
    (run_dir / "config.json").write_text(json.dumps(cfg))
    return run_dir


@pytest.mark.parametrize("content,message", [
    (b'{"num_envs": ', "is not valid JSON"),
    (b"\xff\xfe{}", "is not UTF-8 text"),
    (b"[1, 2]", "expected a JSON object of config fields"),
])
def test_garbled_config_json_names_the_file(tmp_path, capsys, content, message):
    run_dir = _fake_run(tmp_path)
    (run_dir / "config.json").write_bytes(content)
    status, err = _cli(capsys, ["--resume", str(run_dir)])
    assert status == 2 and f"{run_dir}/config.json" in err and message in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("field,value,message", [
    ("num_envs", "sixteen", "num_envs must be an integer, got 'sixteen'"),
    ("num_envs", -2, "num_envs must be a positive integer, got -2"),
    ("lr", "fast", "lr must be a number, got 'fast'"),
    ("fusion", "bogus", "fusion must be one of"),
    ("anneal_lr", 1, "anneal_lr must be true or false, got 1"),
    ("bogus_field", 3, "has fields this version does not know: ['bogus_field']"),
])
def test_bad_config_json_values_name_file_and_field(tmp_path, capsys, field, value, message):
    run_dir = _fake_run(tmp_path, **{field: value})
    status, err = _cli(capsys, ["--resume", str(run_dir)])
    assert status == 2 and f"{run_dir}/config.json" in err and message in err, err


@pytest.mark.parametrize("content,message", [
    (b'{"version": ', "sweep.json: the sweep file is not valid JSON"),
    (b'{"version": 999, "grid": {}, "variants": []}', "is not a sweep file of version"),
    (b'{"version": %d, "grid": [], "variants": [{"dir": "run", "values": {}}]}', "'grid' must be an object"),
    (b'{"version": %d, "grid": {"lr": [1]}, "variants": []}', "'variants' must be a non-empty list"),
    (b'{"version": %d, "grid": {"lr": [1]}, "variants": [{"dir": "../run", "values": {}}]}',
     "each dir one directory name inside the sweep"),
])
def test_garbled_sweep_json_names_the_file(tmp_path, capsys, content, message):
    from fsaavn_jax.sweep import SWEEP_VERSION
    _fake_run(tmp_path)  # tmp_path/run: a variant's run directory, so only sweep.json is wrong
    if b"%d" in content:
        content = content % SWEEP_VERSION
    (tmp_path / "sweep.json").write_bytes(content)
    status, err = _cli(capsys, ["--resume", str(tmp_path)])
    assert status == 2 and f"{tmp_path}/sweep.json" in err and message in err and len(err.splitlines()) == 1, err
    assert "Traceback" not in err


# ------------------------------------------------------------------------------- metrics.csv
def _row(update, seed=0):
    return {f: 0.5 for f in CSV_FIELDS} | {"seed": seed, "update": update, "env_steps": update * 10}


def _write_rows(path, updates, tail=""):
    log = MetricsLog(str(path), CSV_FIELDS, keep_through=0)
    log.append([_row(u) for u in updates])
    log.close()
    if tail:
        with open(path, "a") as fh:
            fh.write(tail)


def test_metrics_torn_row_is_dropped_and_later_rows_trimmed(tmp_path):
    path = tmp_path / "metrics.csv"
    _write_rows(path, [2, 4, 6], tail="0,8,80,0.5,0.")  # a kill in the middle of an append
    notes = []
    log = MetricsLog(str(path), CSV_FIELDS, keep_through=4, log=notes.append)
    log.close()
    rows, _ = read_metrics(str(path), CSV_FIELDS)
    assert [r["update"] for r in rows] == ["2", "4"]
    assert any("torn last row" in n for n in notes) and any("trimmed 1 row(s) after update 4" in n for n in notes)
    assert path.read_text().endswith("\n") and "\n\n" not in path.read_text()


def test_metrics_are_never_shrunk_below_the_checkpoint(tmp_path):
    path = tmp_path / "metrics.csv"
    _write_rows(path, [2, 4])
    notes = []
    MetricsLog(str(path), CSV_FIELDS, keep_through=6, log=notes.append).close()
    assert [r["update"] for r in read_metrics(str(path), CSV_FIELDS)[0]] == ["2", "4"]
    assert any("rows of updates 5..6 are missing" in n for n in notes)


def test_metrics_rewrite_is_atomic(tmp_path, monkeypatch):
    """A kill during the rewrite on resume (simulated: the rename never happens) leaves the old
    file whole, not the 0 bytes that cost a resumed run its history."""
    path = tmp_path / "metrics.csv"
    _write_rows(path, [2, 4, 6])
    before = path.read_bytes()

    def killed(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        MetricsLog(str(path), CSV_FIELDS, keep_through=2)
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["metrics.csv"]  # no temporary file left


@pytest.mark.parametrize("content,message", [
    (lambda ok: ok.replace("seed,update", "sed,update"), "line 1 is not the metrics header"),
    (lambda ok: ok.replace("\n0,2,", "\n0,two,", 1), "line 2: update 'two' / seed '0' are not integers"),
    (lambda ok: ok.replace("\n0,2,", "\n0,2,9,", 1), f"line 2: {len(CSV_FIELDS) + 1} columns instead of {len(CSV_FIELDS)}"),
])
def test_garbled_metrics_name_file_and_line(tmp_path, content, message):
    path = tmp_path / "metrics.csv"
    _write_rows(path, [2, 4])
    path.write_text(content(path.read_text()))
    with pytest.raises(RunFileError) as info:
        MetricsLog(str(path), CSV_FIELDS, keep_through=4)
    assert str(path) in str(info.value) and message.split(": ", 1)[-1] in str(info.value)


# ------------------------------------------------------------------------------- checkpoints
@jax.tree_util.register_dataclass
@dataclasses.dataclass
class _State:
    w: jax.Array
    update: jax.Array


def _saved(tmp_path, updates=(2, 4)):
    ck = Checkpointer(str(tmp_path), keep=3)
    for u in updates:
        w = np.random.default_rng(u).standard_normal((3, 64, 64)).astype(np.float32)  # incompressible
        w[0, 0, 0] = u
        ck.save(u, _State(w=w, update=np.int32(u)))
    return ck


def _biggest_file(folder):
    files = [os.path.join(d, f) for d, _, fs in os.walk(folder) for f in fs]
    return max(files, key=os.path.getsize)


def _corrupt(ck, update, how):
    step = os.path.join(ck.directory, str(update), "default")
    if how == "truncated data":
        f = _biggest_file(os.path.join(step, "ocdbt.process_0", "d"))
        os.truncate(f, os.path.getsize(f) // 2)
    elif how == "garbled _METADATA":
        open(os.path.join(step, "_METADATA"), "wb").write(b"\xff\xfe garbage")
    elif how == "garbled manifest":
        open(os.path.join(step, "manifest.ocdbt"), "wb").write(b"garbage")


@pytest.mark.parametrize("how", ["truncated data", "garbled _METADATA", "garbled manifest"])
def test_corrupt_newest_checkpoint_falls_back_naming_it(tmp_path, how):
    ck = _saved(tmp_path)
    _corrupt(ck, 4, how)
    like = _State(w=jax.ShapeDtypeStruct((3, 64, 64), np.float32), update=jax.ShapeDtypeStruct((), np.int32))
    with pytest.raises(CheckpointError) as info:
        ck.restore(like, 4)
    assert os.path.join(ck.directory, "4") in str(info.value) and "\n" not in str(info.value)
    said = []
    update, states = train_mod._restore([ck], [None], [like], log=said.append)
    assert update == 2 and float(states[0].w[0, 0, 0]) == 2.0
    assert len(said) == 1 and said[0].startswith(f"skipped checkpoint {ck.directory}/4 does not restore (")
    assert ck.updates() == [2] and os.path.isdir(tmp_path / "bad_checkpoints" / "4")
    ck.close()


def test_inconsistent_checkpoint_is_skipped(tmp_path):
    ck = Checkpointer(str(tmp_path))
    ck.save(2, _State(w=np.zeros(2, np.float32), update=np.int32(2)))
    ck.save(4, _State(w=np.zeros(2, np.float32), update=np.int32(3)))  # wrongly labelled
    like = _State(w=jax.ShapeDtypeStruct((2,), np.float32), update=jax.ShapeDtypeStruct((), np.int32))
    said = []
    assert train_mod._restore([ck], [None], [like], log=said.append)[0] == 2
    assert "its update counter is 3" in said[0]
    ck.close()


def test_a_restored_state_lowers_to_the_fresh_states_program(tmp_path):
    """Restored arrays are uncommitted like jit's outputs, so a resumed run compiles nothing new."""
    fresh = jax.jit(lambda: _State(w=jnp.arange(6.0).reshape(2, 3), update=jnp.int32(4)))()
    ck = Checkpointer(str(tmp_path))
    ck.save(4, fresh)
    restored = ck.restore(jax.eval_shape(lambda: fresh), 4)
    ck.close()
    assert not any(a.committed for a in jax.tree_util.tree_leaves(restored))
    np.testing.assert_array_equal(restored.w, fresh.w)
    step = jax.jit(lambda s: _State(w=s.w * 2, update=s.update + 1))
    assert step.lower(restored).as_text() == step.lower(fresh).as_text()


def test_no_checkpoint_restores_is_an_error_naming_each(tmp_path):
    ck = _saved(tmp_path)
    _corrupt(ck, 2, "garbled _METADATA")
    _corrupt(ck, 4, "garbled manifest")
    like = _State(w=jax.ShapeDtypeStruct((3, 64, 64), np.float32), update=jax.ShapeDtypeStruct((), np.int32))
    with pytest.raises(CheckpointError, match="no checkpoint restores") as info:
        train_mod._restore([ck], [None], [like], log=lambda s: None)
    assert f"{ck.directory}/4" in str(info.value) and f"{ck.directory}/2" in str(info.value)
    # ... and they are out of the way: resuming again starts the run from update 0.
    assert train_mod._restore([ck], [None], [like], log=lambda s: None) == (0, None)
    ck.close()


def test_keep_zero_checkpoints_is_refused(tmp_path):
    with pytest.raises(ValueError, match="keep must be at least 1"):
        Checkpointer(str(tmp_path), keep=0)


def test_reading_checkpoints_creates_nothing(tmp_path):
    ck = Checkpointer(str(tmp_path), create=False)
    assert ck.updates() == [] and ck.latest() is None
    ck.close()
    assert not (tmp_path / "checkpoints").exists()


# ------------------------------------------------------------------------------- evaluate CLI
def _eval_cli(capsys, argv):
    from fsaavn_jax.evaluate import main as eval_main

    with pytest.raises(SystemExit) as info:
        eval_main(argv)
    return info.value.code, capsys.readouterr().err


@pytest.mark.parametrize("flags,message", [
    (["--episodes", "0"], "argument --episodes: must be a positive integer, got 0"),
    (["--trials", "-1"], "argument --trials: must be a positive integer, got -1"),
    (["--batch-size", "0"], "argument --batch-size: must be a positive integer, got 0"),
    (["--render", "-2"], "argument --render: must be 0 or more, got -2"),
])
def test_evaluate_bad_values_are_one_line(tmp_path, capsys, flags, message):
    status, err = _eval_cli(capsys, ["--run", str(tmp_path), *flags])
    assert status == 2 and err.strip() == f"fsaavn_jax: error: {message} (--help lists the flags)"


def test_evaluate_without_checkpoint_is_one_line_and_creates_nothing(tmp_path, capsys):
    run_dir = _fake_run(tmp_path)
    status, err = _eval_cli(capsys, ["--run", str(run_dir), "--episodes", "2", "--trials", "1"])
    assert status == 2 and f"fsaavn_jax: error: {run_dir} has no checkpoint yet" in err
    assert sorted(os.listdir(run_dir)) == ["config.json"]
    status, err = _eval_cli(capsys, ["--run", str(tmp_path / "none")])
    assert status == 2 and "argument --run:" in err and "is not a directory" in err


# ------------------------------------------------------------------------------- signals
def _env():
    """The subprocesses share this session's compilation cache (conftest), so only the first
    compiles the tiny program."""
    env = dict(os.environ)
    env.update(JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir or "",
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
               PYTHONUNBUFFERED="1")
    return env


def _start(argv, out_path):
    out = open(out_path, "w")
    return subprocess.Popen([sys.executable, "-m", "fsaavn_jax.train", *argv], stdout=out, stderr=subprocess.STDOUT,
                            env=_env()), out


def _wait_for(pred, proc, timeout=240.0, poll=0.05):
    t0 = time.time()
    while not pred():
        if proc.poll() is not None or time.time() - t0 > timeout:
            return False
        time.sleep(poll)
    return True


def _params(run_dir, update):
    ck = Checkpointer(str(run_dir), create=False)
    try:
        return jax.tree_util.tree_leaves(ck.restore(update=update)["train_state"]["params"])
    finally:
        ck.close()


def _data_rows(run_dir):
    path = os.path.join(run_dir, "metrics.csv")
    return list(csv.DictReader(open(path))) if os.path.exists(path) else []


def test_sigterm_saves_one_line_143_and_resumes_bitwise(tmp_path, capfd):
    """SIGTERM (what schedulers and ``timeout`` send) saves the last completed update, says so in
    one line, exits 143; the resumed run equals an uninterrupted one bitwise (on CPU)."""
    flags = [*SMALL, "--out", str(tmp_path)]
    straight = run(parse_args([*flags, "--name", "straight", "--num-updates", "6"]))
    proc, out = _start([*flags, "--name", "term", "--num-updates", "400"], tmp_path / "term.log")
    run_dir = tmp_path / "term"
    assert _wait_for(lambda: len(_data_rows(run_dir)) >= 1, proc, poll=0.005), (tmp_path / "term.log").read_text()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(120) == 143
    out.close()
    log = (tmp_path / "term.log").read_text().replace("\r", "\n")
    said = [ln for ln in log.splitlines() if ln.startswith("interrupted")]
    assert len(said) == 1 and said[0].startswith("interrupted (SIGTERM): saved the checkpoint of update ")
    saved = int(said[0].split("update ")[1].split(";")[0])
    assert saved in Checkpointer(str(run_dir), create=False).updates() and saved < 6 and "Traceback" not in log
    assert [int(r["update"]) for r in _data_rows(run_dir)][-1] >= saved
    with pytest.raises(UsageError, match=f"--num-updates 1 is below the {saved} updates"):
        run(parse_args(["--resume", str(run_dir), "--num-updates", "1"]))
    run(parse_args(["--resume", str(run_dir), "--num-updates", "6"]))
    for a, b in zip(_params(straight, 6), _params(run_dir, 6)):
        np.testing.assert_array_equal(a, b)
    rows_a, rows_b = _data_rows(straight), _data_rows(run_dir)
    assert [r["update"] for r in rows_b] == ["2", "4", "6"]
    assert [r["total_loss"] for r in rows_a] == [r["total_loss"] for r in rows_b]

    # The newest checkpoint corrupted on disk: resume skips it in one line and recomputes it.
    ck = Checkpointer(str(run_dir), create=False)
    assert ck.updates()[-2:] == [4, 6]
    ck.close()
    open(os.path.join(run_dir, "checkpoints", "6", "default", "manifest.ocdbt"), "wb").write(b"garbage")
    capfd.readouterr()
    run(parse_args(["--resume", str(run_dir), "--num-updates", "6"]))
    out, err = capfd.readouterr()
    skipped = [ln for ln in (out + err).splitlines() if ln.startswith("skipped")]
    assert len(skipped) == 1 and f"checkpoint {run_dir}/checkpoints/6 does not restore (" in skipped[0]
    assert "Traceback" not in out + err and "resumed from the checkpoint of update 4" in out
    for a, b in zip(_params(straight, 6), _params(run_dir, 6)):
        np.testing.assert_array_equal(a, b)
    assert [r["update"] for r in _data_rows(run_dir)] == ["2", "4", "6"]


def test_a_signal_taken_inside_a_gc_callback_is_raised_at_the_next_safe_point(capfd):
    """Python can run the handler inside a garbage-collector callback (jax registers one), where an
    exception cannot propagate: once, a SIGTERM was printed there as a traceback and lost, and the
    seed trained on. It is kept, silently, and raised at the next safe point."""
    import gc

    from fsaavn_jax.signals import Interrupted, StopSignals

    def sigterm_inside(phase, info):
        if phase == "start":
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10_000):  # bytecode to run, so that Python takes the signal in here
                pass

    def collect_under_sigterm():
        gc.callbacks.append(sigterm_inside)
        try:
            gc.collect()
        finally:
            gc.callbacks.remove(sigterm_inside)

    hook = sys.unraisablehook
    with StopSignals() as signals:
        collect_under_sigterm()
        assert signals.pending == signal.SIGTERM
        with pytest.raises(Interrupted) as raised:
            signals.check()
        assert raised.value.exit_status == 143 and signals.pending is None
        signals.check()  # raised once
        # Inside a deferred block (a chunk and its record) it waits for the block's end, as any signal.
        collect_under_sigterm()
        with pytest.raises(Interrupted):
            with signals.deferred():
                signals.check()  # not a safe point inside the block
                assert signals.pending == signal.SIGTERM
    assert sys.unraisablehook is hook  # restored
    assert "Traceback" not in capfd.readouterr().err


# The child sends itself SIGTERM as XLA starts compiling the training program: the signal lands in
# compilation every time (a signal sent from outside at a guessed moment sometimes came after the
# first update on a loaded machine). Python takes it when the compiler returns, as it would an outside one.
_SIGTERM_IN_COMPILE = """
import os, signal, sys
import jax.stages
real = jax.stages.Lowered.compile
def compile_after_sigterm(self, *a, **k):
    os.kill(os.getpid(), signal.SIGTERM)
    return real(self, *a, **k)
jax.stages.Lowered.compile = compile_after_sigterm
from fsaavn_jax.train import main
main(sys.argv[1:])
"""


def test_stopped_before_the_first_checkpoint_starts_again(tmp_path, capsys):
    """SIGTERM during compilation: one line, 143; ``--resume`` and the same ``--name`` both start
    the run again (they were "no checkpoint" and "already holds a run")."""
    flags = [*SMALL, "--out", str(tmp_path), "--name", "early", "--num-updates", "2"]
    with open(tmp_path / "early.log", "w") as out:
        proc = subprocess.run([sys.executable, "-c", _SIGTERM_IN_COMPILE, *flags], stdout=out,
                              stderr=subprocess.STDOUT, env=_env(), timeout=300)
    assert proc.returncode == 143, (tmp_path / "early.log").read_text()
    log = (tmp_path / "early.log").read_text()
    assert "interrupted (SIGTERM) before the first update: nothing to save; start it again with --resume" in log
    assert "Traceback" not in log
    run_dir = run(parse_args(["--resume", str(tmp_path / "early")]))
    assert "no complete checkpoint: starting from update 0" in capsys.readouterr().out
    assert Checkpointer(run_dir, create=False).updates() == [2]
    # a run dir without a complete checkpoint (kill -9 in its first save): the same command again
    import shutil

    shutil.rmtree(os.path.join(run_dir, "checkpoints", "2"))
    partial = os.path.join(run_dir, "checkpoints", "2.orbax-checkpoint-tmp")
    os.makedirs(os.path.join(partial, "default"))  # what a kill during orbax's write leaves
    run(parse_args(flags))
    assert "stopped before its first checkpoint: starting it again" in capsys.readouterr().out
    assert not os.path.exists(partial) and Checkpointer(run_dir, create=False).updates() == [2]
    assert [r["update"] for r in _data_rows(run_dir)] == ["2"]


def test_a_compiled_program_that_cannot_fit_is_refused_before_its_first_update(tmp_path, capsys, monkeypatch):
    """The shape estimate passes; XLA's buffers, read once the program is compiled, do not fit a
    machine of 1 GB (the runtime alone is that): one line naming the flags, no run directory.
    (After the test above: the same program, so its compile is a cache hit.)"""
    import fsaavn_jax.memory as memory

    compiled = {"yet": False}
    real_footprint, real_memory = train_mod.compiled_footprint, memory.device_memory

    def footprint(c):
        compiled["yet"] = True
        return real_footprint(c)

    def device(*a):
        return ("a 1 GB machine", 10**9, 10**9) if compiled["yet"] else real_memory(*a)

    monkeypatch.setattr(train_mod, "compiled_footprint", footprint)
    monkeypatch.setattr(memory, "device_memory", device)
    status, err = _cli(capsys, [*SMALL, "--num-updates", "2", "--out", str(tmp_path), "--name", "big"])
    assert status == 2 and len(err.splitlines()) == 1, err
    assert "once compiled: XLA's temporaries" in err and "more than a 1 GB machine (1.0 GB)" in err
    assert "--encoder-chunk" in err and "--no-memory-check" in err
    assert compiled["yet"] and not (tmp_path / "big").exists()


def test_signal_during_a_checkpoint_save_waits_for_it(tmp_path, monkeypatch, capsys):
    """A SIGINT while a checkpoint is being written is taken once the save is complete (it used to
    save the same update again: StepAlreadyExistsError)."""
    real = Checkpointer.save

    def save_then_signal(self, update, state):
        os.kill(os.getpid(), signal.SIGINT)  # arrives in the middle of the save
        real(self, update, state)

    monkeypatch.setattr(Checkpointer, "save", save_then_signal)
    with pytest.raises(SystemExit) as info:
        run(parse_args([*SMALL, "--out", str(tmp_path), "--name", "int", "--num-updates", "6"]))
    assert info.value.code == 130
    assert "interrupted (SIGINT): saved the checkpoint of update 2" in capsys.readouterr().out
    assert Checkpointer(str(tmp_path / "int"), create=False).updates() == [2]
    assert [r["update"] for r in _data_rows(tmp_path / "int")] == ["2"]
