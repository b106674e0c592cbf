"""Memory of ``--audio table`` with several training processes on one machine: mapped against copied.

    python experiments/bench_table_memory.py                      # 2 processes, the smallest scene
    python experiments/bench_table_memory.py --processes 2 --num-scenes 9 --dtype float16   # the cpu protocol's

Every process loads the procedural training scenes' spectrogram tables (Telephone) from the cache
the way training does (``procedural_host_table``), and all hold them at once while each reads its
own ``/proc/self/smaps_rollup``: ``Rss`` (pages it touches, shared ones counted in full), ``Pss``
(shared pages divided among the processes that map them) and ``Anonymous`` (its private memory).
Two modes, one after the other in the same run:

* ``mapped``: the code path of training, the tables' values memory-mapped from the cache files
  (``spectrogram_table.read_table``), so the processes share one copy in the page cache;
* ``copied``: the same tables, each process copying the values into its own memory (what every
  process held before the tables were mapped).

It prints one JSON line per mode with the per-process figures and their sums, and a last line with
the ratio of the two modes' summed ``Pss``. The tables must be in the cache (a training run with
``--audio table``, or ``build_audio_tables.py``, builds them): a missing table is built by the first
process, which the ``build_s`` field then shows.
"""

from __future__ import annotations

import argparse
import gc
import json
import multiprocessing as mp
import os
import time


def smaps_rollup() -> dict[str, int]:
    """Rss, Pss and Anonymous of this process, bytes (Linux)."""
    out = {}
    with open("/proc/self/smaps_rollup") as f:
        for line in f:
            key, _, rest = line.partition(":")
            if key in ("Rss", "Pss", "Anonymous"):
                out[key] = int(rest.split()[0]) * 1024
    return out


def worker(args, mode: str, conn) -> None:
    from fsaavn_jax.audio.procedural_table import procedural_host_table
    from fsaavn_jax.scenes import SceneBank, load_procedural

    import numpy as np

    scenes = load_procedural("replica", "train", image_size=16, num_scenes=None)
    scenes = sorted(scenes, key=lambda p: p.scene.num_nodes)[:args.num_scenes]  # the smallest first
    bank = SceneBank.stack([p.scene for p in scenes])
    t0 = time.perf_counter()
    table = procedural_host_table(scenes, bank, "telephone", "train", dtype=args.dtype, log=lambda _: None)
    load_s = time.perf_counter() - t0
    values = table.store.values
    if mode == "copied":
        values = [np.array(v) for v in values]
        del table  # and with it the memory maps: the process holds only its copy, as before the maps
        gc.collect()
    for v in values:  # touch every page, as serving a whole training run eventually does
        v.reshape(-1)[:: 4096 // v.itemsize].sum()
    conn.send({"load_s": round(load_s, 1), "nodes": [p.scene.num_nodes for p in scenes],
               "table_bytes": int(sum(v.nbytes for v in values))})
    conn.recv()  # every process holds its tables now
    conn.send(smaps_rollup())
    conn.recv()


def run_mode(args, mode: str) -> dict:
    ctx = mp.get_context("spawn")
    pipes, procs = [], []
    for _ in range(args.processes):
        parent, child = ctx.Pipe()
        p = ctx.Process(target=worker, args=(args, mode, child))
        p.start()
        pipes.append(parent)
        procs.append(p)
    loaded = [c.recv() for c in pipes]
    for c in pipes:
        c.send("measure")
    mem = [c.recv() for c in pipes]
    for c in pipes:
        c.send("exit")
    for p in procs:
        p.join()
    gb = lambda n: round(n / 2**30, 2)  # noqa: E731
    return {"bench": "table_memory", "mode": mode, "processes": args.processes, "dtype": args.dtype,
            "nodes": loaded[0]["nodes"], "table_gb_per_process": gb(loaded[0]["table_bytes"]),
            "load_s": [m["load_s"] for m in loaded],
            "rss_gb": [gb(m["Rss"]) for m in mem], "pss_gb": [gb(m["Pss"]) for m in mem],
            "anonymous_gb": [gb(m["Anonymous"]) for m in mem],
            "sum_rss_gb": gb(sum(m["Rss"] for m in mem)), "sum_pss_gb": gb(sum(m["Pss"] for m in mem)),
            "sum_anonymous_gb": gb(sum(m["Anonymous"] for m in mem))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--processes", type=int, default=2, help="training-like processes holding the tables at once")
    ap.add_argument("--num-scenes", type=int, default=1, help="the smallest N of the 9 Replica-like training scenes")
    ap.add_argument("--dtype", default="float16", choices=["uint8", "float16", "float32"],
                    help="table storage (cpu protocol: float16)")
    args = ap.parse_args()
    if args.processes < 1 or not 1 <= args.num_scenes <= 9:
        ap.error("--processes must be at least 1 and --num-scenes 1 to 9")
    lines = [run_mode(args, mode) for mode in ("mapped", "copied")]
    for line in lines:
        print(json.dumps(line), flush=True)
    print(json.dumps({"bench": "table_memory", "copied_over_mapped_sum_pss": round(
        lines[1]["sum_pss_gb"] / max(lines[0]["sum_pss_gb"], 1e-9), 2), "load_average": os.getloadavg()}))


if __name__ == "__main__":
    main()
