"""Figures of an offline simulation in the style of seed 000's Figures 4-7 (PNG, Agg backend).

Each function takes plain arrays (passages × segments, track chainage order), draws one line
per passage with a legend and writes one PNG; nothing is shown on a display. Seed 000:

- Figure 4: lubricant on the first flange-contact wheel along the whole track, the left
  rail positive and the right rail negative (``track_lubricant``);
- Figures 5a/5b (and 7a/7b for the scenario lubricated by the first train only): the first
  and the last flange-contact wheel's lubricant near the first lubrication point
  (``detail``);
- Figure 6: the friction coefficient the first wheel met in that detail (``detail``).
"""

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

FloatArray = npt.NDArray[np.float64]

FIGSIZE_IN = (10.0, 4.5)
DPI = 110
MAX_LEGEND_ENTRIES = 12
"""Above this many passages only every k-th passage is named in the legend."""


def _colours(count: int) -> list[tuple[float, float, float, float]]:
    cmap = matplotlib.colormaps["viridis"]
    return [cmap(x) for x in np.linspace(0.0, 0.9, max(count, 1))]


def _labelled(index: int, count: int) -> bool:
    step = max(1, int(np.ceil(count / MAX_LEGEND_ENTRIES)))
    return index % step == 0 or index == count - 1


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def track_lubricant(
    path: Path,
    chainage_m: FloatArray,
    left_mg: FloatArray,
    right_mg: FloatArray,
    labels: Sequence[str],
    title: str,
) -> Path:
    """Seed 000 Figure 4: first flange-contact wheel's lubricant (mg), left +, right −."""
    fig, ax = plt.subplots(figsize=FIGSIZE_IN)
    count = len(labels)
    for k, colour in enumerate(_colours(count)):
        name = labels[k] if _labelled(k, count) else None
        ax.plot(chainage_m, left_mg[k], color=colour, lw=0.9, label=name)
        ax.plot(chainage_m, -right_mg[k], color=colour, lw=0.9)
    ax.axhline(0.0, color="0.3", lw=0.6)
    ax.set_xlabel("track chainage (m)")
    ax.set_ylabel("lubricant on wheel (mg)\nleft rail + / right rail −")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize="small", ncols=2)
    ax.grid(True, alpha=0.3)
    return _save(fig, path)


def detail(
    path: Path,
    chainage_m: FloatArray,
    values: FloatArray,
    labels: Sequence[str],
    window_m: tuple[float, float],
    ylabel: str,
    title: str,
    ylim: tuple[float, float] | None = None,
) -> Path:
    """Seed 000 Figures 5-7: one wheel's record (one row per passage) within ``window_m``."""
    inside = (chainage_m >= window_m[0]) & (chainage_m <= window_m[1])
    fig, ax = plt.subplots(figsize=FIGSIZE_IN)
    count = len(labels)
    for k, colour in enumerate(_colours(count)):
        name = labels[k] if _labelled(k, count) else None
        ax.plot(chainage_m[inside], values[k, inside], color=colour, lw=1.0, label=name)
    ax.set_xlim(*window_m)
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.set_xlabel("track chainage (m)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize="small", ncols=2)
    ax.grid(True, alpha=0.3)
    return _save(fig, path)
