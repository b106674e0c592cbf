"""What CPU a measurement ran on, in one line, for result files and benchmark output.

Machines of the same nominal size run this project at rates up to 2x apart (docs/results-log.md:
2-core VMs with a Zen 4 EPYC, a Xeon with AMX, and a first-generation EPYC with AVX2 only), and
their ``model name`` alone can be the same ("AMD EPYC"), so the family/model numbers and the
widest vector extension are recorded with every rate.
"""

from __future__ import annotations

import os

# Widest first: the first one the CPU has is the one named.
VECTOR_EXTENSIONS = ("amx_tile", "avx512_bf16", "avx512f", "avx2", "avx", "sse4_2")


def cpu_description(cpuinfo: str = "/proc/cpuinfo", cpus: int | None = None) -> str:
    """e.g. "AMD EPYC (family 23 model 1, avx2, 1 of 2 CPUs)": the CPUs this process may use (one
    when pinned, ``taskset -c K``; ``cpus`` to describe a process that would have that many) of the
    machine's; "unknown CPU (...)" where ``cpuinfo`` cannot be read (not Linux)."""
    usable = cpus or (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())
    share = f"{usable} of {os.cpu_count()} CPUs"
    fields: dict[str, str] = {}
    try:
        with open(cpuinfo) as fh:
            for line in fh:
                if not line.strip():
                    break  # the first processor's block is enough
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    if "model name" not in fields:
        return f"unknown CPU ({share})"
    flags = set(fields.get("flags", "").split())
    ext = next((e for e in VECTOR_EXTENSIONS if e in flags), "no vector extension listed")
    return (f"{fields['model name']} (family {fields.get('cpu family', '?')} model {fields.get('model', '?')}, "
            f"{ext}, {share})")
