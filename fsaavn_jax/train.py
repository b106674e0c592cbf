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

* ``--scenes soundspaces --data-dir PATH``: the SoundSpaces v1 download (``scenes/soundspaces.py``;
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
import csv
import dataclasses
import json
import math
import os
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tensorboardX import SummaryWriter
from tqdm import tqdm

from fsaavn_jax.checkpoint import Checkpointer
from fsaavn_jax.envs import MEASUREMENTS, AVNavEnv, EnvConfig
from fsaavn_jax.metrics import METRIC_NAMES, compute_metrics
from fsaavn_jax.models.fusion import FUSIONS
from fsaavn_jax.models.policy import ActorCritic
from fsaavn_jax.ppo import Hyperparams, PPOConfig, make_train, policy_config_for, shard_runner
from fsaavn_jax.audio.tap_bank import procedural_tap_bank
from fsaavn_jax.scenes import SceneBank, builtin_scenes, from_ascii
from fsaavn_jax.scenes.sets import load_procedural
from fsaavn_jax.scenes.soundspaces import load_soundspaces
from fsaavn_jax.sweep import (
    FLOAT_FIELDS,
    Members,
    grid_variants,
    is_sweep_dir,
    parse_sweep,
    read_sweep,
    variant_dir_name,
    write_sweep,
)


def _field(default, help: str, **kw):
    return dataclasses.field(default=default, metadata={"help": help, **kw})


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run. ``None`` means "the preset decides"."""

    preset: str = _field("paper", "paper (Table 4), smoke (about a minute on a CPU), tiny (learns in minutes)",
                         choices=("paper", "smoke", "tiny"))
    env: str = _field("replica", "scene family: replica (0.5 m grid, 44.1 kHz) or mp3d (1 m grid, 16 kHz)",
                      choices=("replica", "mp3d"))
    scenes: str = _field("auto", "scene source: auto (SoundSpaces data when --data-dir or $SOUNDSPACES_DATA holds "
                         "it, else procedural), soundspaces, procedural, or builtin (the small text maps)",
                         choices=("auto", "soundspaces", "procedural", "builtin"))
    data_dir: str | None = _field(None, "SoundSpaces data root (holding metadata/, binaural_rirs/, ...) for --scenes "
                                  "soundspaces or auto (default: $SOUNDSPACES_DATA)")
    num_scenes: int | None = _field(None, "use only the first N training scenes (default: the whole split)")
    split: str = _field("telephone", "sound split (paper section 5): telephone (one sound everywhere), heard (all "
                        "102 sounds in train, val and test) or unheard (disjoint 73/11/18 train/val/test sounds)",
                        choices=("telephone", "heard", "unheard"))
    fusion: str = _field("fsa", "audio-visual fusion (models.fusion.FUSIONS; docs/fusion.md): fsa (Eq. 1, literal), "
                         "concat (SoundSpaces), emul, em, fsa2/fsa4/fsa8 (2/4/8 tokens), fsa-cat ((+) as concat)",
                         choices=FUSIONS)
    encoder: str = _field("cnn", "encoders: cnn, vit-v, vit, capsule-v, capsule",
                          choices=("cnn", "vit-v", "vit", "capsule-v", "capsule"))
    modality: str = _field("depth", "visual input: depth, rgb, rgbd, blind", choices=("depth", "rgb", "rgbd", "blind"))
    hearing: str = _field("binaural", "audio input: binaural, or deaf (the spectrogram is all zeros: the vision-only "
                          "control of docs/results.md)", choices=("binaural", "deaf"))
    reward: str = _field("soundspaces", "reward form: soundspaces (Table 4: distance scale 1.0) or paper "
                         "(section 4: +0.25 per approaching step)", choices=("soundspaces", "paper"))
    num_envs: int | None = _field(None, "parallel environments (paper: 5 replica, 10 mp3d)")
    num_steps: int | None = _field(None, "rollout length per update (paper: 150)")
    num_updates: int | None = _field(None, "PPO updates (paper: 40,000 replica, 60,000 mp3d)")
    total_steps: int | None = _field(None, "env steps in total; overrides num_updates when given")
    update_epochs: int = _field(4, "PPO epochs per update")
    num_minibatches: int = _field(1, "minibatches per epoch (whole environment sequences)")
    lr: float | None = _field(None, "Adam learning rate (paper: 2.5e-4)")
    ent_coef: float = _field(0.02, "entropy coefficient")
    clip_eps: float = _field(0.1, "PPO clip range")
    vf_coef: float = _field(0.5, "value loss coefficient")
    max_grad_norm: float = _field(0.5, "global gradient-norm clip")
    gamma: float = _field(0.99, "discount")
    gae_lambda: float = _field(0.95, "GAE lambda (the paper's tau)")
    anneal_lr: bool = _field(False, "linear learning-rate decay (off in Table 4)")
    anneal_clip: bool = _field(False, "linear clip decay (off in Table 4)")
    encoder_chunk: int = _field(0, "run the encoders of the PPO loss over chunks of this many samples, recomputing "
                                "their activations in the backward pass: less memory (e.g. for ViT encoders), one "
                                "more forward pass; 0: the whole minibatch at once")
    image_size: int | None = _field(None, "side of the egocentric views (paper: 128)")
    hidden_size: int | None = _field(None, "GRU and encoder width (paper: 512)")
    p_move: float = _field(0.3, "probability that the target moves after a non-STOP action")
    distance_reward_scale: float = _field(1.0, "weight of the soundspaces reward's distance term (reward per "
                                          "metre of geodesic distance gained; unused by the paper reward)")
    max_episode_steps: int | None = _field(None, "episode length limit (paper: 500)")
    updates_per_chunk: int | None = _field(None, "updates per compiled call; the host logs between calls")
    checkpoint_every: int | None = _field(None, "save a checkpoint every this many updates (and at the end)")
    keep_checkpoints: int = _field(3, "how many recent checkpoints to keep")
    resume: str | None = _field(None, "continue the run in this directory from its newest checkpoint, "
                                "with its saved config (other flags are ignored, except --num-updates to extend it)")
    seed: int = _field(0, "random seed (of the first seed when --num-seeds > 1)")
    num_seeds: int = _field(1, "seeds seed, seed+1, ... trained together, vmapped in one program",
                            aliases=("--seeds",))
    sweep: tuple[str, ...] = _field((), "FIELD=V1,V2,...: train every combination of the values given (repeat the "
                                    "flag for more fields), --num-seeds seeds each, in one program; one run "
                                    "directory per variant under the run directory, listed in its sweep.json. "
                                    f"Fields: {', '.join(FLOAT_FIELDS)}, fusion", repeat=True,
                                    metavar="FIELD=V1,V2,...")
    out: str = _field("runs", "directory under which the run directory is created")
    name: str | None = _field(None, "run directory name (default: <env>-<fusion>-<modality>-s<seed>-<time>, "
                              "<env>-sweep-<fields>-<modality>-s<seed>-<time> for a sweep)")

    def __post_init__(self):
        # From the CLI and from config.json the flags come as a list; keep the config hashable.
        object.__setattr__(self, "sweep", tuple(self.sweep or ()))


CONFIG_FIELDS = tuple(f.name for f in dataclasses.fields(TrainConfig))

PRESETS: dict[str, dict[str, Any]] = {
    "paper": dict(num_steps=150, lr=2.5e-4, image_size=128, hidden_size=512, max_episode_steps=500,
                  updates_per_chunk=10, checkpoint_every=500),
    "smoke": dict(num_envs=4, num_steps=16, num_updates=8, lr=2.5e-4, image_size=64, hidden_size=64,
                  max_episode_steps=100, updates_per_chunk=2, checkpoint_every=4, num_scenes=2),
    "tiny": dict(num_envs=16, num_steps=32, num_updates=160, lr=1e-3, image_size=64, hidden_size=64,
                 max_episode_steps=60, updates_per_chunk=10, checkpoint_every=40),
}
PAPER_ENVS = {"replica": 5, "mp3d": 10}
PAPER_UPDATES = {"replica": 40_000, "mp3d": 60_000}

# The tiny preset's room: small enough that a policy learns to catch the target in minutes.
TINY_ROOM = """
#######
#.....#
#.....#
#.....#
#######
"""


def resolve(config: TrainConfig) -> TrainConfig:
    """Fill every ``None`` field from the preset (and the paper's per-env values)."""
    fill = dict(PRESETS[config.preset])
    if config.preset == "paper":
        fill.update(num_envs=PAPER_ENVS[config.env], num_updates=PAPER_UPDATES[config.env])
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    for k, v in fill.items():
        if values[k] is None:
            values[k] = v
    if values["total_steps"] is not None:
        values["num_updates"] = max(1, math.ceil(values["total_steps"] / (values["num_envs"] * values["num_steps"])))
    if values["name"] is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        what = values["fusion"]
        if config.sweep:
            what = "sweep-" + "-".join(parse_sweep(config.sweep, CONFIG_FIELDS))
        values["name"] = f"{values['env']}-{what}-{values['modality']}-s{values['seed']}-{stamp}"
    return TrainConfig(**values)


def build_env(config: TrainConfig, scene_split: str = "train", sound_subset: str | None = None,
              with_scenes: bool = False):
    """(env, env_params, a description of the scenes and sounds) for one (scene split, sound subset);
    with ``with_scenes`` also the list of ``Scene`` objects in the bank's slot order (their names and
    top-down maps, for plots).

    ``sound_subset`` (train, val or test) picks the sounds of ``config.split`` that episodes draw
    from; it defaults to ``scene_split``. Training uses ("train", "train"); evaluation on the test
    scenes with unheard sounds uses ("test", "test").
    """
    sound_subset = sound_subset or scene_split
    if config.preset == "tiny":
        rate = 44100 if config.env == "replica" else 16000
        scenes = [from_ascii(TINY_ROOM, grid_size=1.0, name="tiny_room", sample_rate=rate,
                             image_size=config.image_size)]
        bank, audio, where = SceneBank.stack(scenes), None, "tiny_room (text map, placeholder views and audio)"
    elif config.scenes == "builtin":
        scenes = builtin_scenes(config.env, image_size=config.image_size)
        bank, audio = SceneBank.stack(scenes), None
        where = f"{len(scenes)} built-in text maps (placeholder views and audio)"
    elif config.scenes == "soundspaces" or (config.scenes == "auto" and soundspaces_dir(config) is not None):
        data_dir = soundspaces_dir(config)
        if data_dir is None:
            raise FileNotFoundError("--scenes soundspaces needs --data-dir PATH (or $SOUNDSPACES_DATA): the folder "
                                    "holding metadata/, binaural_rirs/, scene_observations/, sounds/ and datasets/")
        if sound_subset != scene_split:
            raise ValueError("SoundSpaces episodes fix the sounds of each split: the sound subset must be the "
                             f"scene split, got {sound_subset!r} for {scene_split!r}")
        bank, audio, report = load_soundspaces(data_dir, config.env, scene_split, sound_split=config.split,
                                               image_size=config.image_size, num_scenes=config.num_scenes,
                                               progress=True)
        scenes = report.scene_objects
        missing = sum(report.missing_rir_pairs.values())
        where = (f"{int(bank.scene_mask.sum())} SoundSpaces {config.env} {scene_split} scenes from {data_dir}, "
                 f"{audio.num_sounds} sound(s); RIR pairs missing (masked): {missing}")
    else:
        if config.scenes == "auto":
            print(f"fsaavn_jax: no SoundSpaces data (--data-dir or $SOUNDSPACES_DATA); using the procedural "
                  f"{config.env} scenes", file=sys.stderr)
        procedural = load_procedural(config.env, scene_split, image_size=config.image_size,
                                     num_scenes=config.num_scenes, progress=True)
        scenes = [p.scene for p in procedural]
        bank = SceneBank.stack(scenes)
        audio = procedural_tap_bank(procedural, bank, config.split, sound_subset)
        where = (f"{int(bank.scene_mask.sum())} procedural {config.env} {scene_split} scenes, "
                 f"{audio.num_sounds} {config.split}/{sound_subset} sound(s), rendered binaural audio")
    env = AVNavEnv(bank, EnvConfig(modality=config.modality, reward=config.reward, hearing=config.hearing))
    env_params = env.default_params.replace(max_steps=config.max_episode_steps, p_move=config.p_move,
                                            distance_reward_scale=config.distance_reward_scale, audio=audio)
    return (env, env_params, where, scenes) if with_scenes else (env, env_params, where)


def soundspaces_dir(config: TrainConfig) -> str | None:
    """The SoundSpaces data root to use: ``--data-dir``, else ``$SOUNDSPACES_DATA``, if it has metadata/."""
    path = config.data_dir or os.environ.get("SOUNDSPACES_DATA")
    if path is None:
        return None
    if config.scenes == "auto" and not os.path.isdir(os.path.join(path, "metadata")):
        return None
    return path


def build(config: TrainConfig):
    """(env, env_params, policy, ppo, a description of the scenes) for a resolved config."""
    env, env_params, where = build_env(config)
    return env, env_params, make_policy(env, config), ppo_config(config), where


def make_policy(env: AVNavEnv, config: TrainConfig, **overrides) -> ActorCritic:
    """The config's policy for ``env``'s observations; ``overrides`` replace PolicyConfig fields
    (a sweep's switch: ``fusion="switch", fusions=(...)``)."""
    kw = dict(fusion=config.fusion, encoder=config.encoder, hidden_size=config.hidden_size)
    return ActorCritic(policy_config_for(env, **{**kw, **overrides}))


def ppo_config(config: TrainConfig) -> PPOConfig:
    return PPOConfig(
        num_envs=config.num_envs, num_steps=config.num_steps, num_updates=config.num_updates,
        update_epochs=config.update_epochs, num_minibatches=config.num_minibatches, gamma=config.gamma,
        gae_lambda=config.gae_lambda, clip_eps=config.clip_eps, vf_coef=config.vf_coef,
        ent_coef=config.ent_coef, lr=config.lr, max_grad_norm=config.max_grad_norm,
        anneal_lr=config.anneal_lr, anneal_clip=config.anneal_clip, encoder_chunk=config.encoder_chunk,
    )


def hyperparams(config: TrainConfig, env_params) -> Hyperparams:
    """The traced hyper-parameters of a resolved config (what a sweep varies)."""
    return Hyperparams.from_config(ppo_config(config), env_params.replace(
        p_move=config.p_move, distance_reward_scale=config.distance_reward_scale))


def read_config(run_dir: str) -> TrainConfig:
    """The resolved ``TrainConfig`` a run saved in ``run_dir/config.json``."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path) and is_sweep_dir(run_dir):
        dirs = [v["dir"] for v in read_sweep(run_dir)["variants"]]
        raise FileNotFoundError(f"{run_dir} is a sweep, not a run directory: its variants' run directories are "
                                f"{dirs} (listed in its sweep.json)")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} does not exist: {run_dir} is not a run directory")
    with open(path) as fh:
        saved = json.load(fh)
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(saved) - known)
    if unknown:
        raise ValueError(f"{path} has fields this version does not know: {unknown}")
    return TrainConfig(**saved)


@dataclasses.dataclass(frozen=True)
class LoadedRun:
    """A trained run, restored: what evaluation and the analysis notebooks start from.

    ``runner`` is the whole training state at checkpoint ``update`` (with a leading seed axis when
    the run trained several seeds); ``params(i)`` gives seed i's network parameters.
    """

    run_dir: str
    config: TrainConfig
    env: AVNavEnv
    env_params: Any
    policy: ActorCritic
    trainer: Any
    runner: Any
    update: int

    @property
    def seeds(self) -> list[int]:
        return list(range(self.config.seed, self.config.seed + self.config.num_seeds))

    def params(self, seed_index: int = 0):
        p = self.runner.train_state.params
        return p if self.config.num_seeds == 1 else jax.tree_util.tree_map(lambda x: x[seed_index], p)


def load_run(run_dir: str, update: int | None = None) -> LoadedRun:
    """Restore the checkpoint ``update`` (default: the newest) of the run in ``run_dir``."""
    config = read_config(run_dir)
    env, env_params, policy, ppo, _ = build(config)
    trainer = make_train(ppo, env, env_params, policy)
    init = trainer.init if config.num_seeds == 1 else jax.vmap(trainer.init)
    key = jax.random.PRNGKey(config.seed)
    if config.num_seeds > 1:
        key = jax.vmap(jax.random.PRNGKey)(jnp.arange(config.seed, config.seed + config.num_seeds))
    like = jax.eval_shape(init, key)
    ckpt = Checkpointer(run_dir, keep=config.keep_checkpoints)
    try:
        update = ckpt.latest() if update is None else int(update)
        runner = ckpt.restore(like, update)
    finally:
        ckpt.close()
    return LoadedRun(run_dir, config, env, env_params, policy, trainer, runner, int(update))


def parse_args(argv=None) -> TrainConfig:
    ap = argparse.ArgumentParser(prog="python -m fsaavn_jax.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(TrainConfig):
        flags = ["--" + f.name.replace("_", "-"), *f.metadata.get("aliases", ())]
        kind = f.type if isinstance(f.type, type) else str(f.type)
        if f.metadata.get("repeat"):
            ap.add_argument(*flags, action="append", default=[], metavar=f.metadata.get("metavar"),
                            help=f.metadata["help"] + " (repeatable)")
            continue
        if f.default is False or f.default is True:
            ap.add_argument(*flags, action=argparse.BooleanOptionalAction, default=f.default, help=f.metadata["help"])
            continue
        caster = int if "int" in str(kind) else float if "float" in str(kind) else str
        ap.add_argument(*flags, type=caster, default=f.default, choices=f.metadata.get("choices"),
                        help=f.metadata["help"] + (f" (default: {f.default})" if f.default is not None else ""))
    config = TrainConfig(**vars(ap.parse_args(argv)))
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


def _open_metrics(path: str, keep_through: int):
    """metrics.csv for appending; on resume, rows after the restored update are dropped (they are
    recomputed, identically, by the resumed run)."""
    rows = []
    if keep_through > 0 and os.path.exists(path):
        with open(path, newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if int(r["update"]) <= keep_through]
    fh = open(path, "w", newline="")
    writer = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
    writer.writeheader()
    writer.writerows(rows)
    return fh, writer


@dataclasses.dataclass(frozen=True)
class _Variant:
    """One run directory that the program writes: the run itself, or one variant of a sweep."""

    config: TrainConfig  # resolved, with the variant's values
    run_dir: str
    label: str  # the variant's directory name in a sweep; "" for a plain run


def _write_config(run_dir: str, config: TrainConfig) -> None:
    os.makedirs(run_dir, exist_ok=True)
    with open(os.path.join(run_dir, "config.json"), "w") as fh:
        json.dump(dataclasses.asdict(config), fh, indent=2)


def _prepare(config: TrainConfig) -> tuple[str, list[_Variant], tuple[str, ...]]:
    """(the run directory, the run directories it trains, the swept fields) of a new or resumed run.

    A new run's config.json (a sweep's sweep.json and its variants' config.json) is written here.
    """
    if config.resume:
        if config.sweep:
            raise ValueError("--sweep cannot be combined with --resume: a resumed sweep keeps the grid of its sweep.json")
        # The saved config rules; only the run's length may be extended.
        longer = {"num_updates": config.num_updates} if config.num_updates else {}
        saved = lambda d: dataclasses.replace(read_config(d), **longer, resume=d)  # noqa: E731
        if not is_sweep_dir(config.resume):
            return config.resume, [_Variant(saved(config.resume), config.resume, "")], ()
        spec = read_sweep(config.resume)
        variants = [_Variant(saved(os.path.join(config.resume, v["dir"])), os.path.join(config.resume, v["dir"]),
                             v["dir"]) for v in spec["variants"]]
        return config.resume, variants, tuple(spec["grid"])
    config = resolve(config)
    grid = parse_sweep(config.sweep, CONFIG_FIELDS)
    root = os.path.join(config.out, config.name)
    if os.path.exists(os.path.join(root, "checkpoints")) or is_sweep_dir(root):
        raise FileExistsError(f"{root} already holds a run; use --resume {root} or another --name")
    if not grid:
        _write_config(root, config)
        return root, [_Variant(config, root, "")], ()
    if "distance_reward_scale" in grid and config.reward != "soundspaces":
        raise ValueError(f"--sweep distance_reward_scale: the {config.reward} reward does not use it "
                         "(--reward soundspaces does)")
    variants = []
    for values in grid_variants(grid):
        label = variant_dir_name(values)
        variants.append(_Variant(dataclasses.replace(config, sweep=(), out=root, name=label, **values),
                                 os.path.join(root, label), label))
        _write_config(variants[-1].run_dir, variants[-1].config)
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


def _common_checkpoint(ckpts: list[Checkpointer], variants: list[_Variant]) -> int:
    """The newest update that every variant has a checkpoint of (a run stopped between the saves of
    two variants resumes from the one before)."""
    have = []
    for ckpt, v in zip(ckpts, variants):
        if not ckpt.updates():
            raise FileNotFoundError(f"no checkpoint under {ckpt.directory}")
        have.append(set(ckpt.updates()))
    common = set.intersection(*have)
    if not common:
        raise FileNotFoundError(f"no update has a checkpoint in every variant of {os.path.dirname(variants[0].run_dir)}: "
                                + "; ".join(f"{v.label}: {sorted(h)}" for v, h in zip(variants, have)))
    return max(common)


class _RunLog:
    """metrics.csv and the TensorBoard runs (one per seed) of one run directory."""

    def __init__(self, run_dir: str, seeds: list[int], done_updates: int, steps_per_update: int):
        self.csv_path = os.path.join(run_dir, "metrics.csv")
        self._fh, self._writer = _open_metrics(self.csv_path, done_updates)
        # purge_step drops events a previous attempt logged after the restored checkpoint.
        self._tb = {seed: SummaryWriter(os.path.join(run_dir, "tb", f"seed{seed}"),
                                        purge_step=done_updates * steps_per_update or None) for seed in seeds}

    def write(self, row: dict) -> None:
        self._writer.writerow(row)
        tb = self._tb[row["seed"]]
        for name in CSV_FIELDS[4:]:
            group = "metrics" if name in METRIC_NAMES or name == "episodes" else "train"
            if np.isfinite(row[name]):
                tb.add_scalar(f"{group}/{name}", row[name], row["env_steps"])
        tb.flush()

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()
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


def run(config: TrainConfig) -> str:
    """Train (or resume) a run, a multi-seed run or a sweep; returns the run directory (a sweep's root).

    All three are one compiled program and one host loop: the program trains ``members.size``
    members (variants x seeds), and ``Members`` maps its state to each run directory's own.
    """
    root, variants, swept = _prepare(config)
    _check_variants_agree(variants, swept)
    config = variants[0].config  # every field the variants share
    sweep = bool(swept)
    env, env_params, where = build_env(config)
    seeds = list(range(config.seed, config.seed + config.num_seeds))
    program, members, start = _program(config, variants, env, env_params)
    if sweep:
        print(f"sweep {root}: {len(variants)} variants ({'; '.join(v.label for v in variants)}) x {len(seeds)} "
              f"seed(s) = {members.size} members in one program")
    print(f"run {root}: {program.policy.config.name}, {config.num_envs} envs x {config.num_steps} steps x "
          f"{config.num_updates} updates, on {where}")

    ckpts = [Checkpointer(v.run_dir, keep=config.keep_checkpoints) for v in variants]
    if config.resume:
        update = _common_checkpoint(ckpts, variants)
        for ck, v in zip(ckpts, variants):
            dropped = ck.drop_after(update)  # recomputed (identically) from the common update
            if dropped:
                print(f"{v.run_dir}: dropped the checkpoints of updates {dropped}, after the newest common one")
        states = [ck.restore(start(v, abstract=True), update) for ck, v in zip(ckpts, variants)]
    else:
        states = [start(v) for v in variants]
    runner = members.join(states)
    done_updates = int(np.asarray(runner.update).ravel()[0])
    if config.resume:
        print(f"resumed from the checkpoint of update {done_updates}" + (" of every variant" if sweep else ""))
    if members.size == 1:
        chunk = program.chunk
    else:  # one program trains every member: vmap over the leading member axis of the runner state
        chunk = jax.jit(lambda r, k: jax.vmap(lambda one: program.chunk(one, k))(r), static_argnums=1)
    if jax.device_count() > 1:
        if members.size == 1 and config.num_envs % jax.device_count() == 0:
            runner = shard_runner(runner)
            print(f"data parallel: {config.num_envs} environments over {jax.device_count()} devices")
        else:
            print(f"note: using one of {jax.device_count()} devices ({config.num_envs} environments, "
                  f"{members.size} members: data parallelism needs one member and envs that split evenly)")
    t0 = time.perf_counter()
    print("compiling the training program...", end=" ", flush=True)
    chunk.lower(runner, min(config.updates_per_chunk, config.num_updates)).compile()
    print(f"{time.perf_counter() - t0:.1f} s")

    def save(update: int, state) -> None:
        """A checkpoint of ``update`` in every run directory, each of its own part of ``state``."""
        for ckpt, part in zip(ckpts, members.split(state)):
            ckpt.save(update, part)

    def who(m: int) -> str:
        v, s = members.variant_seed(m)
        return f"{variants[v].label} seed {seeds[s]}" if sweep else f"seed {seeds[s]}"

    saved_where = f"the checkpoints/ of every variant under {root}" if sweep else ckpts[0].directory
    steps_per_update = config.num_envs * config.num_steps
    steps_per_member_update = members.size * steps_per_update  # the bar counts every member's steps
    logs = [_RunLog(v.run_dir, seeds, done_updates, steps_per_update) for v in variants]
    bar = tqdm(total=config.num_updates * steps_per_member_update, initial=done_updates * steps_per_member_update,
               unit="step", unit_scale=True, desc="train", file=sys.stdout, mininterval=1.0)
    t_start = time.perf_counter()
    try:
        while done_updates < config.num_updates:
            to_ckpt = config.checkpoint_every - done_updates % config.checkpoint_every
            k = min(config.updates_per_chunk, config.num_updates - done_updates, to_ckpt)
            t0 = time.perf_counter()
            new_runner, metrics = chunk(runner, k)
            metrics = jax.device_get(metrics)
            dt = time.perf_counter() - t0
            per_member = [chunk_summary(members.member(metrics, m)) for m in range(members.size)]
            bad = [m for m, (losses, _) in enumerate(per_member) if not np.isfinite(losses["total_loss"])]
            if bad:
                save(done_updates, runner)  # the last good state
                raise FloatingPointError(
                    f"non-finite loss ({', '.join(who(m) for m in bad)}) in updates {done_updates + 1}.."
                    f"{done_updates + k}; stopped. The last good state is the checkpoint of update {done_updates} "
                    f"in {saved_where}"
                )
            runner, done_updates = new_runner, done_updates + k
            for m, (losses, paper) in enumerate(per_member):
                v, s = members.variant_seed(m)
                logs[v].write({
                    "seed": seeds[s], "update": done_updates, "env_steps": done_updates * steps_per_update,
                    "wall_s": round(time.perf_counter() - t_start, 3),
                    # the whole program's rate: all members (seeds and variants) together
                    "steps_per_s": round(k * steps_per_member_update / dt, 1),
                    "episodes": paper["episodes"], **{m_: paper.get(m_, float("nan")) for m_ in METRIC_NAMES},
                    **{f: losses[f] for f in CSV_FIELDS if f in losses},
                })
            for log in logs:
                log.flush()
            if done_updates % config.checkpoint_every == 0 or done_updates == config.num_updates:
                save(done_updates, runner)
            bar.update(k * steps_per_member_update)
            mean = lambda m: np.mean([p.get(m, np.nan) for _, p in per_member])  # noqa: E731
            bar.set_postfix(ret=f"{mean('R_mean'):.2f}", SRT=f"{mean('SRT'):.2f}", refresh=False)
    except KeyboardInterrupt:
        bar.close()
        save(done_updates, runner)
        print(f"\ninterrupted: saved the checkpoint of update {done_updates}"
              f"{' of every variant' if sweep else ''}; continue with --resume {root}")
        raise SystemExit(130)
    finally:
        for log in logs:
            log.close()
        for ckpt in ckpts:
            ckpt.close()
    bar.close()
    where_metrics = f"each variant's metrics.csv under {root}" if sweep else logs[0].csv_path
    print(f"done: {done_updates} updates in {time.perf_counter() - t_start:.0f} s; metrics in {where_metrics}")
    return root


def main(argv=None):
    run(parse_args(argv))


if __name__ == "__main__":
    main()
