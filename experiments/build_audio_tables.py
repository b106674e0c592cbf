"""Build (or check) the precomputed audio tables a protocol's ``--audio table`` rows train on.

    python experiments/build_audio_tables.py --protocol cpu            # build what is missing
    python experiments/build_audio_tables.py --protocol cpu --dry-run  # which tables, build nothing

A table row builds its training scenes' tables on first use anyway (``runs.build_env``); building
them beforehand, in its own process, keeps that cost out of the first row's training time and lets
it run beside other work. The tables are built exactly as training builds them (the same
``build_env`` call on the protocol's train flags), so training finds them in the cache
(``~/.cache/fsaavn_jax`` or ``$FSAAVN_CACHE``). Prints the per-spectrogram build time.

Processes started together share the build, each scene built by one of them (its build is
claimed, ``procedural_table.scene_tables``): on a 2-core machine ``taskset -c 0 python
experiments/build_audio_tables.py & taskset -c 1 python experiments/build_audio_tables.py``, or
``paper_tables.py --workers 2`` on table rows, whose workers build the tables on first use.
"""

from __future__ import annotations

import argparse
import sys
import time

from fsaavn_jax import protocol as protocols


def table_configs(proto) -> dict[tuple, dict]:
    """The distinct (env, split, dtype) table settings of the protocol's table rows -> train fields."""
    out = {}
    for table in protocols.TABLES:
        for row in proto.rows(table):
            if row.audio == "table" and not row.random:
                cfg = proto.train_config(row)
                out.setdefault((row.env, row.split, cfg.get("table_dtype", "uint8")), cfg)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python experiments/build_audio_tables.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--protocol", default="cpu", choices=sorted(protocols.PROTOCOLS), help="protocol (default: cpu)")
    ap.add_argument("--dry-run", action="store_true", help="print what would be built; build nothing")
    args = ap.parse_args(argv)
    proto = protocols.get(args.protocol)
    configs = table_configs(proto)
    if not configs:
        print(f"protocol {proto.name}: no row trains on audio tables")
        return 0
    from fsaavn_jax.runs import build_env
    from fsaavn_jax.train import parse_args

    for (env, split, dtype), cfg in configs.items():
        print(f"{env} / {split} / {dtype}: the training scenes' tables", file=sys.stderr)
        if args.dry_run:
            continue
        config = parse_args(protocols.as_flags(cfg))
        t0 = time.perf_counter()
        build_env(config, "train")
        print(f"{env} / {split} / {dtype}: ready in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
