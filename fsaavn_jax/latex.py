"""LaTeX for the result tables: escaping text, and the metric headers the paper's tables print."""

from __future__ import annotations

from fsaavn_jax.metrics import HIGHER_IS_BETTER


def escape(s: str) -> str:
    """``s`` with LaTeX's special characters in table text escaped (``_ % & #``)."""
    return s.replace("_", "\\_").replace("%", "\\%").replace("&", "\\&").replace("#", "\\#")


def metric_header(m: str) -> str:
    """``SPLT ($\\uparrow$)``: the metric and which way is better, with R_mean as the paper writes it."""
    arrow = "\\uparrow" if HIGHER_IS_BETTER[m] else "\\downarrow"
    name = "$R_{mean}$" if m == "R_mean" else m
    return f"{name} (${arrow}$)"
