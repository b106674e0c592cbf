"""``python -m fsaavn_jax.evaluate``."""

from fsaavn_jax.evaluate.cli import main

main()
