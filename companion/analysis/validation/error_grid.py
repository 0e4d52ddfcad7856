"""The 3 × 3 grid of errors against truth with the filter's ±3σ, drawn alike by the paper experiment's figures
and the validations' (:func:`draw_error_grid` on matplotlib axes; :func:`save_error_grid`, the whole figure)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
# (row label, columns of err/sd, axis names): the order of the rows is the caller's
Groups = list[tuple[str, list[int], list[str]]]


def draw_error_grid(axes: Any, t: Array, err: Array, sd: Array, groups: Groups, lw: float = 1.0,
                    mark_s: float | None = None) -> None:  # fmt: skip
    """Each panel: ``err[:, i]`` over ``t`` inside ±3 ``sd[:, i]``; y limits from the errors and σ after 5 s
    (the start's transient would flatten the rest); ``mark_s``: a dotted line there (where scoring starts)."""
    late = t > 5.0
    for row, (label, idx, names) in enumerate(groups):
        for col, (i, name) in enumerate(zip(idx, names, strict=True)):
            ax = axes[row, col]
            ax.fill_between(t, -3 * sd[:, i], 3 * sd[:, i], color="tab:blue", alpha=0.15, label="±3σ")
            ax.plot(t, err[:, i], color="tab:red", lw=lw, label="error")
            ax.axhline(0, color="k", lw=0.5)
            if mark_s is not None:
                ax.axvline(mark_s, color="grey", lw=0.5, ls=":")
            ax.set_title(name, fontsize=9)
            if col == 0:
                ax.set_ylabel(label)
            if late.any():
                lim = max(np.percentile(np.abs(err[late, i]), 99) * 1.5, 3 * np.median(sd[late, i]), 1e-3)
                ax.set_ylim(-lim, lim)
        axes[row, 0].legend(loc="upper right", fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")


def save_error_grid(path: Path, t: Array, err: Array, sd: Array, groups: Groups, title: str, lw: float = 1.0,
                    mark_s: float | None = None) -> None:  # fmt: skip
    """The grid (:func:`draw_error_grid`) as a PNG figure of its own, titled ``title``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 3, figsize=(13, 8.5), sharex=True)
    draw_error_grid(axes, t, err, sd, groups, lw=lw, mark_s=mark_s)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
