"""Model throughput: forward and forward+backward samples/s per fusion and encoder, native conv
against im2col, at B=160 and B=640 (the issue's benchmark). One line per configuration.

    python experiments/bench_models.py                            # every fusion and encoder
    python experiments/bench_models.py --fusion fsa concat --encoder cnn --batch 160
    python experiments/bench_models.py --bench-fsa                # FSA direct vs moment form

The implementation lives in ``python -m fsaavn_jax.models --bench``; this script runs it with the
benchmark switched on, so that all the project's benchmarks are found under experiments/. Before
jax starts it sets the allocator tunables and the YNN reduction fix (``runtime_flags.py``;
``--no-malloc-tunables``, ``--no-ynn-reduce-fix`` to run without) and prints them first.
"""

import json
import sys

if __name__ == "__main__":
    from runtime_flags import describe, prepare

    prepare()  # before jax is imported
    print(json.dumps(describe()), flush=True)

from fsaavn_jax.models.__main__ import main  # noqa: E402

if __name__ == "__main__":
    args = sys.argv[1:]
    if "--bench" not in args and "--bench-fsa" not in args and "--summary" not in args:
        args = ["--bench", *args]
    main(args)
