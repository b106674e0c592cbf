"""Test-wide settings."""

import jax
import pytest


@pytest.fixture(autouse=True, scope="session")
def _scene_and_compile_caches_in_tmp(tmp_path_factory):
    """Generated scenes are cached under a temporary directory, never in the user's cache; and
    compiled programs too, so that tests which build the same training program again (resume,
    interrupt) compile it once."""
    mp = pytest.MonkeyPatch()
    mp.setenv("FSAAVN_CACHE", str(tmp_path_factory.mktemp("scene-cache")))
    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("xla-cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    yield
    mp.undo()


@pytest.fixture(scope="session")
def experiment():
    """``experiment("paper_tables")``: a script of ``experiments/`` loaded as a module (the folder is
    not a package, and putting it on ``sys.path`` would leak into every other test)."""
    import importlib.util
    import os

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
