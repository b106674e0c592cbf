"""``python -m fsaavn_jax.train``: train FSAAVN (or a baseline) with PPO.

Every field of ``TrainConfig`` is a command-line flag (``--help`` lists them with their help). A
preset fills the fields first and explicit flags override it:

* ``paper``  (default): Table 4 of the paper: 5 environments on Replica and 10 on MP3D, 150-step
  rollouts, 40,000 / 60,000 updates, 128x128 views, FSA + GRU 512. Days on a CPU.
* ``smoke``: about a minute on a laptop CPU; shows the whole pipeline working.
* ``tiny``: a small room, 64x64 views, narrow network: learns visibly within minutes on a CPU.

The host loop calls the compiled program (``ppo.make_train``) for chunks of updates and, between
chunks, updates the progress bar (env-steps/s, ETA, return, success rate), appends to
``metrics.csv``, writes TensorBoard events (``tensorboard --logdir runs``) and saves orbax checkpoints of the whole training state (keeping the last k) in
the run directory, which also holds the resolved ``config.json``. ``--resume RUN_DIR`` continues
exactly where the newest checkpoint stopped; Ctrl-C saves a checkpoint first; a NaN or inf loss
stops the run with a message naming the last good checkpoint.

Sweeps: ``--sweep FIELD=V1,V2,...`` (repeatable) trains the Cartesian product of the value lists,
``--num-seeds`` seeds each, all in one compiled program (``fsaavn_jax.sweep``): the
hyper-parameters lr, ent_coef, vf_coef, clip_eps, gamma, gae_lambda, p_move and
distance_reward_scale, and the fusion (``--sweep fusion=fsa,concat,emul,em`` is Table 1 in one
program). The run directory then holds ``sweep.json`` and one ordinary run directory per variant.

Several devices (GPUs, or CPU cores with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``)
are used for data parallelism when the number of environments splits evenly over them; see
``ppo.shard_runner``. Multi-host runs: docs/training.md lists what a launcher adds around
``ppo.make_train`` (``jax.distributed.initialize()``, gathered metrics, process-0 logging); this
host loop is single-process, and multi-host was not tested (this machine has one host).

Scenes and audio (``build_env``):

* ``--scenes soundspaces --data-dir PATH``: the SoundSpaces v1 download (``data/soundspaces.py``;
  docs/soundspaces.md), with exact spectrogram tables of the split's sounds built once and cached.
* ``--scenes procedural``: the procedural scene sets of ``fsaavn_jax.scenes.sets`` (generated once,
  then cached on disk), with their physically based binaural audio rendered at every step
  (``audio/tap_bank.py``).
* ``--scenes auto`` (default): SoundSpaces when ``--data-dir`` or ``$SOUNDSPACES_DATA`` holds it,
  else procedural, with a one-line notice.
* ``--scenes builtin`` and the tiny preset: small text maps with placeholder views and audio.

``--split`` picks the paper's sound split (telephone, heard, unheard); episodes draw their sound
uniformly from the split's training sounds.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tensorboardX import SummaryWriter
from tqdm import tqdm

from fsaavn_jax import config_check
from fsaavn_jax.checkpoint import CheckpointError, Checkpointer
from fsaavn_jax.cli_errors import ErrorParser, UsageError, run_cli
from fsaavn_jax.memory import check_memory, compiled_footprint, estimate
from fsaavn_jax.run_files import MetricsLog, write_json
from fsaavn_jax.signals import Interrupted, StopSignals
from fsaavn_jax.envs import MEASUREMENTS, AVNavEnv
from fsaavn_jax.metrics import METRIC_NAMES, compute_metrics
from fsaavn_jax.ppo import make_train, shard_runner
from fsaavn_jax.runs import (  # the run API (fsaavn_jax.runs); TrainConfig stays importable from here
    CONFIG_FIELDS,
    TrainConfig,
    build_env,
    hyperparams,
    make_policy,
    ppo_config,
    read_config,
    resolve,
)
from fsaavn_jax.sweep import (
    Members,
    grid_variants,
    is_sweep_dir,
    parse_sweep,
    read_sweep,
    variant_dir_name,
    write_sweep,
)

__all__ = ["TrainConfig", "main", "parse_args", "run"]


def parse_args(argv=None) -> TrainConfig:
    """The ``TrainConfig`` of the command line. Errors of the flags' syntax (an unknown flag, a
    value that does not parse, a choice not offered, a malformed ``--sweep``) are one line naming
    the flag, exit status 2; values are range-checked by ``run`` once the preset is filled in."""
    ap = ErrorParser(prog="python -m fsaavn_jax.train", description=__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(TrainConfig):
        flags = ["--" + f.name.replace("_", "-"), *f.metadata.get("aliases", ())]
        kind = f.type if isinstance(f.type, type) else str(f.type)
        if f.metadata.get("repeat"):
            ap.add_argument(*flags, action="append", default=[], metavar=f.metadata.get("metavar"),
                            help=f.metadata["help"] + " (repeatable)")
            continue
        if f.default is False or f.default is True or "bool" in str(kind):  # None: resolve decides
            ap.add_argument(*flags, action=argparse.BooleanOptionalAction, default=f.default, help=f.metadata["help"])
            continue
        caster = int if "int" in str(kind) else float if "float" in str(kind) else str
        ap.add_argument(*flags, type=caster, default=f.default, choices=f.metadata.get("choices"),
                        help=f.metadata["help"] + (f" (default: {f.default})" if f.default is not None else ""))
    ap.add_argument("--debug", action="store_true",
                    help="let errors through with their Python traceback (default: one line, fsaavn_jax: error: ...)")
    ap.add_argument("--no-memory-check", action="store_true",
                    help="train even when the memory estimate exceeds the machine's memory")
    args = vars(ap.parse_args(argv))
    args.pop("debug")
    args.pop("no_memory_check")
    config = TrainConfig(**args)
    try:
        parse_sweep(config.sweep, CONFIG_FIELDS)
    except ValueError as e:
        ap.error(str(e))
    return config


def chunk_summary(metrics: dict) -> tuple[dict, dict]:
    """(per-chunk means of the losses, the paper metrics of the episodes the chunk finished)."""
    done = np.asarray(metrics["done"])
    losses = {k: float(np.mean(v)) for k, v in metrics.items() if k not in MEASUREMENTS and k != "done"}
    paper = compute_metrics({m: metrics[m] for m in MEASUREMENTS}, mask=done) if done.any() else {}
    return losses, {"episodes": int(done.sum()), **paper}


CSV_FIELDS = ["seed", "update", "env_steps", "wall_s", "steps_per_s", "episodes", *METRIC_NAMES,
              "total_loss", "pg_loss", "v_loss", "entropy", "approx_kl", "clip_frac", "reward_mean"]


@dataclasses.dataclass(frozen=True)
class _Variant:
    """One run directory that the program writes: the run itself, or one variant of a sweep."""

    config: TrainConfig  # resolved, with the variant's values
    run_dir: str
    label: str  # the variant's directory name in a sweep; "" for a plain run


def _write_config(run_dir: str, config: TrainConfig) -> None:
    os.makedirs(run_dir, exist_ok=True)
    write_json(os.path.join(run_dir, "config.json"), dataclasses.asdict(config))


def _has_checkpoint(run_dir: str) -> bool:
    """Whether ``run_dir/checkpoints`` holds a complete checkpoint (orbax renames a checkpoint's
    temporary directory to the bare update number only once it is complete)."""
    folder = os.path.join(run_dir, "checkpoints")
    return os.path.isdir(folder) and any(n.isdigit() for n in os.listdir(folder))


def _holds_a_run(root: str) -> bool:
    """A run (or sweep) directory with at least one complete checkpoint. One without is a run
    stopped before its first checkpoint: the same command (or ``--resume``) starts it again."""
    if _has_checkpoint(root):
        return True
    if is_sweep_dir(root):
        try:
            return any(_has_checkpoint(os.path.join(root, v["dir"])) for v in read_sweep(root)["variants"])
        except (OSError, ValueError, KeyError, TypeError):
            return True  # an unreadable sweep.json: do not overwrite what may be a run
    return False


def _resume_dirs(config: TrainConfig) -> tuple[str, list[_Variant], tuple[str, ...]]:
    """The run directories of ``--resume`` with their saved configs (validated, naming the file)."""
    root = config.resume
    if config.sweep:
        raise UsageError("--sweep cannot be combined with --resume: a resumed sweep keeps the grid of its sweep.json")
    if config.num_updates is not None and config.num_updates < 1:
        raise UsageError(f"--num-updates must be a positive integer, got {config.num_updates}")
    if not os.path.isdir(root):
        raise UsageError(f"--resume {root}: no such directory")
    if not is_sweep_dir(root) and not os.path.exists(os.path.join(root, "config.json")):
        raise UsageError(f"--resume {root}: not a run directory (it has no config.json)")
    if not os.access(root, os.W_OK | os.X_OK):
        raise UsageError(f"--resume {root}: the run directory is not writable")
    # The saved config rules; only the run's length may be extended.
    longer = {"num_updates": config.num_updates} if config.num_updates else {}
    saved = lambda d: dataclasses.replace(read_config(d), **longer, resume=d)  # noqa: E731
    if not is_sweep_dir(root):
        return root, [_Variant(saved(root), root, "")], ()
    spec = read_sweep(root)
    variants = [_Variant(saved(os.path.join(root, v["dir"])), os.path.join(root, v["dir"]), v["dir"])
                for v in spec["variants"]]
    return root, variants, tuple(spec["grid"])


def _prepare(config: TrainConfig, log=print) -> tuple[str, list[_Variant], tuple[str, ...]]:
    """(the run directory, the run directories it trains, the swept fields) of a new or resumed run.

    Every value is checked first (``config_check``; nothing is written for a refused command). A
    new run's config.json (a sweep's sweep.json and its variants' config.json) is written here.
    """
    if config.resume:
        return _resume_dirs(config)
    config = resolve(config)
    config_check.check(config)
    grid = parse_sweep(config.sweep, CONFIG_FIELDS)
    root = os.path.join(config.out, config.name)
    if "distance_reward_scale" in grid and config.reward == "paper":
        raise UsageError("--sweep distance_reward_scale: the paper reward does not use it "
                         "(--reward soundspaces and cmhm do)")
    variants = []
    for values in grid_variants(grid):
        label = variant_dir_name(values)
        vc = dataclasses.replace(config, sweep=(), out=root, name=label, **values)
        for field, what in config_check.problems(vc):
            raise UsageError(f"--sweep {field}={values.get(field, getattr(vc, field))}: {field} {what}")
        variants.append(_Variant(vc, os.path.join(root, label), label))
    if _holds_a_run(root):
        raise FileExistsError(f"{root} already holds a run; use --resume {root} or another --name")
    if os.path.exists(os.path.join(root, "config.json")) or is_sweep_dir(root):
        log(f"{root} holds a run stopped before its first checkpoint: starting it again")
    config_check.check_paths(config)
    if not grid:
        _write_config(root, config)
        return root, [_Variant(config, root, "")], ()
    for v in variants:
        _write_config(v.run_dir, v.config)
    write_sweep(root, dataclasses.asdict(config), grid, [(v.label, {f: getattr(v.config, f) for f in grid})
                                                         for v in variants])
    return root, variants, tuple(grid)


def _check_variants_agree(variants: list[_Variant], swept: tuple[str, ...]) -> None:
    """All variants of one program share every field but the swept ones (a resumed sweep's
    config.json files may have been edited)."""
    own = set(swept) | {"out", "name", "resume"}
    base = variants[0].config
    for v in variants[1:]:
        differ = [f for f in CONFIG_FIELDS if f not in own and getattr(v.config, f) != getattr(base, f)]
        if differ:
            raise ValueError(f"{v.run_dir}/config.json differs from {variants[0].run_dir}/config.json in {differ}: "
                             "the variants of a sweep may differ only in the swept fields")


def _restore(ckpts: list[Checkpointer], variants: list[_Variant], like: list, log=print):
    """(update, the states of every variant) from the newest update that every variant has a
    checkpoint of *that restores*; (0, None) when no update has one in every variant (a run
    stopped before its first complete checkpoint starts again from its initial state).

    A checkpoint that does not restore, or whose update counter disagrees with its name, is
    reported (its directory and why) and moved to ``bad_checkpoints/``; the next older common
    update is tried. Checkpoints after the update restored are dropped: the run recomputes them.
    A sweep stopped between the saves of two variants resumes from the update before.

    Raises:
      CheckpointError: there were common checkpoints but none restores (each is named, with why).
    """
    def counter(u, state):
        got = int(np.asarray(state.update).ravel()[0])
        return None if got == u else f"its update counter is {got}"

    common = sorted(set.intersection(*(set(ck.updates()) for ck in ckpts)), reverse=True)
    failures = []
    for u in common:
        states = []
        for ck, shape in zip(ckpts, like):
            try:
                state = ck.restore(shape, u)
                reason = counter(u, state)
                if reason:
                    raise CheckpointError(f"checkpoint {ck.path(u)} is inconsistent ({reason})")
            except CheckpointError as e:
                failures.append(str(e))
                log(f"skipped {e}; moved it to {ck.set_aside(u)}")
                break
            states.append(state)
        else:
            _drop_after(ckpts, variants, u, log)
            return u, states
    if failures:
        raise CheckpointError("no checkpoint restores: " + "; ".join(failures) + " (they were moved to "
                              "bad_checkpoints/; --resume again starts the run from update 0)")
    _drop_after(ckpts, variants, 0, log)
    return 0, None


def _drop_after(ckpts: list[Checkpointer], variants: list[_Variant], update: int, log) -> None:
    for ck, v in zip(ckpts, variants):
        dropped = ck.drop_after(update)  # recomputed (identically) from the update restored
        if dropped:
            log(f"{v.run_dir}: dropped the checkpoints of updates {dropped}, after the newest common one")


class _RunLog:
    """metrics.csv and the TensorBoard runs (one per seed) of one run directory."""

    def __init__(self, run_dir: str, seeds: list[int], done_updates: int, steps_per_update: int):
        self.csv_path = os.path.join(run_dir, "metrics.csv")
        self._csv = MetricsLog(self.csv_path, CSV_FIELDS, done_updates)
        self._rows: list[dict] = []
        # The training seconds of the attempts before this one (0 for a new run): a resumed run's
        # wall_s goes on from there, so that curves against wall-clock add its sittings up.
        self.wall_s_before = max((float(r["wall_s"]) for r in self._csv.kept), default=0.0)
        # purge_step drops events a previous attempt logged after the restored checkpoint (or,
        # for a run started again before its first checkpoint, all of them).
        tb_root = os.path.join(run_dir, "tb")
        purge = done_updates * steps_per_update if os.path.isdir(tb_root) else None
        self._tb = {seed: SummaryWriter(os.path.join(tb_root, f"seed{seed}"), purge_step=purge) for seed in seeds}

    def write(self, row: dict) -> None:
        self._rows.append(row)
        tb = self._tb[row["seed"]]
        for name in CSV_FIELDS[4:]:
            group = "metrics" if name in METRIC_NAMES or name == "episodes" else "train"
            if np.isfinite(row[name]):
                tb.add_scalar(f"{group}/{name}", row[name], row["env_steps"])
        tb.flush()

    def flush(self) -> None:
        """The chunk's rows onto disk, in one append (before the checkpoint of those updates)."""
        self._csv.append(self._rows)
        self._rows = []

    def close(self) -> None:
        self._csv.close()
        for w in self._tb.values():
            w.close()


def _program(config: TrainConfig, variants: list[_Variant], env: AVNavEnv, env_params):
    """(the trainer of the one program, its ``Members``, ``start``) for the run directories ``variants``.

    ``start(variant)`` is the variant's initial state as its own non-sweep run would have it (the
    standalone trainer of its fusion, its seeds' keys and hyper-parameters); with
    ``abstract=True`` only its shapes, to restore a checkpoint into. The program uses a fusion
    switch when the variants' fusions differ.
    """
    ppo = ppo_config(config)
    fusions = tuple(dict.fromkeys(v.config.fusion for v in variants))
    trainers = {f: make_train(ppo, env, env_params, make_policy(env, config, fusion=f)) for f in fusions}
    program = trainers[fusions[0]] if len(fusions) == 1 else make_train(
        ppo, env, env_params, make_policy(env, config, fusion="switch", fusions=fusions))
    hps = {v.run_dir: hyperparams(v.config, env_params) for v in variants}
    members = Members(config.num_seeds, [v.config.fusion for v in variants], program, trainers,
                      hps[variants[0].run_dir])
    if config.num_seeds == 1:
        key = jax.random.PRNGKey(config.seed)
        inits = {f: jax.jit(tr.init) for f, tr in trainers.items()}
    else:  # the seeds' keys; one init program per fusion, the hyper-parameters are its data
        key = jax.vmap(jax.random.PRNGKey)(jnp.arange(config.seed, config.seed + config.num_seeds))
        inits = {f: jax.jit(jax.vmap(tr.init, in_axes=(0, None))) for f, tr in trainers.items()}

    def start(variant: _Variant, abstract: bool = False):
        init = inits[variant.config.fusion]
        return (jax.eval_shape(init, key, hps[variant.run_dir]) if abstract else init(key, hps[variant.run_dir]))

    return program, members, start


def run(config: TrainConfig, memory_check: bool = True) -> str:
    """Train (or resume) a run, a multi-seed run or a sweep; returns the run directory (a sweep's root).

    All three are one compiled program and one host loop: the program trains ``members.size``
    members (variants x seeds), and ``Members`` maps its state to each run directory's own.

    Every value is checked before anything is built (``UsageError`` naming the flag, or
    ``RunFileError`` naming a resumed run's file), and the memory the program needs is estimated
    from shapes before anything is allocated (``memory_check``: refuse what cannot fit). SIGINT
    and SIGTERM save a checkpoint of the last completed update and exit with status 130 / 143.
    """
    with StopSignals() as signals:
        return _run(config, signals, memory_check)


def _run(config: TrainConfig, signals: StopSignals, memory_check: bool) -> str:
    if not config.resume and config.name is None:
        config = dataclasses.replace(config, name=resolve(config).name)  # one time stamp for the whole run
    new_root = None if config.resume else os.path.join(config.out, config.name)
    fresh = new_root is not None and not os.path.exists(new_root)
    try:
        return _train(config, signals, memory_check)
    except (ValueError, OSError):
        # A command refused before its first update (a value, the memory estimate, the scenes'
        # data) leaves no run directory behind when it made it.
        if fresh and os.path.isdir(new_root) and not _has_checkpoint(new_root):
            shutil.rmtree(new_root, ignore_errors=True)
        raise


@dataclasses.dataclass
class _Training:
    """What the steps of one training session share: the run directories it writes, their
    checkpointers and logs once open, and the state of the last completed update, which an
    interrupt saves."""

    root: str
    variants: list[_Variant]
    sweep: bool
    seeds: list[int]
    ckpts: list[Checkpointer] = dataclasses.field(default_factory=list)
    logs: list[_RunLog] = dataclasses.field(default_factory=list)
    members: Members | None = None
    runner: Any = None  # the state of the last completed update, once there is one
    done_updates: int = 0
    start_update: int = 0
    saved_where: str = ""  # where the checkpoints are, for the message of a non-finite loss
    bar: Any = None
    t_start: float = 0.0
    wall_s_before: float = 0.0  # training seconds of a resumed run's earlier attempts (metrics.csv)

    def save(self, update: int, state) -> None:
        """A checkpoint of ``update`` in every run directory, each of its own part of ``state``."""
        for ckpt, part in zip(self.ckpts, self.members.split(state)):
            ckpt.save(update, part)

    def who(self, m: int) -> str:
        """Member ``m`` in messages: its seed, and its variant in a sweep."""
        v, s = self.members.variant_seed(m)
        return f"{self.variants[v].label} seed {self.seeds[s]}" if self.sweep else f"seed {self.seeds[s]}"

    def close(self) -> None:
        for log in self.logs:
            log.close()
        for ckpt in self.ckpts:
            ckpt.close()


def _train(config: TrainConfig, signals: StopSignals, memory_check: bool) -> str:
    """The steps of a run: its directories, the program, the state it starts from, the loop."""
    root, variants, swept = _prepare(config)
    _check_variants_agree(variants, swept)
    config = variants[0].config  # every field the variants share
    t = _Training(root, variants, bool(swept), list(range(config.seed, config.seed + config.num_seeds)),
                  saved_where=root)
    try:
        env, env_params, where = build_env(config)
        program, t.members, start = _program(config, variants, env, env_params)
        like = [start(v, abstract=True) for v in variants]  # shapes only: nothing allocated yet
        if memory_check:
            _check_memory(config, t.members, like)
        _announce(t, config, program, where)
        _open_checkpoints(t, config, signals)
        _initial_state(t, config, like, start)
        chunk = _chunk_program(t, config, program)
        _compile(chunk, t.runner, config, memory_check)
        _loop(t, config, chunk, signals)
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (signals.Interrupted)
        _interrupted(t, e, signals)
    finally:
        t.close()
    t.bar.close()
    where_metrics = f"each variant's metrics.csv under {root}" if t.sweep else t.logs[0].csv_path
    print(f"done: {t.done_updates} updates in {time.perf_counter() - t.t_start:.0f} s; metrics in {where_metrics}")
    return root


def _check_memory(config: TrainConfig, members: Members, like: list) -> None:
    """Refuse (``memory.check_memory``) a program whose estimated memory cannot fit; print the estimate."""
    joined = jax.eval_shape(members.join, like) if members.size > 1 else like[0]
    est = estimate(joined, config.num_steps, config.num_minibatches)
    scale = "--num-envs / --num-steps / --image-size" + (" / --num-seeds" if members.size > 1 else "")
    check_memory(est, f"{scale} ({config.num_envs} x {config.num_steps}, {config.image_size} px, "
                      f"{members.size} member(s))")
    print(f"memory estimate: {est.describe()}")


def _check_compiled_memory(config: TrainConfig, footprint) -> None:
    """``_check_memory`` for the compiled program (``memory.compiled_footprint``), which also sees
    what an encoder keeps for its backward pass; the message names the flags that size it."""
    samples = config.num_envs * config.num_steps // config.num_minibatches
    flags = "--num-envs / --num-steps / --num-minibatches / --image-size"
    sizes = (f"{config.num_envs} x {config.num_steps}, {config.num_minibatches} minibatches of {samples} samples, "
             f"{config.image_size} px")
    advice = "give fewer envs or steps or more minibatches"
    if config.agent == "fsaavn":  # the waypoint agents train without --encoder-chunk (agents.py)
        flags, sizes = f"--encoder-chunk / {flags}", f"{config.encoder_chunk}, {sizes}"
        advice = (f"run the encoders of the PPO loss over fewer samples at a time (--encoder-chunk, a divisor "
                  f"of {samples}), or {advice}")
    check_memory(footprint, f"{flags} ({sizes})", advice=advice)


def _announce(t: _Training, config: TrainConfig, program, where: str) -> None:
    if t.sweep:
        print(f"sweep {t.root}: {len(t.variants)} variants ({'; '.join(v.label for v in t.variants)}) x "
              f"{len(t.seeds)} seed(s) = {t.members.size} members in one program")
    print(f"run {t.root}: {program.policy.config.name}, {config.num_envs} envs x {config.num_steps} steps x "
          f"{config.num_updates} updates, on {where}")


def _open_checkpoints(t: _Training, config: TrainConfig, signals: StopSignals) -> None:
    # orbax starts a background thread when a manager is made; a signal in the middle of that would
    # leave a manager the finally of _train cannot close (its thread then dies noisily at exit).
    with signals.deferred():
        t.ckpts.extend(Checkpointer(v.run_dir, keep=config.keep_checkpoints) for v in t.variants)
    t.saved_where = f"the checkpoints/ of every variant under {t.root}" if t.sweep else t.ckpts[0].directory


def _initial_state(t: _Training, config: TrainConfig, like: list, start) -> None:
    """``t.runner``: the newest common checkpoint of a resumed run, else the initial state."""
    states = None
    if config.resume:
        t.start_update, states = _restore(t.ckpts, t.variants, like)
        if states is None:
            print(f"{t.root} has no complete checkpoint" + (" common to every variant" if t.sweep else "")
                  + ": starting from update 0 with its saved config")
    if t.start_update > config.num_updates:
        raise UsageError(f"--num-updates {config.num_updates} is below the {t.start_update} updates {t.root} has "
                         "done (its newest checkpoint); give at least that to continue it")
    t.runner = t.members.join(states if states is not None else [start(v) for v in t.variants])
    t.done_updates = t.start_update = int(np.asarray(t.runner.update).ravel()[0])
    if config.resume and states is not None:
        print(f"resumed from the checkpoint of update {t.done_updates}" + (" of every variant" if t.sweep else ""))


def _chunk_program(t: _Training, config: TrainConfig, program):
    """The compiled chunk of updates for every member; shards ``t.runner`` over several devices
    when the run allows data parallelism."""
    members = t.members
    if members.size == 1:
        chunk = program.chunk
    else:  # one program trains every member: vmap over the leading member axis of the runner state
        chunk = jax.jit(lambda r, k: jax.vmap(lambda one: program.chunk(one, k))(r), static_argnums=1)
    if jax.device_count() > 1:
        if members.size == 1 and config.num_envs % jax.device_count() == 0:
            t.runner = shard_runner(t.runner)
            print(f"data parallel: {config.num_envs} environments over {jax.device_count()} devices")
        else:
            print(f"note: using one of {jax.device_count()} devices ({config.num_envs} environments, "
                  f"{members.size} members: data parallelism needs one member and envs that split evenly)")
    return chunk


def _compile(chunk, runner, config: TrainConfig, memory_check: bool) -> None:
    """Compile the chunk before the first update; refuse (``_check_compiled_memory``) a program
    whose buffers, as XLA assigned them, cannot fit."""
    t0 = time.perf_counter()
    print("compiling the training program...", end=" ", flush=True)
    footprint = compiled_footprint(chunk.lower(runner, min(config.updates_per_chunk, config.num_updates)).compile())
    print(f"{time.perf_counter() - t0:.1f} s" + (f"; it needs {footprint.describe()}" if footprint else ""))
    if memory_check and footprint is not None:
        _check_compiled_memory(config, footprint)


def _loop(t: _Training, config: TrainConfig, chunk, signals: StopSignals) -> None:
    """Chunks of updates until ``config.num_updates``, each logged and checkpointed (``_record``)."""
    steps_per_update = config.num_envs * config.num_steps
    steps_per_member_update = t.members.size * steps_per_update  # the bar counts every member's steps
    with signals.deferred():  # metrics.csv is repaired and rewritten atomically; let that finish
        t.logs.extend(_RunLog(v.run_dir, t.seeds, t.done_updates, steps_per_update) for v in t.variants)
    t.bar = tqdm(total=config.num_updates * steps_per_member_update, initial=t.done_updates * steps_per_member_update,
                 unit="step", unit_scale=True, desc="train", file=sys.stdout, mininterval=1.0)
    t.wall_s_before = max(log.wall_s_before for log in t.logs)
    t.t_start = time.perf_counter()
    while t.done_updates < config.num_updates:
        signals.check()  # a signal Python could not raise where it took it (StopSignals._unraisable)
        to_ckpt = config.checkpoint_every - t.done_updates % config.checkpoint_every
        k = min(config.updates_per_chunk, config.num_updates - t.done_updates, to_ckpt)
        # From the chunk's start to the end of its checkpoint's save a signal waits (StopSignals.deferred):
        # the state, metrics.csv and the checkpoints move on together, and a SIGTERM that lands while
        # XLA runs the chunk (it cannot be stopped; Python takes the signal when it returns) keeps the
        # chunk's updates instead of throwing away minutes of finished work.
        with signals.deferred():
            t0 = time.perf_counter()
            new_runner, metrics = chunk(t.runner, k)
            metrics = jax.device_get(metrics)
            dt = time.perf_counter() - t0
            per_member = _record(t, config, new_runner, metrics, k, k * steps_per_member_update / dt)
        t.bar.update(k * steps_per_member_update)
        mean = lambda m: np.mean([p.get(m, np.nan) for _, p in per_member])  # noqa: E731
        t.bar.set_postfix(ret=f"{mean('R_mean'):.2f}", SRT=f"{mean('SRT'):.2f}", refresh=False)


def _record(t: _Training, config: TrainConfig, new_runner, metrics, k: int, steps_per_s: float) -> list:
    """The chunk of ``k`` updates that ended in ``new_runner``: refused on a non-finite loss (the
    last good state saved), else made the current state, its rows written to every metrics.csv
    and TensorBoard run, and checkpointed when due. Returns each member's (losses, paper metrics)."""
    members = t.members
    per_member = [chunk_summary(members.member(metrics, m)) for m in range(members.size)]
    bad = [m for m, (losses, _) in enumerate(per_member) if not np.isfinite(losses["total_loss"])]
    if bad:
        t.save(t.done_updates, t.runner)  # the last good state
        raise FloatingPointError(
            f"non-finite loss ({', '.join(t.who(m) for m in bad)}) in updates {t.done_updates + 1}.."
            f"{t.done_updates + k}; stopped. The last good state is the checkpoint of update "
            f"{t.done_updates} in {t.saved_where}"
        )
    t.runner, t.done_updates = new_runner, t.done_updates + k
    steps_per_update = config.num_envs * config.num_steps
    for m, (losses, paper) in enumerate(per_member):
        v, s = members.variant_seed(m)
        t.logs[v].write({
            "seed": t.seeds[s], "update": t.done_updates, "env_steps": t.done_updates * steps_per_update,
            "wall_s": round(t.wall_s_before + time.perf_counter() - t.t_start, 3),
            # the whole program's rate: all members (seeds and variants) together
            "steps_per_s": round(steps_per_s, 1),
            "episodes": paper["episodes"], **{m_: paper.get(m_, float("nan")) for m_ in METRIC_NAMES},
            **{f: losses[f] for f in CSV_FIELDS if f in losses},
        })
    for log in t.logs:
        log.flush()  # on disk before the checkpoint: metrics.csv never lags the checkpoints
    if t.done_updates % config.checkpoint_every == 0 or t.done_updates == config.num_updates:
        t.save(t.done_updates, t.runner)
    return per_member


def _interrupted(t: _Training, e: KeyboardInterrupt, signals: StopSignals):
    """Ctrl-C or SIGTERM: save the last completed update (if it is new) and exit with 130 / 143."""
    if t.bar is not None:
        t.bar.close()
    status = e.exit_status if isinstance(e, Interrupted) else 130
    what = f"interrupted ({e.name})" if isinstance(e, Interrupted) else "interrupted"
    if t.runner is not None and t.done_updates > t.start_update and t.ckpts:
        with signals.deferred(raise_pending=False):  # a second signal does not cut the save short
            t.save(t.done_updates, t.runner)
        print(f"\n{what}: saved the checkpoint of update {t.done_updates}"
              f"{' of every variant' if t.sweep else ''}; continue with --resume {t.root}", flush=True)
    elif t.start_update:
        print(f"\n{what} before update {t.start_update + 1}: the checkpoint of update {t.start_update} is kept; "
              f"continue with --resume {t.root}", flush=True)
    else:
        print(f"\n{what} before the first update: nothing to save; start it again with --resume {t.root}",
              flush=True)
    raise SystemExit(status)


def main(argv=None):
    """The command line (``python -m fsaavn_jax.train --help``); errors are one line (see
    ``cli_errors.run_cli``) unless ``--debug``."""
    def train(args):
        run(parse_args(args), memory_check="--no-memory-check" not in args)

    run_cli(train, argv)


if __name__ == "__main__":
    main()
