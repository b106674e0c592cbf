"""The one-line CPU description recorded with every rate (fsaavn_jax/machine.py)."""

from __future__ import annotations

import os

from fsaavn_jax.machine import cpu_description

ZEN1 = """processor\t: 0
vendor_id\t: AuthenticAMD
cpu family\t: 23
model\t\t: 1
model name\t: AMD EPYC
flags\t\t: fpu sse4_2 avx avx2 fma

processor\t: 1
model name\t: something else
"""


def test_cpu_description_names_family_model_and_widest_vector_extension(tmp_path):
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    cpus = f"{usable} of {os.cpu_count()} CPUs"
    path = tmp_path / "cpuinfo"
    path.write_text(ZEN1)
    assert cpu_description(str(path)) == f"AMD EPYC (family 23 model 1, avx2, {cpus})"
    path.write_text(ZEN1.replace("avx2 fma", "avx2 avx512f avx512_bf16"))
    assert cpu_description(str(path)) == f"AMD EPYC (family 23 model 1, avx512_bf16, {cpus})"
    assert cpu_description(str(tmp_path / "missing")) == f"unknown CPU ({cpus})"
    assert cpu_description().endswith(f"{cpus})")  # this machine's, whatever it is
