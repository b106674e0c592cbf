"""``evaluate_run``: a run's checkpoint played on the fixed episodes of a scene split, and every
output written (the package docstring lists them).

Its steps: ``_load_config`` (the checkpoint and the config it is evaluated under),
``_build_eval_env`` (the run's env on the split, measuring DSPL/DSNA), ``_store_episode_set``
(the set, checked against one already stored), ``run_episodes`` (``evaluator.py``),
``_make_report`` (eval.json's dict), ``write_outputs`` (``outputs.py``) and ``render_episodes``
(``render.py``).
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import sys

import jax
import numpy as np

from fsaavn_jax.evaluate.episode_set import (
    DEFAULT_EPISODES,
    DEFAULT_TRIALS,
    SCENE_SPLITS,
    EpisodeSet,
    make_episode_set,
)
from fsaavn_jax.evaluate.evaluator import EvalResult, run_episodes, with_dynamic_metrics
from fsaavn_jax.evaluate.outputs import write_outputs
from fsaavn_jax.evaluate.render import render_episodes
from fsaavn_jax.evaluate.tables import appendix_table_md, method_name
from fsaavn_jax.metrics import summarize_trials


def _versions() -> dict:
    import flax

    return {"jax": jax.__version__, "flax": flax.__version__, "numpy": np.__version__,
            "backend": jax.default_backend()}


def eval_dir_name(split: str, update: int, greedy: bool) -> str:
    return f"{split}-u{int(update)}-{'greedy' if greedy else 'sample'}"


def evaluate_run(run_dir: str, split: str = "test", episodes: int = DEFAULT_EPISODES, trials: int = DEFAULT_TRIALS,
                 update: int | None = None, greedy: bool = False, seed: int = 0, seed_index: int = 0,
                 batch_size: int | None = None, render: int = 0, out_dir: str | None = None, progress: bool = True,
                 command: str | None = None, audio: str | None = None) -> dict:
    """Evaluate a run and write every output (see the package docstring); returns eval.json's dict.

    ``audio`` ("render" or "table") overrides the run's ``--audio`` for procedural scenes: a run
    trained on precomputed tables can be evaluated on the exact per-step render (the table's
    values up to its quantisation, docs/audio.md), without building the test scenes' tables."""
    if split not in SCENE_SPLITS:
        raise ValueError(f"--split must be one of {SCENE_SPLITS}, got {split!r}")
    loaded, config = _load_config(run_dir, update, seed_index, audio)
    env, env_params, where, scene_objects = _build_eval_env(config, split)
    # Every source names its sounds; the placeholder's one is "placeholder".
    sounds = list(env_params.audio.sound_names)
    scenes = [s.name for s in scene_objects]
    sound_split = getattr(config, "split", "telephone")
    table = env_params.episodes
    eset = make_episode_set(config.env, split, sound_split, episodes, trials, seed,
                            dataset_episodes=None if table is None else table.num_episodes)
    out_dir = out_dir or os.path.join(run_dir, "eval", eval_dir_name(split, loaded.update, greedy))
    os.makedirs(out_dir, exist_ok=True)
    _store_episode_set(eset, os.path.join(out_dir, "episode_set.npz"))

    print(f"evaluating {run_dir} (update {loaded.update}, {loaded.policy.config.name}) on {where}: "
          f"{eset.episodes}{' dataset' if table is not None else ''} episodes x {trials} trials"
          f"{f' (the first {eset.episodes} of the split, in order)' if table is not None else ''}, "
          f"{'greedy' if greedy else 'sampled'} actions", file=sys.stderr)
    result = run_episodes(env, env_params, loaded.policy, loaded.params(seed_index), eset, greedy=greedy,
                          batch_size=batch_size, progress=progress)
    report = _make_report(run_dir, loaded, config, seed_index, split, env_params, where, scenes, sounds, greedy,
                         eset, result, command)
    write_outputs(out_dir, report, result, scenes, sounds)
    if render:
        render_episodes(out_dir, report, result, env, env_params, scene_objects, render)
    print(appendix_table_md([report]))
    print(f"wrote {out_dir}/eval.json, eval.md, eval.tex, episodes.jsonl, episode_set.npz, trajectories.npz"
          + (f", render/ ({render} episodes)" if render else ""), file=sys.stderr)
    return report


def _load_config(run_dir: str, update: int | None, seed_index: int, audio: str | None):
    """(``runs.load_run``'s checkpoint, the TrainConfig to evaluate it under: the run's, with
    ``audio`` when given). Raises ValueError on a bad ``audio`` or ``seed_index``."""
    from fsaavn_jax.runs import load_run

    loaded = load_run(run_dir, update, audio="placeholder")  # only its policy and parameters are used
    config = loaded.config
    if audio is not None:
        if audio not in ("render", "table"):
            raise ValueError(f"--audio must be render or table, got {audio!r}")
        config = dataclasses.replace(config, audio=audio)
    if not 0 <= seed_index < config.num_seeds:
        raise ValueError(f"{run_dir} trained {config.num_seeds} seed(s); --seed-index {seed_index} is out of range")
    return loaded, config


def _build_eval_env(config, split: str):
    """(env, env_params, where, scene objects) of ``runs.build_env`` on the scene split, the env
    measuring DSPL/DSNA's intercept (``with_dynamic_metrics``)."""
    from fsaavn_jax.runs import build_env

    env, env_params, where, scene_objects = build_env(config, split, with_scenes=True)
    return with_dynamic_metrics(env), env_params, where, scene_objects


def _store_episode_set(eset: EpisodeSet, set_path: str) -> None:
    """Write ``eset`` to ``set_path``. A set stored there before with the same spec must have the same
    fingerprint: otherwise the set's definition changed, and the old results are not comparable."""
    if os.path.exists(set_path):
        old = EpisodeSet.load(set_path)
        if old.spec == eset.spec and old.fingerprint() != eset.fingerprint():
            raise ValueError(f"{set_path} holds the set {old.spec} with fingerprint {old.fingerprint()[:12]}, but "
                             f"the same spec now gives {eset.fingerprint()[:12]}: the set's definition changed")
    eset.save(set_path)


def _make_report(run_dir: str, loaded, config, seed_index: int, split: str, env_params, where: str,
                scenes: list[str], sounds: list[str], greedy: bool, eset: EpisodeSet, result: EvalResult,
                command: str | None) -> dict:
    """eval.json's dict: what was evaluated, on which episodes, the metrics (mean and std over the
    trials, and every trial's), timings and versions."""
    from fsaavn_jax.agents import METHOD_NAMES

    per_trial = result.trial_metrics()
    summary = summarize_trials(per_trial)
    method = METHOD_NAMES.get(config.agent) or method_name(config.fusion, config.encoder)  # AV-WaN, CMHM: their own
    model = dict(method=method, fusion=config.fusion, encoder=config.encoder,
                 modality=config.modality, hidden_size=config.hidden_size, policy=loaded.policy.config.name)
    return {
        "run": os.path.abspath(run_dir), "run_name": os.path.basename(os.path.normpath(run_dir)),
        "checkpoint_update": loaded.update, "train_seed": loaded.seeds[seed_index], "seed_index": seed_index,
        "model": model, "env": config.env, "preset": config.preset, "scene_split": split,
        "sound_split": getattr(config, "split", "telephone"),
        "scenes": scenes, "sounds": sounds, "where": where, "audio": getattr(config, "audio", "render"),
        "max_steps": int(env_params.max_steps), "p_move": float(env_params.p_move),
        "policy_actions": "greedy" if greedy else "sample",
        "episode_set": {**eset.spec, "file": "episode_set.npz", "fingerprint": eset.fingerprint()},
        "metrics": {k: {"mean": m, "std": s} for k, (m, s) in summary.items()},
        "trials": per_trial,
        "std": "population standard deviation over the trials (ddof=0, metrics.summarize_trials)",
        "timing": {"compile_s": round(result.compile_s, 2), "run_s": round(result.run_s, 2),
                   "env_steps": result.env_steps, "env_steps_per_s": round(result.env_steps / max(result.run_s, 1e-9), 1),
                   "batch_size": result.slots},
        "command": command, "created": datetime.datetime.now().isoformat(timespec="seconds"), "versions": _versions(),
    }
