"""A memory estimate of a training program, made from shapes before anything is allocated.

``estimate(like, num_envs, num_steps, num_minibatches)`` works on the *abstract* runner state
(``jax.eval_shape`` of the init: shapes and dtypes only) of one program and adds up:

* the runner state itself (parameters, Adam's two moments, the environments' states, their
  current observations, the GRU states), held twice while a chunk runs (input and output);
* the rollout: ``num_steps`` transitions of every environment, each one observation plus a few
  scalars, kept for the PPO epochs;
* the activations of one minibatch's backward pass: ``ACTIVATION_FACTOR`` times the bytes of its
  observations (the encoders' feature maps and im2col patches are a few times their input).

``check_memory`` compares it with the memory of the device that runs the program (a GPU's
``bytes_limit``; on a CPU the machine's MemTotal and MemAvailable) and refuses a program that
cannot fit, or warns when it would take most of what is free. The factor and the fixed overhead
were fitted to the peak RSS of the tiny preset on a CPU (below; docs/training.md, "Reliability");
other networks and a GPU's allocator differ, so it is an estimate, meant to catch a
``--num-envs 100000`` before it allocates, not to plan a machine to the last gigabyte.

The estimate cannot see what an encoder keeps for its backward pass beyond a multiple of its
input: the ViT encoder resizes a 64 px view to 224 px and keeps 197 tokens x 12 blocks, and the
cpu protocol's ViT row (600-sample minibatches) asked XLA for one 43.9 GB buffer while the
estimate said 1.6 GB. So once the program is compiled, ``compiled_footprint`` reads the buffers
XLA's buffer assignment gave it (``Compiled.memory_analysis()``: arguments, outputs, the peak of
the temporaries) and ``check_memory`` is applied to that too, before the first update runs.
"""

from __future__ import annotations

import dataclasses
import math
import os

import jax
import numpy as np

from fsaavn_jax.cli_errors import UsageError

# Fitted to the peak RSS of the tiny preset (2 updates, jax 0.10.2 on CPU): 1.34 GB at 16
# environments, 5.9 GB at 256, i.e. 19 MB per environment of 32 steps of 52 kB observations:
# 11.4 x the rollout's observation bytes, of which the rollout itself is 1.
ACTIVATION_FACTOR = 10.0
# The Python process, JAX/XLA runtime and compiled code on a CPU, before any training array
# (the same fit's intercept: 1.04 GB).
BASE_BYTES = 1.0e9


def tree_bytes(tree) -> int:
    """Bytes of a pytree of arrays or ``ShapeDtypeStruct``s."""
    return int(sum(math.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree)))


@dataclasses.dataclass(frozen=True)
class Estimate:
    state: int  # bytes of the runner state (all members)
    rollout: int  # the rollout's transitions
    activations: int  # one minibatch's backward pass
    base: int

    @property
    def total(self) -> int:
        return 2 * self.state + self.rollout + self.activations + self.base

    def describe(self) -> str:
        return (f"about {_gb(self.total)}: state {_gb(self.state)} (x2), rollout {_gb(self.rollout)}, "
                f"backward pass {_gb(self.activations)}, runtime {_gb(self.base)}")


def estimate(like, num_steps: int, num_minibatches: int) -> Estimate:
    """The estimate for the abstract runner state ``like``. A leading member axis (seeds,
    sweep variants), if any, is in its shapes, so every figure covers all members."""
    obs = tree_bytes(like.obs)  # [members..., E, ...]: one observation of every environment
    envs = math.prod(like.first.shape)  # bool[members..., E]
    # Per transition and env, besides the observation: first, action, log_prob, value, reward,
    # done and the measurements, 4 bytes or less each.
    rollout = num_steps * (obs + 64 * envs)
    activations = int(ACTIVATION_FACTOR * num_steps * obs / num_minibatches)
    return Estimate(state=tree_bytes(like), rollout=int(rollout), activations=activations, base=int(BASE_BYTES))


@dataclasses.dataclass(frozen=True)
class CompiledFootprint:
    """The buffers of a compiled program, from XLA's buffer assignment (bytes)."""

    arguments: int
    outputs: int
    aliased: int  # outputs written into donated arguments: counted once
    temporaries: int  # the peak of the buffers live inside the program
    base: int

    @property
    def total(self) -> int:
        return self.arguments + self.outputs - self.aliased + self.temporaries + self.base

    def describe(self) -> str:
        return (f"{_gb(self.total)} once compiled: XLA's temporaries {_gb(self.temporaries)}, arguments "
                f"{_gb(self.arguments)}, outputs {_gb(self.outputs)}, runtime {_gb(self.base)}")


def compiled_footprint(compiled) -> CompiledFootprint | None:
    """The footprint of a ``jax.stages.Compiled``; None where the backend does not report one."""
    try:
        stats = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - a backend without the analysis: nothing to check
        return None
    if stats is None:
        return None
    return CompiledFootprint(arguments=int(stats.argument_size_in_bytes), outputs=int(stats.output_size_in_bytes),
                             aliased=int(stats.alias_size_in_bytes), temporaries=int(stats.temp_size_in_bytes),
                             base=int(BASE_BYTES))


def device_memory() -> tuple[str, int | None, int | None]:
    """(what, total bytes, available bytes) of the memory the default device computes in."""
    dev = jax.devices()[0]
    if dev.platform != "cpu":
        stats = dev.memory_stats() or {}
        limit = stats.get("bytes_limit")
        used = stats.get("bytes_in_use", 0)
        return f"{dev.device_kind} memory", limit, None if limit is None else limit - used
    total = avail = None
    try:
        with open("/proc/meminfo") as fh:
            info = {ln.split(":")[0]: int(ln.split()[1]) * 1024 for ln in fh if ln.split()[1:2]}
        total, avail = info.get("MemTotal"), info.get("MemAvailable")
    except (OSError, ValueError, IndexError):
        try:
            total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            pass
    return "the machine's memory", total, avail


def _gb(n: int) -> str:
    return f"{n / 1e9:.1f} GB"


def check_memory(est: Estimate | CompiledFootprint, scale_flags: str, log=print,
                 advice: str = "use smaller values") -> None:
    """Refuse (``UsageError``) a program whose estimate (or compiled footprint) exceeds the
    device's memory; warn (through ``log``) when it exceeds 80 % of what is available now.
    ``scale_flags`` names the flags that set the size, ``advice`` what to do with them."""
    what, total, avail = device_memory()
    need = est.total
    if total is not None and need > total:
        raise UsageError(f"{scale_flags}: the training program needs {est.describe()}; more than "
                         f"{what} ({_gb(total)}); {advice} (or --no-memory-check to try anyway)")
    if avail is not None and need > 0.8 * avail:
        log(f"warning: the training program needs {est.describe()}; {_gb(avail)} of {what} is free now")
