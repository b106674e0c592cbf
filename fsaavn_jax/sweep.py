"""Sweeps: the variants of a run (hyper-parameters, fusion) trained together in one compiled program.

``python -m fsaavn_jax.train --sweep lr=1e-4,3e-4 --sweep fusion=fsa,concat,emul,em --num-seeds 2``
trains the Cartesian product of the value lists (here 2 x 4 = 8 variants), each with its seeds, as
ONE program: the runner state of ``ppo.make_train`` gets a leading *member* axis of M = variants x
seeds (variant-major: member ``v * S + s`` is seed s of variant v) and the compiled chunk of
updates is ``jax.vmap``ped over it. That works because everything a sweep varies is data of the
program, not a constant of it:

* the hyper-parameters of ``ppo.Hyperparams`` (lr, ent_coef, vf_coef, clip_eps, gamma,
  gae_lambda, p_move, distance_reward_scale), part of the runner state;
* the fusion, through a policy whose fusion is a ``FusionSwitch`` over the swept fusions, chosen
  by the i32 ``Hyperparams.fusion_index``. Its parameters are the superset of the standalone
  policies'; variant k starts from exactly the standalone fusion-k initialisation, embedded with
  zeros where fusion k has no weights (``models.policy.embed_in_switch``), and those zeros get
  exactly zero gradients, so each variant trains as its standalone program does, up to float
  rounding (tests/test_sweep.py).

Everything else (widths, encoders, modality, number of environments, rollout length, epochs, ...)
sets shapes or the program's structure and cannot vary inside one program: ``parse_sweep``
refuses it, naming the flag.

On disk a sweep is ``<out>/<name>/sweep.json`` (the grid, the seeds and the variants with their
directories) and one *ordinary* run directory per variant, named ``field=value,field=value``
(``lr=0.0001,fusion=fsa``): its own config.json (the resolved config with the variant's values),
metrics.csv, TensorBoard runs and orbax checkpoints of its own training state in the layout of a
non-sweep run with the same seeds. A fusion variant's checkpoint holds the standalone network of
its fusion (sliced out of the superset), so ``load_run``, ``--resume`` and ``evaluate --run``
treat a variant directory like any other run. ``Members`` converts between those per-variant
states and the program's stacked state.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Mapping
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp

from fsaavn_jax.models.fusion import FUSIONS
from fsaavn_jax.ppo import TRACED
from fsaavn_jax.run_files import RunFileError, read_json, write_json
from fsaavn_jax.models.policy import embed_in_switch, extract_from_switch, switch_residue

SWEEP_FILE = "sweep.json"
SWEEP_VERSION = 1

# The TrainConfig fields a sweep may vary inside one program, and how their values parse: the
# traced hyper-parameters (``ppo.Hyperparams``) as floats, and the fusion (``models.fusion.FUSIONS``).
FLOAT_FIELDS = TRACED
SWEEPABLE = FLOAT_FIELDS + ("fusion",)


def _parse_value(spec: str, field: str, text: str):
    if field == "fusion":
        if text not in FUSIONS:
            raise ValueError(f"--sweep {spec!r}: {text!r} is not a fusion (one of {', '.join(FUSIONS)})")
        return text
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"--sweep {spec!r}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"--sweep {spec!r}: {text!r} is not a finite number")
    return value


def parse_sweep(specs: Sequence[str], config_fields: Sequence[str] = ()) -> dict[str, tuple]:
    """The grid ``{field: (values...)}`` of ``--sweep FIELD=V1,V2,...`` flags, in the order given.

    ``config_fields``: every TrainConfig field, to tell a field that cannot be swept from an
    unknown one. The flag's spelling ``ent-coef`` is accepted for ``ent_coef``. Float values are
    stored as floats and fusion values as names.

    Raises:
      ValueError: naming the flag and what is wrong: no ``=``, an empty field or value, a value
        that does not parse (or is not finite, or is not a fusion), a value repeated, a field given
        twice, an unknown field, or a field that sets shapes or the program's structure.
    """
    grid: dict[str, tuple] = {}
    for spec in specs:
        if "=" not in spec:
            raise ValueError(f"--sweep {spec!r}: expected FIELD=V1,V2,... (e.g. --sweep lr=1e-4,3e-4)")
        field, _, values = spec.partition("=")
        field = field.strip().replace("-", "_")
        if not field:
            raise ValueError(f"--sweep {spec!r}: no field before '='")
        if field not in SWEEPABLE:
            if field in config_fields:
                hint = " (seeds: use --num-seeds)" if field == "seed" else ""
                raise ValueError(
                    f"--sweep {spec!r}: {field} cannot vary inside one program: it sets shapes or the structure of "
                    f"the compiled program{hint}. Sweepable fields: {', '.join(SWEEPABLE)}")
            raise ValueError(f"--sweep {spec!r}: unknown field {field!r}. Sweepable fields: {', '.join(SWEEPABLE)}")
        if field in grid:
            raise ValueError(f"--sweep {spec!r}: {field} is given twice; list all its values in one flag")
        texts = [t.strip() for t in values.split(",")]
        if not values.strip() or any(not t for t in texts):
            raise ValueError(f"--sweep {spec!r}: empty value in the list (expected {field}=V1,V2,...)")
        parsed = [_parse_value(spec, field, t) for t in texts]
        names = [format_value(v) for v in parsed]
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise ValueError(f"--sweep {spec!r}: the value {repeated[0]} is repeated")
        grid[field] = tuple(parsed)
    return grid


def format_value(value) -> str:
    """A value as it appears in a variant's directory name: floats in the shortest exact form."""
    return repr(float(value)) if isinstance(value, float) else str(value)


def grid_variants(grid: Mapping[str, Sequence]) -> list[dict[str, Any]]:
    """The Cartesian product of the grid, the last field varying fastest: a list of {field: value}."""
    fields = list(grid)
    return [dict(zip(fields, combo)) for combo in itertools.product(*(grid[f] for f in fields))]


def variant_dir_name(values: Mapping[str, Any]) -> str:
    """``lr=0.0001,fusion=fsa``: readable, and safe as a directory name (only [A-Za-z0-9_.=,+-])."""
    return ",".join(f"{field}={format_value(v)}" for field, v in values.items())


def is_sweep_dir(path: str) -> bool:
    return os.path.isfile(os.path.join(path, SWEEP_FILE))


def write_sweep(root: str, config: dict, grid: Mapping[str, Sequence], variants: Sequence[tuple[str, dict]]) -> str:
    """Write ``root/sweep.json``: the sweep's config, grid and seeds, and its variants (dir, values)."""
    spec = dict(
        version=SWEEP_VERSION,
        grid={f: list(v) for f, v in grid.items()},
        seeds=list(range(config["seed"], config["seed"] + config["num_seeds"])),
        members=len(variants) * config["num_seeds"],
        variants=[dict(dir=d, values=dict(values)) for d, values in variants],
        config=config,
    )
    path = os.path.join(root, SWEEP_FILE)
    write_json(path, spec)  # atomic: a kill mid-write leaves the old file or none, never half of one
    return path


def read_sweep(root: str) -> dict:
    """The dict ``write_sweep`` wrote. Raises FileNotFoundError, or ``RunFileError`` naming the file
    and what is wrong with it (not JSON, another version, no or malformed variants)."""
    path = os.path.join(root, SWEEP_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} does not exist: {root} is not a sweep")
    spec = read_json(path, "sweep file")
    if not isinstance(spec, dict) or spec.get("version") != SWEEP_VERSION:
        raise RunFileError(f"{path} is not a sweep file of version {SWEEP_VERSION}")
    if not isinstance(spec.get("grid"), dict):
        raise RunFileError(f"{path}: 'grid' must be an object of swept fields")
    variants = spec.get("variants")
    one_dir = lambda d: isinstance(d, str) and d not in ("", ".", "..") and os.sep not in d  # noqa: E731
    if (not isinstance(variants, list) or not variants or not all(
            isinstance(v, dict) and one_dir(v.get("dir")) and isinstance(v.get("values"), dict) for v in variants)):
        raise RunFileError(f"{path}: 'variants' must be a non-empty list of {{dir, values}} entries, each dir one "
                           "directory name inside the sweep")
    return spec


# ------------------------------------------------------------------------------ the stacked state
def _is_params_like(params):
    layout = jax.tree_util.tree_structure(params)
    return lambda node: isinstance(node, Mapping) and jax.tree_util.tree_structure(node) == layout


def _map_param_trees(fn: Callable, tree, params):
    """``fn`` on every subtree of ``tree`` laid out like ``params`` (the parameters, Adam's mu and nu)."""
    is_params = _is_params_like(params)
    return jax.tree_util.tree_map(lambda n: fn(n) if is_params(n) else n, tree, is_leaf=is_params)


def _param_trees(tree, params) -> list:
    """The subtrees of ``tree`` laid out like ``params``."""
    is_params = _is_params_like(params)
    return [n for n in jax.tree_util.tree_leaves(tree, is_leaf=is_params) if is_params(n)]


def runner_to_switch(state, fusion: str, index: int, switch_like):
    """A standalone fusion-``fusion`` runner state (any leading axes) as a member of the switch
    program whose single-member state has the shapes ``switch_like`` (``jax.eval_shape`` of its init)."""
    like_ts = switch_like.train_state
    embed = lambda p: embed_in_switch(p, fusion, like_ts.params)  # noqa: E731
    ts = state.train_state
    ts = ts.replace(params=embed(ts.params), opt_state=_map_param_trees(embed, ts.opt_state, ts.params),
                    apply_fn=like_ts.apply_fn, tx=like_ts.tx)
    lead = jnp.shape(state.update)
    hparams = state.hparams.replace(fusion_index=jnp.full(lead, index, jnp.int32))
    return state.replace(train_state=ts, hparams=hparams)


def runner_from_switch(state, fusion: str, standalone_like):
    """The inverse of ``runner_to_switch``: the standalone state, shaped like ``standalone_like``.

    Raises:
      RuntimeError: a weight that fusion does not use is not zero (the variant would not resume
        exactly from its standalone checkpoint).
    """
    like_ts = standalone_like.train_state
    width = like_ts.params["gru"]["w_ih"].shape[0]
    ts = state.train_state
    residue = [x for tree in [ts.params, *_param_trees(ts.opt_state, ts.params)]
               for x in switch_residue(tree, fusion, width)]
    if not all(bool(jnp.all(x == 0)) for x in residue):
        raise RuntimeError(f"the {fusion} variant's unused switch weights are not zero: its state does not fit "
                           "the standalone network")
    extract = lambda p: extract_from_switch(p, fusion, width)  # noqa: E731
    ts = ts.replace(params=extract(ts.params), opt_state=_map_param_trees(extract, ts.opt_state, ts.params),
                    apply_fn=like_ts.apply_fn, tx=like_ts.tx)
    return state.replace(train_state=ts, hparams=state.hparams.replace(fusion_index=None))


class Members:
    """Where each variant's and seed's training state sits in the state of one compiled program.

    The program's runner has a leading member axis of size ``size`` = V variants x S seeds
    (variant-major); a run with one member (one variant, one seed) has no axis, and one variant
    with S seeds has exactly the seed axis of a multi-seed run. A variant's own state is laid out
    as its non-sweep run's: [S] leading when S > 1, none when S = 1, and the standalone network of
    its fusion when the program uses a fusion switch.

    Args:
      num_seeds: S.
      fusions: each variant's fusion (V entries).
      program: the ``ppo.Trainer`` that trains all members; a switch policy when the fusions differ.
      trainers: fusion -> the standalone ``ppo.Trainer`` (needed only for a switch program).
      hparams: any one variant's ``Hyperparams`` (for the shapes of a single member's state).
    """

    def __init__(self, num_seeds: int, fusions: Sequence[str], program, trainers: Mapping | None = None,
                 hparams=None):
        self.num_seeds, self.fusions = int(num_seeds), list(fusions)
        self.num_variants = len(self.fusions)
        self.size = self.num_variants * self.num_seeds
        self.switch = program.policy.config.switch
        if self.switch:
            order = program.policy.config.fusions
            self.index = {f: order.index(f) for f in set(self.fusions)}
            key = jax.random.PRNGKey(0)
            self._switch_like = jax.eval_shape(program.init, key, hparams.replace(fusion_index=jnp.int32(0)))
            self._standalone_like = {f: jax.eval_shape(trainers[f].init, key, hparams) for f in set(self.fusions)}

    def variant_seed(self, member: int) -> tuple[int, int]:
        """(variant index, seed index) of a member."""
        return divmod(member, self.num_seeds)

    def member(self, tree, m: int):
        """Member ``m``'s slice of a tree with the member axis (e.g. the chunk's metrics)."""
        return tree if self.size == 1 else jax.tree_util.tree_map(lambda x: x[m], tree)

    def join(self, states: Sequence):
        """The program's state from the variants' own states (in variant order)."""
        if len(states) != self.num_variants:
            raise ValueError(f"{len(states)} states for {self.num_variants} variants")
        if self.switch:
            states = [runner_to_switch(s, f, self.index[f], self._switch_like) for s, f in zip(states, self.fusions)]
        if self.num_variants == 1:
            return states[0]
        combine = jnp.stack if self.num_seeds == 1 else jnp.concatenate
        return jax.tree_util.tree_map(lambda *xs: combine(xs), *states)

    def split(self, runner) -> list:
        """The variants' own states (each as its non-sweep run would have it) from the program's."""
        if self.num_variants == 1:
            return [runner]
        s = self.num_seeds
        out = []
        for v, fusion in enumerate(self.fusions):
            part = jax.tree_util.tree_map(lambda x: x[v] if s == 1 else x[v * s:(v + 1) * s], runner)
            out.append(runner_from_switch(part, fusion, self._standalone_like[fusion]) if self.switch else part)
        return out
