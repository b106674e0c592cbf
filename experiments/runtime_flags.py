"""Process settings the benchmarks run under, set before jax is imported, and printed.

``prepare()`` is called by the benchmark scripts first thing (``bench_train.py``,
``bench_models.py``, ``roofline.py``):

- **the allocator**: glibc's malloc returns the large buffers XLA's CPU runtime frees to the
  kernel and faults them back in on the next call (45-54k page faults per forward+backward of the
  policy, issue 14); ``GLIBC_TUNABLES`` with one arena, no mmap'd chunks and a huge trim threshold
  keeps them. glibc reads the tunables only when a process starts, so ``prepare()`` re-executes
  the script once with them set (``os.execve``, same arguments). Pass ``--no-malloc-tunables``, or
  set ``GLIBC_TUNABLES`` yourself (any value, even empty), to run without or with your own.
- **the YNNPACK reduction fusions**: jaxlib 0.10.2's YNNPACK-fused reductions can compute wrong
  values (jax issue 39103); ``--xla_cpu_experimental_ynn_fusion_type=-reduce`` turns them off
  (measured at no cost on this code, issue 14). It is appended to ``XLA_FLAGS`` unless the flags
  already name that option, or ``--no-ynn-reduce-fix`` is passed. It is set here, for the
  experiments, and not in ``fsaavn_jax/__init__.py``: an XLA flag the installed jaxlib does not
  know aborts the process, so a package-wide default would break other jaxlib versions.

``describe()`` is what every benchmark prints (a JSON line ``{"bench": "runtime", ...}``): the
XLA flags and ``GLIBC_TUNABLES`` in force, and whether ``prepare()`` re-executed the process.
"""

from __future__ import annotations

import os
import sys

MALLOC_TUNABLES = "glibc.malloc.arena_max=1:glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=68719476736"
YNN_REDUCE_FIX = "--xla_cpu_experimental_ynn_fusion_type=-reduce"
_REEXEC_MARK = "FSAAVN_BENCH_REEXECED"
OWN_FLAGS = ("--no-malloc-tunables", "--no-ynn-reduce-fix")


def prepare(argv: list[str] | None = None) -> list[str]:
    """Set the allocator tunables (re-executing once) and the YNN flag; return argv without
    this module's own flags (and, when ``argv`` is None, remove them from ``sys.argv`` so that
    argparse does not see them). Must run before ``import jax``."""
    own = argv is None
    argv = list(sys.argv if argv is None else argv)
    if "--no-ynn-reduce-fix" not in argv and "xla_cpu_experimental_ynn_fusion_type" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + YNN_REDUCE_FIX).strip()
    if ("--no-malloc-tunables" not in argv and "GLIBC_TUNABLES" not in os.environ
            and sys.platform.startswith("linux") and not os.environ.get(_REEXEC_MARK)):
        env = dict(os.environ, GLIBC_TUNABLES=MALLOC_TUNABLES, **{_REEXEC_MARK: "1"})
        sys.stdout.flush()
        os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)  # does not return
    rest = [a for a in argv if a not in OWN_FLAGS]
    if own:
        sys.argv[:] = rest
    return rest


def peer_env() -> dict:
    """The environment for a peer process (the PyTorch anchor): the caller's own, without the
    tunables ``prepare()`` added, so that the peer runs as it would from the shell."""
    env = dict(os.environ)
    if env.pop(_REEXEC_MARK, None):
        env.pop("GLIBC_TUNABLES", None)
    return env


def describe() -> dict:
    """The settings in force, for the benchmark's output."""
    return {
        "bench": "runtime",
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
        "GLIBC_TUNABLES": os.environ.get("GLIBC_TUNABLES", "(unset)"),
        "reexecuted_for_tunables": bool(os.environ.get(_REEXEC_MARK)),
    }
