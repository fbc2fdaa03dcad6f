"""Helpers shared by experiments: fits and their labels."""
from __future__ import annotations

import numpy as np


def linear_fit(x, y) -> dict:
    """Least-squares y = slope·x + intercept, with R². None (null in JSON, which has no NaN)
    where there is no line: fewer than two points, or x without spread; R² None where y has
    no spread."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if len(x) < 2 or np.ptp(x) == 0:
        return {"slope": None, "intercept": None, "r2": None, "n": len(x)}
    slope, intercept = np.polyfit(x, y, 1)
    resid = y - (slope * x + intercept)
    ss_tot = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - float((resid ** 2).sum()) / ss_tot if ss_tot > 0 else None
    return {"slope": float(slope), "intercept": float(intercept), "r2": r2, "n": int(len(x))}


def line_label(slope: float | None, intercept: float | None, var: str) -> str:
    """'0.78·d − 0.80' style text of a fitted line (of :func:`linear_fit`, which may have none)."""
    if slope is None:
        return "no line (fewer than two distinct points)"
    sign = "−" if intercept < 0 else "+"
    return f"{slope:.2f}·{var} {sign} {abs(intercept):.2f}"


def r2_text(r2: float | None) -> str:
    """R² as printed: three decimals, or 'undefined' (no line, or y without spread)."""
    return "undefined" if r2 is None else f"{r2:.3f}"


def plot_fit(ax, fit: dict, xs, variable=lambda x: x, **style) -> None:
    """Draw the line of :func:`linear_fit` ``fit`` over ``xs``, if it has one; ``variable``
    is what the fit was made against, as a function of ``xs`` (``np.sqrt`` for a fit on √N)."""
    if fit["slope"] is not None:
        ax.plot(xs, fit["slope"] * variable(np.asarray(xs, float)) + fit["intercept"], **style)
