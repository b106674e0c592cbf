"""The files of an evaluation: writing eval.json, eval.md, eval.tex, episodes.jsonl and
trajectories.npz, reading the records back, and finding a run's eval.json."""

from __future__ import annotations

import glob
import json
import os
from typing import Sequence

import numpy as np

from fsaavn_jax.evaluate.evaluator import EvalResult
from fsaavn_jax.evaluate.tables import _ENV_LABEL, appendix_table_md, appendix_table_tex
from fsaavn_jax.metrics import DYNAMIC_KEYS, episode_metrics

def write_outputs(out_dir: str, report: dict, result: EvalResult, scenes, sounds) -> None:
    """eval.json, eval.md, eval.tex, episodes.jsonl and trajectories.npz in ``out_dir``."""
    with open(os.path.join(out_dir, "eval.json"), "w") as fh:
        json.dump(report, fh, indent=2)
    caption = (f"{_ENV_LABEL.get(report['env'], report['env'])} {report['scene_split']} split, "
               f"{report['episode_set']['episodes']} episodes, averaged over {report['episode_set']['trials']} "
               f"trials (mean ± std), {report['policy_actions']} actions, checkpoint of update "
               f"{report['checkpoint_update']} of {report['run_name']}")
    with open(os.path.join(out_dir, "eval.md"), "w") as fh:
        fh.write(f"# Evaluation of {report['run_name']}\n\n{caption}.\n\n")
        fh.write(appendix_table_md([report]) + "\n\n")
        fh.write(f"- scenes: {', '.join(report['scenes'])} ({report['where']})\n")
        fh.write(f"- sounds: {len(report['sounds'])} ({', '.join(report['sounds'][:8])}"
                 f"{', ...' if len(report['sounds']) > 8 else ''})\n")
        fh.write(f"- model: {report['model']['policy']}; step limit {report['max_steps']}, p_move {report['p_move']}\n")
        fh.write(f"- episode set: `{report['episode_set']['fingerprint'][:16]}` (seed {report['episode_set']['seed']})\n")
        fh.write(f"- {report['timing']['env_steps']} env steps in {report['timing']['run_s']} s "
                 f"(+{report['timing']['compile_s']} s compile) on {report['versions']['backend']}\n")
        if report.get("command"):
            fh.write(f"- command: `{report['command']}`\n")
        fh.write("\nPer-episode records: `episodes.jsonl`; NDTGT follows the appendix formula (see "
                 "`fsaavn_jax/metrics.py` on why the paper's NDTGT column cannot be compared); DSPL and DSNA "
                 "are CMHM's dynamic metrics, as its released code computes them (`fsaavn_jax/metrics.py`).\n")
    with open(os.path.join(out_dir, "eval.tex"), "w") as fh:
        fh.write(appendix_table_tex([report], caption))
    with open(os.path.join(out_dir, "episodes.jsonl"), "w") as fh:
        for rec in episode_records(result, scenes, sounds):
            fh.write(json.dumps(rec) + "\n")
    d = result.data
    np.savez_compressed(os.path.join(out_dir, "trajectories.npz"),
                        **{k: d[k].astype(np.int16) for k in ("agent_node", "heading", "target_node", "action")})


def read_records(path: str) -> list[dict]:
    """The records of an ``episodes.jsonl``."""
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]


def episode_records(result: EvalResult, scenes: Sequence[str], sounds: Sequence[str]) -> list[dict]:
    """One JSON-able dict per (trial, episode), trial-major: identifiers, measurements, per-episode terms.

    The measurements keep the names of ``metrics.REQUIRED_KEYS`` so that ``compute_metrics`` reads
    a list of records directly; ``splt`` etc. are the per-episode terms whose means are the metrics.
    """
    d = result.data
    out = []
    dynamic = [k for k in DYNAMIC_KEYS if k in d]
    for t in range(result.trials):
        terms = episode_metrics({m: d[m][t] for m in result.measurements})
        for e in range(result.episodes):
            s_idx, snd = int(d["scene_idx"][t, e]), int(d["sound"][t, e])
            rec = {
                "trial": t, "episode": e,
                "scene": scenes[s_idx] if s_idx < len(scenes) else f"slot{s_idx}", "scene_idx": s_idx,
                "sound": sounds[snd] if snd < len(sounds) else f"sound{snd}", "sound_idx": snd,
                "start_node": int(d["start_node"][t, e]), "start_heading": int(d["start_heading"][t, e]),
                "target_start_node": int(d["target_start_node"][t, e]),
                "target_final_node": int(d["target_final_node"][t, e]),
                "success": bool(d["success"][t, e]),
                "path_length": float(d["path_length"][t, e]),
                "shortest_path_length": float(d["shortest_path_length"][t, e]),
                "final_distance": float(d["final_distance"][t, e]),
                "num_actions": int(d["num_actions"][t, e]),
                "shortest_num_actions": int(d["shortest_num_actions"][t, e]),
                "episode_return": float(d["episode_return"][t, e]),
                "truncated": bool(d["truncated"][t, e]),
            }
            if dynamic:  # CMHM's intercept: metres and hops (metrics.py)
                rec["dynamic_shortest_path_length"] = float(d["dynamic_shortest_path_length"][t, e])
                rec["dynamic_shortest_num_actions"] = int(d["dynamic_shortest_num_actions"][t, e])
            rec.update({k: float(v[e]) for k, v in terms.items()})
            out.append(rec)
    return out


def find_eval(path: str, split: str = "test") -> str:
    """The eval.json behind ``path``: the file itself, an eval directory, or a run directory (its newest
    evaluation on ``split``). Raises FileNotFoundError naming what was searched."""
    if os.path.isfile(path):
        return path
    if os.path.isfile(os.path.join(path, "eval.json")):
        return os.path.join(path, "eval.json")
    pattern = os.path.join(path, "eval", f"{split}-u*", "eval.json")
    found = sorted(glob.glob(pattern), key=os.path.getmtime)
    if not found:
        raise FileNotFoundError(f"no evaluation under {pattern}; run python -m fsaavn_jax.evaluate --run {path} "
                                f"--split {split} first")
    return found[-1]

