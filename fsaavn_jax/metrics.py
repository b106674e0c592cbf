"""Evaluation metrics for tracking a moving sound source (FSAAVN, BMVC 2022), and CMHM's DSPL and DSNA.

The paper defines SPLT, SSPLT and SRT in Section 5, equation ``eq:metrics``,
and R_mean, NAT, SNAT, DTGT and NDTGT in Appendix B.1. This module implements
those formulas, with N the number of (selected) episodes:

    SPLT   = 1/N sum_i  S_i * l_i / max(p_i, l_i)
    SSPLT  = 1/N sum_i  l_i * max(0, 1 - d^a_i / d_i) / max(p_i, l_i)
    SRT    = 1/N sum_i  S_i
    R_mean = 1/N sum_i  (episode return)_i
    NAT    = 1/N sum_i  p^a_i
    SNAT   = 1/N sum_i  S_i * l^a_i / max(p^a_i, l^a_i)
    DTGT   = 1/N sum_i  d^a_i                  (metres)
    NDTGT  = 1/N sum_i  d^a_i / d_i

Inputs are the per-episode measurements the environment emits (the contract,
see ``REQUIRED_KEYS``):

    success               bool  S_i: STOP executed on the target's node
    path_length           f     p_i, metres, the executed path
    shortest_path_length  f     l_i, metres, geodesic from the agent's start
                                node to the target's FINAL node
    final_distance        f     d^a_i, metres, geodesic agent->target at the end
    num_actions           int   p^a_i, actions executed, including the STOP
    shortest_num_actions  int   l^a_i, fewest actions (forwards and turns, plus
                                STOP) from the start node and heading to the
                                target's final node
    episode_return        f     sum of rewards

and, optionally, the two that CMHM's DSPL and DSNA need (``DYNAMIC_KEYS``, below):

    dynamic_shortest_path_length  f    l^dyn_i, metres, geodesic from the start
                                       node to the intercept node
    dynamic_shortest_num_actions  int  h^dyn_i, the same in hops

Note that d_i == l_i here: the paper defines both as the distance from the
agent's start position to the target's final position, and the environment
measures both as the same geodesic. So ``shortest_path_length`` is used for
both l_i and d_i.

Zero denominators. Because the target moves, it can finish on the agent's
start node, which gives l_i = d_i = 0. The formulas are then undefined, and
this module uses these conventions (never NaN or inf):

* ``l / max(p, l) := 1`` when ``max(p, l) == 0`` (the agent did not move and
  neither did it need to: the path is as short as possible). When ``l == 0``
  but ``p > 0`` the formula gives 0 as written: any movement is infinitely
  longer than the shortest path. The same rule is used for
  ``l^a / max(p^a, l^a)`` in SNAT (which cannot really hit it, since both
  counts include the STOP and are at least 1).
* ``d^a / d`` when ``d == 0``: ``0/0 := 0`` and ``x/0 := 1`` for ``x > 0``.
  This one ratio is used both as the per-episode NDTGT term and inside
  SSPLT, so the SSPLT progress factor ``max(0, 1 - d^a/d)`` becomes 1 if
  ``d^a == 0`` and 0 otherwise, as the conventions require: an agent that
  ends on the target has made full progress, one that ends anywhere else
  has made none (it moved away from a target that was where it started).
  Ratio 1 is the value an agent that made no progress gets when ``d > 0``;
  the grid step that would allow anything finer is not a measurement here.

A note on the paper's tables: the DTGT and NDTGT columns of the result
tables look inconsistent with these formulas. NDTGT is reported far above 1
(9.0 to 1890.5 on Replica) next to DTGT values of 0.01 to 2.63 m; for
example FSAAVN (Depth, Telephone) has DTGT 0.01 m but NDTGT 9.0: a mean
final distance of 1 cm and a mean normalised distance of 9 are hard to
reconcile, since the ratio can only be that large where d_i is tiny. The
columns were probably scaled or computed differently. This
module follows the formulas, not the tables; do not expect its NDTGT to
match the published numbers.

CMHM's dynamic metrics, DSPL and DSNA (Younes et al., "Catch Me If You Hear
Me: Audio-Visual Navigation in Complex Unmapped Environments with Moving
Sounds", RA-L 2023, arXiv:2111.14843). They weigh success by the path to the
earliest point where the agent could have caught the moving target, instead
of the path to where the target ended. This module follows the released code,
robot-learning-freiburg/Dav-Nav at commit 8683de1,
``dynamical_simulator/dav_metrics.py``: class ``DSPL`` (lines 25-85) and class
``DSNA`` (lines 88-120). With g_k the target's node after the agent's k-th
action (and the target's tick that follows it), h(a, b) the geodesic in hops
and s_i the agent's start node:

    k*_i     = min { k >= 1 : h(s_i, g_k) <= k }       the intercept step
    h^dyn_i  = h(s_i, g_{k*_i})                         hops to the intercept node
    l^dyn_i  = h^dyn_i * grid_size                      metres

    DSPL = 1/N sum_i  S_i * l^dyn_i / max(p_i,   l^dyn_i)
    DSNA = 1/N sum_i  S_i * h^dyn_i / max(p^a_i, h^dyn_i)

The condition ``h <= k`` is line 77 (``_required_action_count <=
_episode_step_count``): in k actions the agent can cover at most k cells. It
is first tested after the first action (``reset_metric``, lines 40-47, tests
nothing); ``dynamical_simulator/simulator.py`` ``step`` moves the source
(lines 338-357, never on STOP) before it counts the step (line 370), so g_k
is the node after the k-th action's tick. From then on the intercept is
frozen (lines 56, 78-81). p_i is habitat's SPL ``_agent_episode_distance`` (line 84), the
executed path, and p^a_i is DSNA's ``_agent_num_action`` (line 114), every
action including the STOP: ``path_length`` and ``num_actions`` here.

Two properties of the released code that this module keeps, so that the
numbers mean what CMHM's mean:

* h^dyn counts forward moves only. The loop that computes
  ``_required_action_count`` (lines 62-76) tracks the agent's heading along
  the path but adds one per path node whether it turned or moved, so the
  count is the hop count of the shortest path (``nx.shortest_path``). Turns
  and the final STOP are not in DSNA's numerator, although p^a counts them:
  a perfect agent scores DSNA < 1 (3 hops straight ahead take 4 actions
  with the STOP: 3/4). This differs from SNAT here, whose l^a counts turns
  and the STOP.
* The same k* serves both metrics (DSNA reads DSPL's counter, line 117).

Where no k <= T (T = p^a_i, the episode's last action) meets the condition,
the measurement holds h(s_i, g_T), the hops to the target's final node (what
Dav-Nav's counter holds then: it is recomputed every step until found; its
DSPL keeps the start distance instead). Both terms are then 0 anyway: this
only happens in failed episodes, because a success at step T means the agent
stood on g_{T-1} = g_T after T-1 actions, so h(s_i, g_{T-1}) <= T-1 (and for
T = 1, g_1 = g_0 = s_i).

The measurements are optional (``DYNAMIC_KEYS``): ``dynamic_shortest_path_length``
(l^dyn, metres) and ``dynamic_shortest_num_actions`` (h^dyn, hops). The env
emits them when ``EnvConfig.dynamic_metrics`` is on (``envs/avnav.py``);
measurements without them (older eval files, the training env) give the
paper's metrics alone. Zero denominators as above: ``0/0 := 1`` in both ratios.
l^dyn = 0 happens when the intercept node is the agent's start node (the
target walked onto it); then DSPL's term is S_i if the agent never
moved (0/0 := 1) and 0 if it did, and DSNA's term is 0 (p^a >= 1).

The means are taken over episodes; the paper reports each metric averaged
over 5 trials, which ``summarize_trials`` reproduces (mean and population
standard deviation, ``ddof=0``).

This module is plain numpy. It accepts numpy or JAX arrays (anything
``np.asarray`` can read) of any shape; all leading dimensions (for example
``[T, E]``) are flattened to episodes, in C order.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "METRIC_NAMES",
    "EPISODE_KEYS",
    "REQUIRED_KEYS",
    "CMHM_METRIC_NAMES",
    "CMHM_EPISODE_KEYS",
    "DYNAMIC_KEYS",
    "HIGHER_IS_BETTER",
    "episode_metrics",
    "compute_metrics",
    "summarize_trials",
]

# Column order of the paper's result tables (Table 1, Table 2, appendix).
METRIC_NAMES: tuple[str, ...] = (
    "SPLT",
    "SSPLT",
    "SRT",
    "R_mean",
    "NAT",
    "SNAT",
    "DTGT",
    "NDTGT",
)

# Per-episode term for each metric, in the same order as METRIC_NAMES:
# compute_metrics()[METRIC_NAMES[k]] is the mean of episode_metrics()[EPISODE_KEYS[k]].
EPISODE_KEYS: tuple[str, ...] = ("splt", "ssplt", "srt", "r", "nat", "snat", "dtgt", "ndtgt")

# The measurements the environment emits per finished episode.
REQUIRED_KEYS: tuple[str, ...] = (
    "success",
    "path_length",
    "shortest_path_length",
    "final_distance",
    "num_actions",
    "shortest_num_actions",
    "episode_return",
)

# CMHM's dynamic metrics (module docstring), reported after the paper's, and their per-episode terms.
CMHM_METRIC_NAMES: tuple[str, ...] = ("DSPL", "DSNA")
CMHM_EPISODE_KEYS: tuple[str, ...] = ("dspl", "dsna")

# Which way each metric is better: the tables bold the best value and draw the arrow by it.
HIGHER_IS_BETTER: dict[str, bool] = {"SPLT": True, "SSPLT": True, "SRT": True, "R_mean": True, "NAT": False,
                                     "SNAT": True, "DTGT": False, "NDTGT": False, "DSPL": True, "DSNA": True}

# Optional measurements that DSPL and DSNA need: all of them or none (older eval files have none).
DYNAMIC_KEYS: tuple[str, ...] = (
    "dynamic_shortest_path_length",
    "dynamic_shortest_num_actions",
)

# Measurements that are lengths or counts: a negative value is a bug upstream.
_NON_NEGATIVE_KEYS = (
    "path_length",
    "shortest_path_length",
    "final_distance",
    "num_actions",
    "shortest_num_actions",
) + DYNAMIC_KEYS


def _read(m: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], tuple[int, ...]]:
    """Reads the required measurements (and the ``DYNAMIC_KEYS`` if any is there), flattened to
    [E], and their common shape.

    Only keys and shapes are checked here; values are checked by
    ``_checked`` after any mask is applied, so that unused slots of a
    rollout buffer (for example episodes that never finished) may hold
    anything. Raises KeyError naming a missing key (a dynamic one too, when
    only some of them are given), ValueError for mismatched shapes.
    """
    missing = [k for k in REQUIRED_KEYS if k not in m]
    if missing:
        raise KeyError(f"missing episode measurement(s): {', '.join(missing)}")
    keys = REQUIRED_KEYS
    given = [k for k in DYNAMIC_KEYS if k in m]
    if given:
        # Half of the pair would silently drop DSPL/DSNA or misread one for the other.
        missing = [k for k in DYNAMIC_KEYS if k not in m]
        if missing:
            raise KeyError(f"missing dynamic measurement(s) {', '.join(missing)} next to {', '.join(given)}")
        keys = REQUIRED_KEYS + DYNAMIC_KEYS
    arrays = {k: np.asarray(m[k]) for k in keys}
    shape = arrays["success"].shape
    for k, a in arrays.items():
        if a.shape != shape:
            raise ValueError(
                f"episode measurements must all have the same shape; "
                f"'success' has {shape} but '{k}' has {a.shape}"
            )
    return {k: a.reshape(-1) for k, a in arrays.items()}, shape


def _checked(x: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Checks values and converts: success -> bool[E], the rest (as read by ``_read``) -> f64[E].

    Raises ValueError for values that are not finite, negative lengths or
    counts, or a success flag that is not boolean (or 0/1).
    """
    out: dict[str, np.ndarray] = {}
    success = x["success"]
    if success.dtype != np.bool_:
        # Accept 0/1 integers or floats, but nothing that is not a clean flag.
        f = success.astype(np.float64)
        if not np.all((f == 0.0) | (f == 1.0)):
            raise ValueError("'success' must be boolean (or 0/1)")
        success = f.astype(bool)
    out["success"] = success
    for k in (k for k in x if k != "success"):
        a = x[k].astype(np.float64)
        # Unreachable geodesics (inf) or NaNs would silently poison the means.
        if not np.all(np.isfinite(a)):
            raise ValueError(f"'{k}' has non-finite values")
        if k in _NON_NEGATIVE_KEYS and np.any(a < 0):
            raise ValueError(f"'{k}' has negative values")
        out[k] = a
    return out


def _efficiency(shortest: np.ndarray, executed: np.ndarray) -> np.ndarray:
    """l / max(p, l) per episode, with 0/0 := 1. f64[E] -> f64[E] in [0, 1]."""
    denom = np.maximum(executed, shortest)
    # np.divide with `where` never evaluates 0/0, so no warning and no NaN.
    return np.divide(shortest, denom, out=np.ones_like(denom), where=denom > 0)


def _distance_ratio(final: np.ndarray, start: np.ndarray) -> np.ndarray:
    """d^a / d per episode, with 0/0 := 0 and x/0 := 1 (x > 0). f64[E] -> f64[E]."""
    at_zero = np.where(final > 0, 1.0, 0.0)
    return np.divide(final, start, out=at_zero, where=start > 0)


def _terms(x: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-episode terms from checked f64[E] measurements (see episode_metrics): ``EPISODE_KEYS``,
    then ``CMHM_EPISODE_KEYS`` when the dynamic measurements are there."""
    s = x["success"].astype(np.float64)
    l = x["shortest_path_length"]
    d = l  # d_i == l_i: both are the geodesic from start to the target's final node.
    eff = _efficiency(l, x["path_length"])
    ratio = _distance_ratio(x["final_distance"], d)
    terms = {
        "splt": s * eff,
        "ssplt": np.maximum(0.0, 1.0 - ratio) * eff,
        "srt": s,
        "r": x["episode_return"],
        "nat": x["num_actions"],
        "snat": s * _efficiency(x["shortest_num_actions"], x["num_actions"]),
        "dtgt": x["final_distance"],
        "ndtgt": ratio,
    }
    if "dynamic_shortest_path_length" in x:
        # CMHM (module docstring): the intercept's path and hop count, not the final node's.
        terms["dspl"] = s * _efficiency(x["dynamic_shortest_path_length"], x["path_length"])
        terms["dsna"] = s * _efficiency(x["dynamic_shortest_num_actions"], x["num_actions"])
    return terms


def episode_metrics(m: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Per-episode terms whose means are the paper's metrics.

    Args:
      m: mapping with the keys in ``REQUIRED_KEYS``, and optionally all of
        ``DYNAMIC_KEYS``, each an array of the same shape ``[...]`` (numpy
        or JAX); other keys are ignored.

    Returns:
      dict with keys ``EPISODE_KEYS``, followed by ``CMHM_EPISODE_KEYS`` when
      ``m`` has the dynamic measurements, each f64[E] with E = prod(shape):
        splt  = S * l / max(p, l)
        ssplt = l * max(0, 1 - d^a/d) / max(p, l)
        srt   = S (as 0.0/1.0)
        r     = episode return
        nat   = p^a
        snat  = S * l^a / max(p^a, l^a)
        dtgt  = d^a, metres
        ndtgt = d^a / d
        dspl  = S * l^dyn / max(p, l^dyn)        (with the dynamic measurements)
        dsna  = S * h^dyn / max(p^a, h^dyn)      (with the dynamic measurements)
      with d = l and the zero-denominator conventions of the module docstring.

    Raises:
      KeyError: a required key is missing, or one dynamic key without the
        other (the message names it).
      ValueError: shapes differ, or values are non-finite, negative, or
        ``success`` is not boolean.
    """
    x, _ = _read(m)
    return _terms(_checked(x))


def compute_metrics(m: Mapping[str, Any], mask: Any = None) -> dict[str, float]:
    """The paper's metrics: means of ``episode_metrics`` over episodes.

    Args:
      m: as for ``episode_metrics``; arrays of shape ``[...]``.
      mask: optional bool array of the same shape ``[...]``; only episodes
        where it is True are averaged (e.g. to drop unfinished slots).
        Values of masked-out episodes are not read, so they may be NaN.

    Returns:
      dict with keys exactly ``METRIC_NAMES`` (in that order), followed by
      ``CMHM_METRIC_NAMES`` when ``m`` has the ``DYNAMIC_KEYS``; Python floats.

    Raises:
      KeyError/ValueError: as ``episode_metrics``; ValueError also when the
        mask has a different shape or is not boolean, or when no episode is
        selected (a mean over nothing would be NaN).
    """
    x, shape = _read(m)
    if mask is None:
        keep = np.ones(int(np.prod(shape, dtype=np.int64)), dtype=bool)
    else:
        mask_arr = np.asarray(mask)
        if mask_arr.shape != shape:
            raise ValueError(f"mask has shape {mask_arr.shape}, episodes have shape {shape}")
        if mask_arr.dtype != np.bool_:
            # An integer index array would be silently misread as a 0/1 mask.
            raise ValueError(f"mask must be boolean, got dtype {mask_arr.dtype}")
        keep = mask_arr.reshape(-1)
    if not np.any(keep):
        raise ValueError("no episodes selected: metrics over zero episodes are undefined")
    # Select before checking values: masked-out slots are allowed to hold garbage.
    per_ep = _terms(_checked({k: v[keep] for k, v in x.items()}))
    names = zip(METRIC_NAMES + CMHM_METRIC_NAMES, EPISODE_KEYS + CMHM_EPISODE_KEYS)
    return {name: float(np.mean(per_ep[key])) for name, key in names if key in per_ep}


def summarize_trials(trials: Sequence[Mapping[str, float]]) -> dict[str, tuple[float, float]]:
    """Mean and standard deviation of each metric over trials (paper: 5 trials).

    The standard deviation is the population one (``ddof=0``), i.e.
    sqrt(mean((x - mean(x))^2)); the paper does not say which it used.

    Args:
      trials: sequence of dicts as returned by ``compute_metrics``, one per
        trial, all with the same keys.

    Returns:
      dict metric -> (mean, std) as Python floats, in ``METRIC_NAMES`` order
      for the paper's metrics, then ``CMHM_METRIC_NAMES``, then any other
      keys in first-seen order.

    Raises:
      ValueError: no trials, or the trials do not all have the same keys.
    """
    if len(trials) == 0:
        raise ValueError("summarize_trials needs at least one trial")
    keys = list(trials[0].keys())
    for i, t in enumerate(trials):
        if set(t.keys()) != set(keys):
            raise ValueError(
                f"trial {i} has keys {sorted(t.keys())}, trial 0 has {sorted(keys)}"
            )
    known = METRIC_NAMES + CMHM_METRIC_NAMES
    ordered = [k for k in known if k in keys] + [k for k in keys if k not in known]
    out: dict[str, tuple[float, float]] = {}
    for k in ordered:
        v = np.asarray([t[k] for t in trials], dtype=np.float64)
        out[k] = (float(np.mean(v)), float(np.std(v, ddof=0)))
    return out
