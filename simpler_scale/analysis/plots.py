"""The figures' common parts: one way to draw and save a figure, one grouped-bar chart, one form of error bars.

Every bar figure (``compare.png``'s two panels, ``auroc.png``, the sweep's ``table.png``) is ``grouped_bars``: one
group of bars per category, one bar per series in each group, each with its error bar.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from simpler_scale.analysis.stats import wilson_interval

DPI = 120


class Bars(NamedTuple):
    """One series of a grouped-bar chart: a bar per category, with its error below and above the bar's height."""

    label: str
    heights: Sequence[float]
    below: Sequence[float]
    above: Sequence[float]
    colour: str


def error_bars(below, above) -> np.ndarray:
    """matplotlib's (2, N) ``yerr``: non-negative and finite (a bar without data gets none; a percentile interval
    need not contain its estimate)."""
    return np.clip(np.nan_to_num(np.asarray([below, above], dtype=float), nan=0.0), 0.0, None)


def success_bars(label: str, colour: str, outcomes: Sequence[pd.Series]) -> Bars:
    """Each outcome series' success rate (%) with its Wilson 95 % interval."""
    rates, below, above = [], [], []
    for series in outcomes:
        series = series.astype(bool)
        low, high = wilson_interval(int(series.sum()), len(series))
        rate = series.mean() if len(series) else math.nan
        rates.append(100 * rate)
        below.append(100 * (rate - low))
        above.append(100 * (high - rate))
    return Bars(label, rates, below, above, colour)


@contextmanager
def saved_figure(path: Path, rows: int = 1, columns: int = 1, *, figsize: tuple[float, float]) -> Iterator[Any]:
    """A figure with a ``rows`` × ``columns`` array of axes to draw on, laid out and saved to ``path`` on leaving."""
    import matplotlib  # deferred: a heavy dependency, needed only when a figure is written

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the headless backend

    figure, axes = plt.subplots(rows, columns, figsize=figsize, squeeze=False)
    try:
        yield axes
        figure.tight_layout()
        figure.savefig(path, dpi=DPI)
    finally:
        plt.close(figure)


def grouped_bars(axis: Any, categories: Sequence[str], series: Sequence[Bars]) -> None:
    """Draws one group of bars per category on ``axis``, the series side by side, and labels the groups."""
    width = 0.8 / len(series)
    for index, bars in enumerate(series):
        positions = [t + (index - (len(series) - 1) / 2) * width for t in range(len(categories))]
        axis.bar(positions, bars.heights, width, yerr=error_bars(bars.below, bars.above), capsize=3,
                 label=bars.label, color=bars.colour)
    axis.set_xticks(range(len(categories)), categories)
