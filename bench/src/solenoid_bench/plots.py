"""Figures (PNG, matplotlib's Agg backend): one per benchmark figure, paper values on the same axes.

Where the paper gives a value, it is drawn in grey and labelled "paper (approx.)": the paper's
plots are not available as data, so only the values its text states are drawn (e.g. Fig. 12's
"more than -2 dB up to 10 Hz", Fig. 7's minimum of 0.12 um at 0.328 ms).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

PAPER_STYLE = dict(color="0.45", linestyle="--", linewidth=1.5)
GOAL_STYLE = dict(color="tab:green", alpha=0.12)
VARIANT_STYLE = {
    "impedance-kalman": dict(color="tab:blue", marker="o"),
    "impedance-direct": dict(color="tab:orange", marker="s"),
    "eq18-kalman": dict(color="tab:purple", marker="^"),
    "eq18-direct": dict(color="tab:red", marker="v"),
}
NONIDEAL_LINE = {"on": "-", "off": ":"}


def style(variant: str, nonideal: str = "on") -> dict:
    st: dict[str, Any] = dict(VARIANT_STYLE.get(variant, dict(color="k", marker=".")))
    st["linestyle"] = NONIDEAL_LINE.get(nonideal, "-")
    st.setdefault("markersize", 5)
    return st


def new(nrows: int = 1, ncols: int = 1, **kw):
    fig, ax = plt.subplots(nrows, ncols, figsize=kw.pop("figsize", (7.5, 4.6)), **kw)
    return fig, ax


def save(fig, path: Path, source: str = "") -> Path:
    if source:
        fig.text(0.995, 0.005, source, ha="right", va="bottom", fontsize=6, color="0.5")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
