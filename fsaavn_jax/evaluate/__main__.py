"""``python -m fsaavn_jax.evaluate``."""

from fsaavn_jax.evaluate.evaluator import main

main()
