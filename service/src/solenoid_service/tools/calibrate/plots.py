"""The calibration's figures: PNGs of the fits, drawn with matplotlib's object API.

matplotlib is an optional extra (``[plot]``): it is imported only inside these functions, each of
which first calls :func:`~...extras.require` (the command line does so before the run, so that a
missing library never costs a finished calibration). The figures are drawn on a
:class:`~matplotlib.figure.Figure` with the Agg canvas, never through ``pyplot``: a program that
embeds the tool keeps its own backend and global figure list. Each PNG is written to a temporary
name and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ...estimate.models import QuadraticCalibration
from ...extras import require
from .analysis import FitReport, PositionerReport, column, equilibrium_curve

PURPOSE = "the calibration PNG"


def _figure(figsize: tuple[float, float], dpi: int):
    require("matplotlib", PURPOSE)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str | Path) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, format="png")
    tmp.replace(path)


def plot_fit(report: FitReport, path: str | Path, *, title: str = "") -> None:
    """Two panels as PNG: x vs L (Fig. 4) and elastic force vs I_dc (Fig. 5), residuals annotated."""
    pts = report.points
    lh = column(pts, "inductance_h")
    cur = column(pts, "current_a")
    x = column(pts, "position_m")
    up = np.array([p.direction == "up" for p in pts])
    used, stop = report.used, report.at_stop
    cal = report.calibration

    fig = _figure((11.0, 4.6), 110)
    ax1, ax2 = fig.subplots(1, 2)

    # --- x(L): points, the fitted quadratic, the INFO quadratic, the table's rows.
    l_lo, l_hi = float(np.nanmin(lh[used])), float(np.nanmax(lh[used]))
    pad = 0.15 * (l_hi - l_lo)
    view = (l_lo - pad, l_hi + pad)
    q = report.quadratic
    lq = np.linspace(q.l_min_h, q.l_max_h, 200)
    ax1.plot(
        lq * 1e3,
        q.position_m(lq) * 1e3,
        "-",
        color="C0",
        label=f"fit: a={q.a_m_per_h2 * 1e-3:.4g} mm/mH², b={q.b_m_per_h:.4g} mm/mH, c={q.c_m * 1e3:.4g} mm",
    )
    if report.info is not None and isinstance(report.info.position, QuadraticCalibration):
        iq = report.info.position
        li = np.linspace(max(iq.l_min_h, view[0]), min(iq.l_max_h, view[1]), 200)
        if li.size and li[0] < li[-1]:
            ax1.plot(li * 1e3, iq.position_m(li) * 1e3, "--", color="0.4", label="INFO quadratic (nominal)")
    if report.table is not None:
        t = report.table
        for j, style, color in ((0, ":", "C2"), (t.current_a.size - 1, "-.", "C4")):
            row = t.position_m_table[j]
            ok = np.isfinite(row)
            ax1.plot(
                t.inductance_h[ok] * 1e3,
                row[ok] * 1e3,
                style,
                color=color,
                lw=1,
                label=f"table row |I| = {t.current_a[j] * 1e3:.0f} mA",
            )
    ax1.plot(lh[used & up] * 1e3, x[used & up] * 1e3, "^", color="C1", ms=6, label="sweep up")
    ax1.plot(lh[used & ~up] * 1e3, x[used & ~up] * 1e3, "v", color="C3", ms=6, label="sweep down")
    if stop.any():
        ax1.plot(lh[stop] * 1e3, x[stop] * 1e3, "x", color="k", ms=7, label="end stop (not fitted)")
    ax1.set_xlabel("inductance L at the carrier [mH]")
    ax1.set_ylabel("reference position x [mm]")
    ax1.set_title("position vs inductance (Eq. 20)")
    txt = [f"quadratic residual {report.quadratic_rms_m * 1e6:.2f} µm RMS"]
    if math.isfinite(report.table_rms_m):
        txt.append(f"table residual {report.table_rms_m * 1e6:.2f} µm RMS")
    if math.isfinite(report.info_rms_m):
        txt.append(f"INFO quadratic error {report.info_rms_m * 1e6:.1f} µm RMS")
    txt.append(f"written: {report.model_kind}")
    ax1.text(
        0.97,
        0.97,
        "\n".join(txt),
        transform=ax1.transAxes,
        ha="right",
        va="top",
        fontsize=8,
        bbox=dict(boxstyle="round", fc="white", ec="0.7"),
    )
    ax1.legend(loc="lower left", fontsize=7)
    ax1.grid(True, alpha=0.3)

    # --- Fig. 5: elastic force vs DC current.
    k = cal.spring_k_n_per_m
    f_pts = k * (cal.x0_m - x)
    ax2.plot(np.abs(cur[used & up]) * 1e3, f_pts[used & up] * 1e3, "^", color="C1", ms=6, label="sweep up")
    ax2.plot(np.abs(cur[used & ~up]) * 1e3, f_pts[used & ~up] * 1e3, "v", color="C3", ms=6, label="sweep down")
    if stop.any():
        ax2.plot(np.abs(cur[stop]) * 1e3, f_pts[stop] * 1e3, "x", color="k", ms=7, label="end stop (not fitted)")
    ic, fc = equilibrium_curve(cal.position, cal.alpha, k, cal.x0_m)
    ax2.plot(ic * 1e3, fc * 1e3, "-", color="C0", label=f"fit: α = {cal.alpha:.3f}, x0 = {cal.x0_m * 1e3:.3f} mm")
    if report.info is not None:
        ii, fi = equilibrium_curve(
            report.info.position, report.info.alpha, report.info.spring_k_n_per_m, report.info.x0_m
        )
        ax2.plot(
            ii * 1e3,
            fi * 1e3,
            "--",
            color="0.4",
            label=f"paper/INFO: α = {report.info.alpha:.3g}, x0 = {report.info.x0_m * 1e3:.3f} mm",
        )
    ax2.set_xlabel("DC current I_dc [mA]")
    ax2.set_ylabel("elastic force k(x0 − x) [mN]")
    ax2.set_title("static balance (Fig. 5): k(x0 − x) = (α/2)|dL/dx| I²")
    ax2.text(
        0.03,
        0.97,
        f"force residual {report.alpha.residual_rms_n * 1e3:.2f} mN RMS\n"
        f"(x0 fixed at INFO: α = {report.alpha_info_x0.alpha:.3f}, "
        f"{report.alpha_info_x0.residual_rms_n * 1e3:.2f} mN RMS)",
        transform=ax2.transAxes,
        ha="left",
        va="top",
        fontsize=8,
        bbox=dict(boxstyle="round", fc="white", ec="0.7"),
    )
    ax2.legend(loc="lower right", fontsize=7)
    ax2.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)


def plot_positioner(report: PositionerReport, path: str | Path, *, title: str = "") -> None:
    """PNG: the measured L(x) at every held current with the surface, and the residual over x."""
    fig = _figure((15.0, 4.6), 110)
    from matplotlib import colormaps

    m = report.model
    ax1, ax2, ax3 = fig.subplots(1, 3)
    cmap = colormaps["viridis"]
    top = max(float(np.nanmax(np.abs(report.current_a))), 1e-9)
    ok = np.isfinite(report.position_m)
    step = max(1, int(ok.sum() // 6000))
    sel = np.flatnonzero(ok)[::step]
    ax1.scatter(
        report.position_m[sel] * 1e3,
        report.inductance_h[sel] * 1e3,
        s=1,
        c=np.abs(report.current_a[sel]),
        cmap=cmap,
        vmin=0,
        vmax=top,
    )
    xg = np.linspace(m.x_min_m, m.x_max_m, 200)
    for lvl in report.levels:
        ia = abs(lvl.setpoint_a)
        ax1.plot(
            xg * 1e3,
            m.inductance_h_at(xg, min(ia, m.i_max_a)) * 1e3,
            color=cmap(ia / top),
            lw=1,
            label=f"{ia * 1e3:.0f} mA",
        )
    ax1.set_xlabel("reference position x (mm)")
    ax1.set_ylabel("carrier inductance L (mH)")
    ax1.set_title("measured (dots) and surface L(x, I)")
    ax1.legend(fontsize=7, ncol=2)
    ax2.scatter(
        report.position_m[sel] * 1e3,
        report.residual_m[sel] * 1e6,
        s=1,
        c=np.abs(report.current_a[sel]),
        cmap=cmap,
        vmin=0,
        vmax=top,
    )
    ax2.axhline(0, color="k", lw=0.5)
    ax2.set_xlabel("reference position x (mm)")
    ax2.set_ylabel("x_ref - x(L, I) (um)")
    ax2.set_title(
        f"per-cycle residual, RMS {report.fit.residual_rms_m * 1e6:.2f} um"
        + (f" (INFO quadratic: {report.info_rms_m * 1e6:.0f} um)" if math.isfinite(report.info_rms_m) else "")
    )
    lags, rms = report.lag_curve
    fin = np.isfinite(rms)
    ax3.plot(lags[fin] * 1e3, rms[fin] * 1e6)
    ax3.axvline(report.lag_s * 1e3, color="r", lw=0.8)
    ax3.set_xlabel("reference lag (ms)")
    ax3.set_ylabel("fit RMS (um)")
    ax3.set_title(f"time alignment: lag {report.lag_s * 1e3:.2f} ms")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
