#!/usr/bin/env bash
# The tests marked slow (outside CI): PPO learning on the tiny preset, sharded training, the 200-variant model
# product, evaluation end to end, the fusion-sweep equivalences (tests/test_sweep.py, about 5 minutes); about
# 15-20 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
exec pytest -m slow -o addopts="" "$@"
