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
import dataclasses
import math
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

from fsaavn_jax import agents, config_check
from fsaavn_jax.agents import AGENTS
from fsaavn_jax.checkpoint import CheckpointError, Checkpointer
from fsaavn_jax.cli_errors import ErrorParser, UsageError, run_cli
from fsaavn_jax.memory import check_memory, estimate
from fsaavn_jax.run_files import MetricsLog, read_json, write_json
from fsaavn_jax.signals import Interrupted, StopSignals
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


# The distance-difference rewards and their default scale per metre gained: Table 4 gives 1.0;
# CMHM trains with 0.25 (its train config's distance reward scale; agents.py owns both values).
# Both are EnvConfig's "soundspaces" form.
REWARD_SCALES = {"soundspaces": agents.DISTANCE_REWARD_SCALE["fsaavn"], "cmhm": agents.DISTANCE_REWARD_SCALE["cmhm"]}


def _field(default, help: str, **kw):
    return dataclasses.field(default=default, metadata={"help": help, **kw})


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run. ``None`` means "the preset decides"."""

    preset: str = _field("paper", "paper (Table 4), smoke (about a minute on a CPU), tiny (learns in minutes)",
                         choices=("paper", "smoke", "tiny"))
    agent: str = _field("fsaavn", "what to train (agents.py): fsaavn (the paper's step-level actor-critic of --fusion "
                        "and --encoder), avwan (AV-WaN: maps, waypoint actions, 0.25 distance reward) or cmhm (CMHM: "
                        "audio autoencoder, waypoint actions, 0.25 distance reward); docs/baselines.md",
                        choices=AGENTS)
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
    fusion: str | None = _field(None, "audio-visual fusion (models.fusion.FUSIONS; docs/fusion.md): fsa (Eq. 1, "
                                "literal), concat (SoundSpaces), emul, em, fsa2/fsa4/fsa8 (2/4/8 tokens), fsa-cat "
                                "((+) as concat); default: fsa with the cnn encoders, concat with a ViT or capsule "
                                "encoder (the paper's Table 3 compares the encoders under Concat)",
                                choices=FUSIONS)
    encoder: str = _field("cnn", "encoders: cnn, vit-v, vit, capsule-v, capsule",
                          choices=("cnn", "vit-v", "vit", "capsule-v", "capsule"))
    modality: str = _field("depth", "visual input: depth, rgb, rgbd, blind", choices=("depth", "rgb", "rgbd", "blind"))
    hearing: str = _field("binaural", "audio input: binaural, or deaf (the spectrogram is all zeros: the vision-only "
                          "control of docs/results.md)", choices=("binaural", "deaf"))
    audio: str = _field("render", "audio source of procedural scenes: render (the spectrogram rendered at every "
                        "step) or table (precomputed tables, built once and cached: faster steps, "
                        "N^2 x 36 kB per scene and sound at 44.1 kHz in uint8; docs/audio.md)", choices=("render", "table"))
    table_dtype: str = _field("uint8", "storage of --audio table: uint8 (error <= scale/2 + max/2048, 1 byte a value) "
                              "or float16 (error <= max/2048, 2 bytes) or float32 (exact, 4 bytes)",
                              choices=("uint8", "float16", "float32"))
    reward: str = _field("soundspaces", "reward: soundspaces (distance-difference shaping, Table 4: 1.0 per metre), "
                         "cmhm (the same form at CMHM's 0.25 per metre) or paper (section 4: +0.25 per "
                         "approaching step; exploitable by turning in place, docs/training.md)",
                         choices=("soundspaces", "cmhm", "paper"))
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
    vit_weights: str | None = _field(None, "local ViT-Ti/16 224px .npz (vit_jax naming, never downloaded) that "
                                     "initialises every ViT encoder: the visual one of --encoder vit-v, both of "
                                     "--encoder vit (the paper's pretrained ViT rows); default: trained from scratch")
    hidden_size: int | None = _field(None, "GRU and encoder width (paper: 512)")
    p_move: float = _field(0.3, "probability that the target moves after a non-STOP action")
    distance_reward_scale: float | None = _field(None, "reward per metre of geodesic distance gained (the soundspaces "
                                                 "and cmhm rewards; unused by the paper reward); default: 1.0 "
                                                 "soundspaces, 0.25 cmhm")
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
    if values["agent"] in agents.WAYPOINT_AGENTS and values["distance_reward_scale"] is None:
        values["distance_reward_scale"] = agents.DISTANCE_REWARD_SCALE[values["agent"]]  # their train yamls' 0.25
    for k, v in fill.items():
        if values[k] is None:
            values[k] = v
    if values["fusion"] is None:
        values["fusion"] = "fsa" if values["encoder"] == "cnn" else "concat"
    if values["distance_reward_scale"] is None:
        values["distance_reward_scale"] = REWARD_SCALES.get(values["reward"], REWARD_SCALES["soundspaces"])
    if values["total_steps"] is not None and values["num_envs"] > 0 and values["num_steps"] > 0:  # else refused
        values["num_updates"] = max(1, math.ceil(values["total_steps"] / (values["num_envs"] * values["num_steps"])))
    if values["name"] is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        what = values["fusion"] if values["agent"] == "fsaavn" else values["agent"]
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
    episodes = None  # a dataset's episodes (SoundSpaces); other sources draw their starts uniformly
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
        if config.audio == "table":  # --scenes auto found data: config_check could not know
            raise UsageError("--audio table applies to procedural scenes; SoundSpaces data is served from its own "
                             "tables (use --audio render, the default, or --scenes procedural)")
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
        total = sum(a.total_pairs for a in report.audio.values())
        if total and missing == total:  # every sound would be silence: nothing to navigate by
            raise ValueError(f"{data_dir}: all {total} RIR pairs of the {config.env} {scene_split} scenes are missing "
                             "(binaural_rirs/ holds none of them; see docs/soundspaces.md)")
        for name, a in report.audio.items():
            if a.total_pairs and a.missing_pairs == a.total_pairs:
                print(f"warning: {data_dir}: scene {name} has none of its {a.total_pairs} RIR pairs (silent there)",
                      file=sys.stderr)
        # Resets play the split's own episodes (SoundSpaces' starts, goals and sounds), not uniform draws.
        episodes = report.episode_table
        where = (f"{int(bank.scene_mask.sum())} SoundSpaces {config.env} {scene_split} scenes from {data_dir}, "
                 f"{audio.num_sounds} sound(s), {episodes.num_episodes} dataset episodes; RIR pairs missing "
                 f"(masked): {missing}")
    else:
        if config.scenes == "auto":
            print(f"fsaavn_jax: no SoundSpaces data (--data-dir or $SOUNDSPACES_DATA); using the procedural "
                  f"{config.env} scenes", file=sys.stderr)
        procedural = load_procedural(config.env, scene_split, image_size=config.image_size,
                                     num_scenes=config.num_scenes, progress=True)
        scenes = [p.scene for p in procedural]
        bank = SceneBank.stack(scenes)
        if config.audio == "table":  # issue 14: precomputed spectrograms (audio/procedural_table.py)
            from fsaavn_jax.audio.procedural_table import procedural_host_table

            audio = procedural_host_table(procedural, bank, config.split, sound_subset, progress=True,
                                          dtype=getattr(config, "table_dtype", "uint8"))
        else:
            audio = procedural_tap_bank(procedural, bank, config.split, sound_subset)
        where = (f"{int(bank.scene_mask.sum())} procedural {config.env} {scene_split} scenes, "
                 f"{audio.num_sounds} {config.split}/{sound_subset} sound(s), "
                 f"{'precomputed (table)' if config.audio == 'table' else 'rendered'} binaural audio")
    if config.hearing == "deaf":
        where += "; deaf: the agent's spectrogram is all zeros"
    # "cmhm" is the soundspaces form at its own scale (resolve filled distance_reward_scale in).
    form = "paper" if config.reward == "paper" else "soundspaces"
    env = AVNavEnv(bank, EnvConfig(modality=config.modality, reward=form, hearing=config.hearing))
    env_params = env.default_params.replace(max_steps=config.max_episode_steps, p_move=config.p_move,
                                            distance_reward_scale=config.distance_reward_scale, audio=audio,
                                            episodes=episodes)
    env, env_params = agents.wrap_env(config.agent, config.env, env, env_params)  # a waypoint agent's wrapper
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
    (a sweep's switch: ``fusion="switch", fusions=(...)``); a waypoint agent's own network (agents.py)."""
    if config.agent != "fsaavn":
        return agents.make_network(config.agent, env, config.hidden_size)
    kw = dict(fusion=config.fusion, encoder=config.encoder, hidden_size=config.hidden_size,
              vit_weights=config.vit_weights)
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
    """The resolved ``TrainConfig`` a run saved in ``run_dir/config.json``.

    Raises ``FileNotFoundError`` when there is none (naming the sweep's variants for a sweep's
    root) and ``RunFileError`` naming the file when it is not JSON, has unknown fields, or holds
    a value of the wrong type or out of range (``config_check``).
    """
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path) and is_sweep_dir(run_dir):
        dirs = [v["dir"] for v in read_sweep(run_dir)["variants"]]
        raise FileNotFoundError(f"{run_dir} is a sweep, not a run directory: its variants' run directories are "
                                f"{dirs} (listed in its sweep.json)")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} does not exist: {run_dir} is not a run directory")
    return config_check.as_config(TrainConfig, read_json(path, "run config"), path)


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
    """Restore the checkpoint ``update`` (default: the newest) of the run in ``run_dir``.

    Raises ``CheckpointError`` naming the run when it has no checkpoint (or not that one), or the
    checkpoint's directory when it does not restore; nothing is created in ``run_dir``.
    """
    config = read_config(run_dir)
    ckpt = Checkpointer(run_dir, keep=config.keep_checkpoints, create=False)
    try:
        if not ckpt.updates():
            raise CheckpointError(f"{run_dir} has no checkpoint yet (no complete one under {ckpt.directory})")
        update = ckpt.latest() if update is None else int(update)
        if update not in ckpt.updates():
            raise CheckpointError(f"{run_dir} has no checkpoint of update {update} (it has {ckpt.updates()})")
        env, env_params, policy, ppo, _ = build(config)
        trainer = make_train(ppo, env, env_params, policy)
        init = trainer.init if config.num_seeds == 1 else jax.vmap(trainer.init)
        key = jax.random.PRNGKey(config.seed)
        if config.num_seeds > 1:
            key = jax.vmap(jax.random.PRNGKey)(jnp.arange(config.seed, config.seed + config.num_seeds))
        like = jax.eval_shape(init, key)
        runner = ckpt.restore(like, update)
    finally:
        ckpt.close()
    return LoadedRun(run_dir, config, env, env_params, policy, trainer, runner, int(update))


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
        if f.default is False or f.default is True:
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


def _train(config: TrainConfig, signals: StopSignals, memory_check: bool) -> str:
    root, variants, swept = _prepare(config)
    _check_variants_agree(variants, swept)
    config = variants[0].config  # every field the variants share
    sweep = bool(swept)
    seeds = list(range(config.seed, config.seed + config.num_seeds))
    ckpts: list[Checkpointer] = []
    logs: list[_RunLog] = []
    runner = None  # the state of the last completed update, once there is one
    done_updates = start_update = 0
    saved_where = root

    def save(update: int, state) -> None:
        """A checkpoint of ``update`` in every run directory, each of its own part of ``state``."""
        for ckpt, part in zip(ckpts, members.split(state)):
            ckpt.save(update, part)

    bar = None
    try:
        env, env_params, where = build_env(config)
        program, members, start = _program(config, variants, env, env_params)
        like = [start(v, abstract=True) for v in variants]  # shapes only: nothing allocated yet
        if memory_check:
            joined = jax.eval_shape(members.join, like) if members.size > 1 else like[0]
            est = estimate(joined, config.num_steps, config.num_minibatches)
            scale = "--num-envs / --num-steps / --image-size" + (" / --num-seeds" if members.size > 1 else "")
            check_memory(est, f"{scale} ({config.num_envs} x {config.num_steps}, {config.image_size} px, "
                              f"{members.size} member(s))")
            print(f"memory estimate: {est.describe()}")
        if sweep:
            print(f"sweep {root}: {len(variants)} variants ({'; '.join(v.label for v in variants)}) x {len(seeds)} "
                  f"seed(s) = {members.size} members in one program")
        print(f"run {root}: {program.policy.config.name}, {config.num_envs} envs x {config.num_steps} steps x "
              f"{config.num_updates} updates, on {where}")

        # orbax starts a background thread when a manager is made; a signal in the middle of that would
        # leave a manager the finally below cannot close (its thread then dies noisily at exit).
        with signals.deferred():
            ckpts.extend(Checkpointer(v.run_dir, keep=config.keep_checkpoints) for v in variants)
        saved_where = f"the checkpoints/ of every variant under {root}" if sweep else ckpts[0].directory
        states = None
        if config.resume:
            start_update, states = _restore(ckpts, variants, like)
            if states is None:
                print(f"{root} has no complete checkpoint" + (" common to every variant" if sweep else "")
                      + ": starting from update 0 with its saved config")
        if start_update > config.num_updates:
            raise UsageError(f"--num-updates {config.num_updates} is below the {start_update} updates {root} has done "
                             "(its newest checkpoint); give at least that to continue it")
        runner = members.join(states if states is not None else [start(v) for v in variants])
        done_updates = start_update = int(np.asarray(runner.update).ravel()[0])
        if config.resume and states is not None:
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

        def who(m: int) -> str:
            v, s = members.variant_seed(m)
            return f"{variants[v].label} seed {seeds[s]}" if sweep else f"seed {seeds[s]}"

        steps_per_update = config.num_envs * config.num_steps
        steps_per_member_update = members.size * steps_per_update  # the bar counts every member's steps
        with signals.deferred():  # metrics.csv is repaired and rewritten atomically; let that finish
            logs.extend(_RunLog(v.run_dir, seeds, done_updates, steps_per_update) for v in variants)
        bar = tqdm(total=config.num_updates * steps_per_member_update, initial=done_updates * steps_per_member_update,
                   unit="step", unit_scale=True, desc="train", file=sys.stdout, mininterval=1.0)
        t_start = time.perf_counter()
        while done_updates < config.num_updates:
            to_ckpt = config.checkpoint_every - done_updates % config.checkpoint_every
            k = min(config.updates_per_chunk, config.num_updates - done_updates, to_ckpt)
            t0 = time.perf_counter()
            new_runner, metrics = chunk(runner, k)
            metrics = jax.device_get(metrics)
            dt = time.perf_counter() - t0
            # From here to the end of the checkpoint's save a signal waits (StopSignals.deferred):
            # the state, metrics.csv and the checkpoints move on together.
            with signals.deferred():
                per_member = [chunk_summary(members.member(metrics, m)) for m in range(members.size)]
                bad = [m for m, (losses, _) in enumerate(per_member) if not np.isfinite(losses["total_loss"])]
                if bad:
                    save(done_updates, runner)  # the last good state
                    raise FloatingPointError(
                        f"non-finite loss ({', '.join(who(m) for m in bad)}) in updates {done_updates + 1}.."
                        f"{done_updates + k}; stopped. The last good state is the checkpoint of update "
                        f"{done_updates} in {saved_where}"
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
                    log.flush()  # on disk before the checkpoint: metrics.csv never lags the checkpoints
                if done_updates % config.checkpoint_every == 0 or done_updates == config.num_updates:
                    save(done_updates, runner)
            bar.update(k * steps_per_member_update)
            mean = lambda m: np.mean([p.get(m, np.nan) for _, p in per_member])  # noqa: E731
            bar.set_postfix(ret=f"{mean('R_mean'):.2f}", SRT=f"{mean('SRT'):.2f}", refresh=False)
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM (signals.Interrupted)
        if bar is not None:
            bar.close()
        status = e.exit_status if isinstance(e, Interrupted) else 130
        what = f"interrupted ({e.name})" if isinstance(e, Interrupted) else "interrupted"
        if runner is not None and done_updates > start_update and ckpts:
            with signals.deferred(raise_pending=False):  # a second signal does not cut the save short
                save(done_updates, runner)
            print(f"\n{what}: saved the checkpoint of update {done_updates}"
                  f"{' of every variant' if sweep else ''}; continue with --resume {root}", flush=True)
        elif start_update:
            print(f"\n{what} before update {start_update + 1}: the checkpoint of update {start_update} is kept; "
                  f"continue with --resume {root}", flush=True)
        else:
            print(f"\n{what} before the first update: nothing to save; start it again with --resume {root}",
                  flush=True)
        raise SystemExit(status)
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
    """The command line (``python -m fsaavn_jax.train --help``); errors are one line (see
    ``cli_errors.run_cli``) unless ``--debug``."""
    def train(args):
        run(parse_args(args), memory_check="--no-memory-check" not in args)

    run_cli(train, argv)


if __name__ == "__main__":
    main()
