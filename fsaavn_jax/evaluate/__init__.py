"""``python -m fsaavn_jax.evaluate``: the paper's metrics on fixed test episodes, tables and pictures.

Evaluate a run (paper section 5 and appendix B)::

    python -m fsaavn_jax.evaluate --run RUN_DIR [--split test] [--episodes 1000] [--trials 5]
                                  [--update N] [--greedy | --sample] [--render N]

restores the run's newest checkpoint (or that of update N), plays the same fixed episodes with it in
the run's environment on the *scene* split ``--split`` (the sounds follow: ``build_env(config,
split)`` takes the sound subset of the run's sound split, telephone/heard/unheard, that belongs to
the split), and writes ``RUN_DIR/eval/<split>-u<update>-<greedy|sample>/``:

* ``eval.json``: SPLT, SSPLT, SRT, R_mean, NAT, SNAT, DTGT, NDTGT, and CMHM's DSPL and DSNA, as
  mean and std over the trials (the paper reports each "averaged over 5 trials"), every trial's
  values, what was evaluated, the episode set's fingerprint, timings;
* ``eval.md`` (a table laid out like the appendix's Tables 5 and 6) and ``eval.tex`` (its LaTeX);
* ``episodes.jsonl``: one record per (trial, episode) with everything ``metrics.py`` needs, so
  every number above can be recomputed from it (``tests/test_evaluate.py`` does);
* ``episode_set.npz``: the episode set (below), and ``trajectories.npz``: agent and target node,
  heading and action at every step of every episode;
* with ``--render N``: ``render/`` with a trajectory plot (PNG, like Fig. 5) and a GIF of each of
  the first N episodes of trial 0 (``analysis/plots.py``).

Compare runs side by side, like Table 1 (best value of each column in bold)::

    python -m fsaavn_jax.evaluate --compare RUN_A RUN_B ... [--split test] [--metrics all] [--latex]

**Episode sets.** An episode is a deterministic function of uniform draws
(``AVNavEnv.reset_from_draws``/``step_from_draws``). Episode e of a set has one start draw vector,
the same in every trial, so all trials start from the same scene, sound, agent node and heading and
target node; trial k of episode e has its own key for the target's motion (the draws of step t are
``uniform(fold_in(key, t))``) and another for the sampled policy's actions. The target's motion
depends only on those draws and on whether the agent has stopped (``envs/target.py``), so every
model meets the same targets moving the same way, step for step, until it stops. The set is made
from a seed and the (env, scene split, sound split) it is for, stored with the results, and
identified by a SHA-256 fingerprint; ``--compare`` warns when the runs of a column were evaluated
on different sets or scenes.

**Episodes.** Each episode runs until the agent's STOP or the step limit (500 in the paper:
"completion of an episode indicates that the robot either catches the target in less than 500
steps, or selects the stop action precisely at the location of the moving target"), without the
env's automatic reset: one batch of episodes is one ``lax.while_loop`` that ends when all of them
have, jitted and vmapped over the batch. The measurements are the env's own ``info`` of each
episode's last step; the env is the run's with ``EnvConfig.dynamic_metrics`` on
(``with_dynamic_metrics``), so that it also measures the intercept that DSPL and DSNA need.

**Greedy or sampled.** ``--sample`` (default) draws each action from the policy's distribution, as
SoundSpaces' evaluator does (``actor_critic.act(..., deterministic=False)``); ``--greedy`` takes
the most likely action. With a greedy policy the trials still differ by the target's motion.
"""

# The package, one concept a file (the names below are re-exported, so ``from fsaavn_jax import
# evaluate as ev; ev.evaluate_run(...)`` and ``from fsaavn_jax.evaluate import ...`` read as before):
#   episode_set.py  EpisodeSet, make_episode_set: the fixed, seeded episodes
#   evaluator.py    make_evaluator, run_episodes, EvalResult: the jitted episode loop
#   tables.py       appendix_table_md/tex, compare_table, fmt, method_name: the tables
#   outputs.py      write_outputs, episode_records, read_records, find_eval: the files
#   render.py       render_episodes: trajectory plots and GIFs
#   run.py          evaluate_run: a run's checkpoint evaluated, every output written
#   cli.py          parse_args, main: the command line (its --help is this docstring)

from fsaavn_jax.envs import avnav  # the env module and the metric names, as tests read them through here
from fsaavn_jax.evaluate.cli import main, parse_args
from fsaavn_jax.evaluate.episode_set import (
    DEFAULT_EPISODES,
    DEFAULT_TRIALS,
    SCENE_SPLITS,
    SET_VERSION,
    EpisodeSet,
    make_episode_set,
)
from fsaavn_jax.evaluate.evaluator import (
    RENDERED_AUDIO_SLOTS,
    WIDE_SLOTS,
    EvalResult,
    Evaluator,
    default_slots,
    make_evaluator,
    run_episodes,
    with_dynamic_metrics,
)
from fsaavn_jax.evaluate.outputs import episode_records, find_eval, read_records, write_outputs
from fsaavn_jax.evaluate.render import render_episodes
from fsaavn_jax.evaluate.run import eval_dir_name, evaluate_run
from fsaavn_jax.evaluate.tables import (
    DECIMALS,
    HIGHER_IS_BETTER,
    TABLE1_METRICS,
    appendix_table_md,
    appendix_table_tex,
    compare_table,
    fmt,
    method_name,
    table_metrics,
)
from fsaavn_jax.metrics import CMHM_METRIC_NAMES, DYNAMIC_KEYS, METRIC_NAMES

__all__ = [
    "CMHM_METRIC_NAMES", "DECIMALS", "DEFAULT_EPISODES", "DEFAULT_TRIALS", "DYNAMIC_KEYS", "HIGHER_IS_BETTER",
    "METRIC_NAMES", "RENDERED_AUDIO_SLOTS", "SCENE_SPLITS", "SET_VERSION", "TABLE1_METRICS", "WIDE_SLOTS",
    "EpisodeSet", "EvalResult", "Evaluator", "appendix_table_md", "appendix_table_tex", "avnav", "compare_table",
    "default_slots", "episode_records", "eval_dir_name", "evaluate_run", "find_eval", "fmt", "main",
    "make_episode_set", "make_evaluator", "method_name", "parse_args", "read_records", "render_episodes",
    "run_episodes", "table_metrics", "with_dynamic_metrics", "write_outputs",
]
