"""Scenes: the Scene contract, the SceneBank, and the scene sources."""

from fsaavn_jax.conventions import NUM_HEADINGS
from fsaavn_jax.scenes.ascii import builtin_scenes, from_ascii, parse_ascii
from fsaavn_jax.scenes.scene import Scene, SceneBank, SceneError
from fsaavn_jax.scenes.sets import CacheError, load_procedural

__all__ = [
    "CacheError",
    "NUM_HEADINGS",
    "Scene",
    "SceneBank",
    "SceneError",
    "builtin_scenes",
    "from_ascii",
    "load_procedural",
    "parse_ascii",
]
