#!/usr/bin/env bash
# The tests marked slow (outside CI): PPO learning on the tiny preset, sharded training, the 200-variant model
# product, evaluation end to end, the fusion-sweep equivalences (tests/test_sweep.py, about 5 minutes): about
# 15-20 minutes on 2 cores; plus the AV-WaN and CMHM tiny-room learning checks (tests/test_agents.py, 160 updates
# each, not yet timed on an idle machine: expect an hour or more each). Pass -k to pick, e.g.
# experiments/run_slow_tests.sh -k "not learning_check".
# The fast suite compiles at XLA's optimisation level 0 (tests/conftest.py); these run the programs as
# training compiles them, which also keeps one set of tests on the code users run.
set -euo pipefail
cd "$(dirname "$0")/.."
FSAAVN_TEST_FULL_OPT=1 exec pytest -m slow -o addopts="" "$@"
