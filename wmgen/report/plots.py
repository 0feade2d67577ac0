"""Matplotlib plots for the report (Agg backend, no display), returned as PNG data URIs.

Curves are 1-D arrays indexed by frame or step (NaN = no value at that step); bar plots
take category labels and one list of values per series.
"""

from __future__ import annotations

import base64
import io

import numpy as np

_SIZE = (6.4, 3.0)  # inches; at 90 dpi a plot is ~580 px wide and ~30-60 kB
_DPI = 90


def _figure():
    import matplotlib

    matplotlib.use("Agg")  # reports are written on headless machines
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=_SIZE, dpi=_DPI)
    return plt, fig, ax


def _uri(plt, fig) -> str:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=_DPI)
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def line_plot(
    curves: dict[str, np.ndarray], xlabel: str, ylabel: str, title: str,
    hline: tuple[float, str] | None = None, log: bool = False, symmetric: bool = False,
) -> str:
    """One line per named curve; ``hline`` = (y, label) threshold (mirrored at -y if symmetric)."""
    plt, fig, ax = _figure()
    for name, y in curves.items():
        y = np.asarray(y, dtype=np.float64)
        ax.plot(np.arange(len(y)), y, label=name, linewidth=1.2, marker="." if len(y) < 40 else None)
    if hline is not None:
        ax.axhline(hline[0], color="crimson", linestyle="--", linewidth=1, label=hline[1])
        if symmetric:
            ax.axhline(-hline[0], color="crimson", linestyle="--", linewidth=1)
    if log:
        finite = [np.nanmin(np.asarray(y, np.float64)) for y in curves.values() if np.isfinite(y).any()]
        if finite and min(finite) > 0:
            ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    if curves:
        ax.legend(fontsize=7, ncol=2 if len(curves) > 4 else 1, loc="best")
    return _uri(plt, fig)


def bar_plot(
    categories: list[str], series: dict[str, list[float | None]], ylabel: str, title: str,
    hline: float | None = None,
) -> str:
    """Grouped bars: one group per category, one bar per series (None = no bar)."""
    plt, fig, ax = _figure()
    n = max(1, len(series))
    width = 0.8 / n
    x = np.arange(len(categories))
    for i, (name, vals) in enumerate(series.items()):
        v = np.array([np.nan if a is None else float(a) for a in vals])
        ax.bar(x + (i - (n - 1) / 2) * width, v, width, label=name)
    if hline is not None:
        ax.axhline(hline, color="crimson", linestyle="--", linewidth=1, label="threshold")
    ax.set_xticks(x)
    ax.set_xticklabels(categories, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    return _uri(plt, fig)
