"""``python -m fsaavn_jax.evaluate``: see ``evaluator.py`` (this package is being split into one file per concept)."""

from fsaavn_jax.evaluate.evaluator import *  # noqa: F401,F403
from fsaavn_jax.evaluate.evaluator import __doc__  # noqa: F401
