"""The library's run API: a training run's config, what it trains on, and a trained run restored.

What ``python -m fsaavn_jax.train`` (its host loop, ``train.py``), ``fsaavn_jax.evaluate``,
``analysis/``, the notebooks and ``experiments/`` share about a run, without the host loop:

* ``TrainConfig``: one run, every field a flag of ``python -m fsaavn_jax.train``; ``PRESETS`` and
  ``resolve`` fill the fields a preset decides. The PPO fields (their defaults and help) are
  ``ppo.PPOConfig``'s, and each choice list is its owner's: ``agents.AGENTS``, ``scenes.sets.ENVS``,
  ``audio.sounds.SPLITS``, ``models.fusion.FUSIONS``, ``models.policy.ENCODERS``,
  ``envs.avnav.MODALITIES`` and ``HEARINGS``, ``audio.spectrogram_table.DTYPES``.
* ``build_env`` (the scenes, sounds and audio of a scene split), ``make_policy``, ``ppo_config``,
  ``hyperparams``, ``build``: what a resolved config trains on and with.
* ``read_config`` (a run directory's config.json, checked), ``load_run`` and ``LoadedRun``: a
  trained run restored from its checkpoint, for evaluation and analysis.

The files of a run directory are ``run_files.py``'s; its checkpoints ``checkpoint.py``'s.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from typing import Any

import jax
import jax.numpy as jnp

from fsaavn_jax import agents, config_check
from fsaavn_jax.agents import AGENTS
from fsaavn_jax.audio.sounds import SPLITS as SOUND_SPLITS
from fsaavn_jax.audio.spectrogram_table import DTYPES as TABLE_DTYPES
from fsaavn_jax.checkpoint import CheckpointError, Checkpointer
from fsaavn_jax.data import load as load_data
from fsaavn_jax.envs import AVNavEnv, EnvConfig, EnvParams
from fsaavn_jax.envs.avnav import HEARINGS, MODALITIES
from fsaavn_jax.models.fusion import FUSIONS
from fsaavn_jax.models.policy import ENCODERS, ActorCritic
from fsaavn_jax.models.precision import PRECISIONS
from fsaavn_jax.ppo import FLAGS as PPO_FLAGS
from fsaavn_jax.ppo import Hyperparams, PPOConfig, make_train, policy_config_for
from fsaavn_jax.run_files import read_json
from fsaavn_jax.scenes.sets import ENVS
from fsaavn_jax.sweep import FLOAT_FIELDS, is_sweep_dir, parse_sweep, read_sweep


# The distance-difference rewards and their default scale per metre gained: Table 4 gives 1.0;
# CMHM trains with 0.25 (its train config's distance reward scale; agents.py owns both values).
# Both are EnvConfig's "soundspaces" form.
REWARD_SCALES = {"soundspaces": agents.DISTANCE_REWARD_SCALE["fsaavn"], "cmhm": agents.DISTANCE_REWARD_SCALE["cmhm"]}
REWARDS = (*REWARD_SCALES, "paper")  # --reward: the two scales of the soundspaces form, and the paper's
SCENE_SOURCES = ("auto", "soundspaces", "procedural", "builtin")  # --scenes (build_env)
AUDIO_SOURCES = ("render", "table")  # --audio of procedural scenes (build_env)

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


def _field(default, help: str, **kw):
    return dataclasses.field(default=default, metadata={"help": help, **kw})


_PPO_FIELDS = {f.name: f for f in dataclasses.fields(PPOConfig)}
_ENV_DEFAULTS = {f.name: f.default for f in dataclasses.fields(EnvParams)}  # p_move's default is the env's


def _ppo_flag(name: str):
    """The flag of ``PPOConfig``'s field ``name``: its help, and its default (``None`` where the
    preset decides)."""
    f = _PPO_FIELDS[name]
    return _field(None if f.metadata["preset"] else f.default, f.metadata["help"])


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run. ``None`` means "the preset decides"."""

    preset: str = _field("paper", "paper (Table 4), smoke (about a minute on a CPU), tiny (learns in minutes)",
                         choices=tuple(PRESETS))
    agent: str = _field("fsaavn", "what to train (agents.py): fsaavn (the paper's step-level actor-critic of --fusion "
                        "and --encoder), avwan (AV-WaN: maps, waypoint actions, 0.25 distance reward) or cmhm (CMHM: "
                        "audio autoencoder, waypoint actions, 0.25 distance reward); docs/baselines.md",
                        choices=AGENTS)
    gm_pool: int = _field(1, "a waypoint agent's geometric map as its policy sees it: the 0.1 m cells (1, AV-WaN's) "
                          "or their 2 x 2 means (2: 0.2 m cells over the same 20 m, 100 x 100 on Replica, the cpu "
                          "protocol's reduction; docs/baselines.md); the planner keeps the 0.1 m map")
    env: str = _field("replica", "scene family: replica (0.5 m grid, 44.1 kHz) or mp3d (1 m grid, 16 kHz)",
                      choices=ENVS)
    scenes: str = _field("auto", "scene source: auto (SoundSpaces data when --data-dir or $SOUNDSPACES_DATA holds "
                         "it, else procedural), soundspaces, procedural, or builtin (the small text maps)",
                         choices=SCENE_SOURCES)
    data_dir: str | None = _field(None, "SoundSpaces data root (holding metadata/, binaural_rirs/, ...) for --scenes "
                                  "soundspaces or auto (default: $SOUNDSPACES_DATA)")
    num_scenes: int | None = _field(None, "use only the first N training scenes (default: the whole split)")
    split: str = _field("telephone", "sound split (paper section 5): telephone (one sound everywhere), heard (all "
                        "102 sounds in train, val and test) or unheard (disjoint 73/11/18 train/val/test sounds)",
                        choices=SOUND_SPLITS)
    fusion: str | None = _field(None, "audio-visual fusion (models.fusion.FUSIONS; docs/fusion.md): fsa (Eq. 1, "
                                "literal), concat (SoundSpaces), emul, em, fsa2/fsa4/fsa8 (2/4/8 tokens), fsa-cat "
                                "((+) as concat); default: fsa with the cnn encoders, concat with a ViT or capsule "
                                "encoder (the paper's Table 3 compares the encoders under Concat)",
                                choices=FUSIONS)
    encoder: str = _field("cnn", f"encoders: {', '.join(ENCODERS)}", choices=ENCODERS)
    modality: str = _field("depth", f"visual input: {', '.join(MODALITIES)}", choices=MODALITIES)
    hearing: str = _field("binaural", "audio input: binaural, or deaf (the spectrogram is all zeros: the vision-only "
                          "control of docs/results.md)", choices=HEARINGS)
    audio: str = _field("render", "audio source of procedural scenes: render (the spectrogram rendered at every "
                        "step) or table (precomputed tables, built once and cached: faster steps, "
                        "N^2 x 36 kB per scene and sound at 44.1 kHz in uint8; docs/audio.md)", choices=AUDIO_SOURCES)
    table_dtype: str = _field("uint8", "storage of --audio table: uint8 (error <= scale/2 + max/2048, 1 byte a value) "
                              "or float16 (error <= max/2048, 2 bytes) or float32 (exact, 4 bytes)",
                              choices=TABLE_DTYPES)
    reward: str = _field("soundspaces", "reward: soundspaces (distance-difference shaping, Table 4: 1.0 per metre), "
                         "cmhm (the same form at CMHM's 0.25 per metre) or paper (section 4: +0.25 per "
                         "approaching step; exploitable by turning in place, docs/training.md)",
                         choices=REWARDS)
    # The PPO fields: default and help are ppo.PPOConfig's (total_steps is not one).
    num_envs: int | None = _ppo_flag("num_envs")
    num_steps: int | None = _ppo_flag("num_steps")
    num_updates: int | None = _ppo_flag("num_updates")
    total_steps: int | None = _field(None, "env steps in total; overrides num_updates when given")
    update_epochs: int = _ppo_flag("update_epochs")
    num_minibatches: int = _ppo_flag("num_minibatches")
    lr: float | None = _ppo_flag("lr")
    ent_coef: float = _ppo_flag("ent_coef")
    clip_eps: float = _ppo_flag("clip_eps")
    vf_coef: float = _ppo_flag("vf_coef")
    max_grad_norm: float = _ppo_flag("max_grad_norm")
    gamma: float = _ppo_flag("gamma")
    gae_lambda: float = _ppo_flag("gae_lambda")
    anneal_lr: bool | None = _ppo_flag("anneal_lr")
    anneal_clip: bool | None = _ppo_flag("anneal_clip")
    encoder_chunk: int = _ppo_flag("encoder_chunk")
    image_size: int | None = _field(None, "side of the egocentric views (paper: 128)")
    vit_weights: str | None = _field(None, "local ViT-Ti/16 224px .npz (vit_jax naming, never downloaded) that "
                                     "initialises every ViT encoder: the visual one of --encoder vit-v, both of "
                                     "--encoder vit (the paper's pretrained ViT rows); default: trained from scratch")
    capsule_size: int = _field(128, "side the capsule encoders resize their inputs to (paper: 128, its view size; "
                               "the cpu protocol: 64, its own)")
    vit_size: int = _field(224, "side the ViT encoders resize their inputs to, a multiple of the 16-px patch: "
                           "(N/16)^2 patches (paper: 224, 196 patches; the cpu protocol: 64, 16 patches)")
    hidden_size: int | None = _field(None, "GRU and encoder width (paper: 512)")
    precision: str = _field("f32", "the products of the CNN encoders and of the GRU input: f32, or bf16 (bf16 operands, "
                            "f32 accumulation and results, f32 parameters and elementwise work; for accelerators with "
                            "bf16 matrix units, slower on the CPUs measured: docs/benchmarks.md)", choices=PRECISIONS)
    p_move: float = _field(_ENV_DEFAULTS["p_move"], "probability that the target moves after a non-STOP action")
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

def resolve(config: TrainConfig) -> TrainConfig:
    """Fill every ``None`` field from the preset (and the paper's per-env values)."""
    fill = dict(PRESETS[config.preset])
    if config.preset == "paper":
        fill.update(num_envs=PAPER_ENVS[config.env], num_updates=PAPER_UPDATES[config.env])
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    if values["agent"] in agents.WAYPOINT_AGENTS and values["distance_reward_scale"] is None:
        values["distance_reward_scale"] = agents.DISTANCE_REWARD_SCALE[values["agent"]]  # their train yamls' 0.25
    for k in ("anneal_lr", "anneal_clip"):  # the agent's (agents.LINEAR_DECAY: on for the baselines, their yamls)
        values[k] = agents.LINEAR_DECAY[values["agent"]] if values[k] is None else values[k]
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
    scenes with unheard sounds uses ("test", "test"). The scenes and their audio are
    ``data.load``'s (the tiny preset is its "tiny" source, whatever ``--scenes`` says).
    """
    data = load_data(config.env, scene_split, "tiny" if config.preset == "tiny" else config.scenes, config.split,
                     sound_subset=sound_subset or scene_split, audio=config.audio, image_size=config.image_size,
                     num_scenes=config.num_scenes, data_dir=config.data_dir,
                     table_dtype=config.table_dtype, progress=True)
    where = data.description
    if config.hearing == "deaf":
        where += "; deaf: the agent's spectrogram is all zeros"
    # "cmhm" is the soundspaces form at its own scale (resolve filled distance_reward_scale in).
    form = "paper" if config.reward == "paper" else "soundspaces"
    env = AVNavEnv(data.bank, EnvConfig(modality=config.modality, reward=form, hearing=config.hearing))
    env_params = env.default_params.replace(max_steps=config.max_episode_steps, p_move=config.p_move,
                                            distance_reward_scale=config.distance_reward_scale, audio=data.audio,
                                            episodes=data.episodes)
    env, env_params = agents.wrap_env(config.agent, config.env, env, env_params, config.gm_pool)  # a waypoint agent's
    return (env, env_params, where, list(data.scenes)) if with_scenes else (env, env_params, where)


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
              vit_weights=config.vit_weights, precision=config.precision, capsule_size=config.capsule_size,
              vit_size=config.vit_size)
    return ActorCritic(policy_config_for(env, **{**kw, **overrides}))


def ppo_config(config: TrainConfig) -> PPOConfig:
    """The ``PPOConfig`` of a resolved config: its fields that are PPO flags (``ppo.FLAGS``)."""
    return PPOConfig(**{name: getattr(config, name) for name in PPO_FLAGS})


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


def load_run(run_dir: str, update: int | None = None, audio: str | None = None) -> LoadedRun:
    """Restore the checkpoint ``update`` (default: the newest) of the run in ``run_dir``.

    ``audio`` builds the run's env with that audio source ("render", "table", "placeholder")
    instead of its own. The checkpoint does not depend on it (``RunnerState`` holds no audio, and
    every source serves the same spectrogram shape), so ``evaluate``, which builds its own env on
    the evaluation split, loads with "placeholder": a run trained on the 7.2 GB audio tables then
    restores without loading (on a fresh machine: building) its training tables.

    Raises ``CheckpointError`` naming the run when it has no checkpoint (or not that one), or the
    checkpoint's directory when it does not restore; nothing is created in ``run_dir``.
    """
    config = read_config(run_dir)
    build_config = config if audio is None else dataclasses.replace(config, audio=audio)
    ckpt = Checkpointer(run_dir, keep=config.keep_checkpoints, create=False)
    try:
        if not ckpt.updates():
            raise CheckpointError(f"{run_dir} has no checkpoint yet (no complete one under {ckpt.directory})")
        update = ckpt.latest() if update is None else int(update)
        if update not in ckpt.updates():
            raise CheckpointError(f"{run_dir} has no checkpoint of update {update} (it has {ckpt.updates()})")
        env, env_params, policy, ppo, _ = build(build_config)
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
