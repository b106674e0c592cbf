"""Test-wide settings."""

import dataclasses
import json
import os

# The tests check values, shapes and equivalences of small programs, and most of their time is XLA
# compiling those programs. At LLVM's optimisation level 0 XLA compiles them several times faster
# (AV-WaN's network init: 19.5 s -> 4.8 s of CPU on a first-generation EPYC) and the fast suite
# takes 21.1 min there instead of 29.6 (README, "Tests"). It changes how LLVM optimises the code,
# not what XLA asks it to compute (its CPU fast-math stays off), and the suite passes at both
# levels (session 20 at 0, earlier sittings at the default). What runs long runs slower (the table builds of
# test_procedural_table.py, about 2x). Benchmarks (experiments/) and the slow tests
# (experiments/run_slow_tests.sh, FSAAVN_TEST_FULL_OPT=1) run at XLA's default level. It must be set
# before jax starts its backend, which it does at the first computation, after this file is read.
if os.environ.get("FSAAVN_TEST_FULL_OPT") != "1":
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
                               " --xla_llvm_disable_expensive_passes=true").strip()

import jax  # noqa: E402
import pytest


@pytest.fixture(autouse=True, scope="session")
def _scene_and_compile_caches_in_tmp(tmp_path_factory):
    """Generated scenes are cached under a temporary directory, never in the user's cache; and
    compiled programs too, so that tests which build the same training program again (resume,
    interrupt, another file's smoke run) compile it once. The xdist workers share both folders
    (their common temporary root): a scene or program one worker made, the other reads. Both are
    safe to share: scene files are written atomically, and jax reads a compile-cache entry that
    another worker is still writing as a miss (a warning, and it compiles)."""
    mp = pytest.MonkeyPatch()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = tmp_path_factory.getbasetemp().parent  # the run's folder above popen-gw0, popen-gw1
        scenes, programs = root / "scene-cache", root / "xla-cache"
        scenes.mkdir(exist_ok=True)
        programs.mkdir(exist_ok=True)
    else:
        scenes, programs = tmp_path_factory.mktemp("scene-cache"), tmp_path_factory.mktemp("xla-cache")
    mp.setenv("FSAAVN_CACHE", str(scenes))
    jax.config.update("jax_compilation_cache_dir", str(programs))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    yield
    mp.undo()


@pytest.fixture(scope="session")
def untrained_run():
    """``untrained_run(config)``: a run directory of the resolved TrainConfig ``config`` (under
    ``config.out``) holding its config.json and the checkpoint of update 0, without training."""

    def make(config) -> str:
        from fsaavn_jax.checkpoint import Checkpointer
        from fsaavn_jax.ppo import make_train
        from fsaavn_jax.runs import build

        run_dir = os.path.join(config.out, config.name)
        os.makedirs(run_dir)
        with open(os.path.join(run_dir, "config.json"), "w") as fh:
            json.dump(dataclasses.asdict(config), fh)
        env, env_params, policy, ppo, _ = build(config)
        ckpt = Checkpointer(run_dir)
        ckpt.save(0, make_train(ppo, env, env_params, policy).init(jax.random.PRNGKey(0)))
        ckpt.close()
        return run_dir

    return make


@pytest.fixture(scope="session")
def experiment():
    """``experiment("paper_tables")``: a script of ``experiments/`` loaded as a module (the folder is
    not a package, and putting it on ``sys.path`` would leak into every other test)."""
    import importlib.util

    folder = os.path.join(os.path.dirname(__file__), os.pardir, "experiments")
    loaded = {}

    def load(name: str):
        if name not in loaded:
            spec = importlib.util.spec_from_file_location(name, os.path.join(folder, f"{name}.py"))
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            loaded[name] = module
        return loaded[name]

    return load


@pytest.fixture(scope="session")
def store_seeds():
    """``store_seeds(results_dir, row, values, others=None)``: hand-made stored results, one
    ``eval-s<seed>.json`` per value under ``results_dir/<row key>/``, each seed's SRT the value and
    every other metric the value too, or ``others`` where given."""
    from fsaavn_jax.metrics import METRIC_NAMES

    def store(results_dir, row, values, others=None):
        d = results_dir / row.key
        d.mkdir(exist_ok=True)
        for seed, v in enumerate(values):
            metrics = {m: {"mean": v if others is None or m == "SRT" else others, "std": 0.0} for m in METRIC_NAMES}
            (d / f"eval-s{seed}.json").write_text(json.dumps({"metrics": metrics, "trials": []}))

    return store
