"""Plant benchmark and the paper's Fig. 4 / Fig. 5 reproduced by the simulator.

Speed: one :class:`solenoid_sim.Hardware` with every non-ideality on, driven unpaced with a DC drive
plus the 3 V, 1 kHz carrier (the board's usual waveform) in 1 ms and 10 ms blocks, the ``free``
scenario's external input computed per block as the firmware does; the figure is simulated time
divided by wall time (best of ``--repeat``), written to ``bench/results/plant.json``.

Figures (``--figures``): Fig. 4, the 1 kHz inductance an LCR meter reads at fixed gaps
(:func:`solenoid_sim.plant.measure_impedance`: 3 V, 1 kHz, gap held by prescribed motion) beside
the paper's quadratic (Eq. 20, Table 1); Fig. 5, the elastic force ``k(x0 - x)`` at simulated DC
equilibria (:func:`solenoid_sim.plant.measure_equilibrium`) against the DC current, beside the
paper's curve ``F = (alpha/2)|dL/dx| i^2`` with Eq. 21, evaluated at its own equilibrium gap.

Usage::

    python bench/bench_plant.py                      # speed only
    python bench/bench_plant.py --figures            # speed and docs/figures/fig4,fig5
    python bench/bench_plant.py --figures --no-bench --out-dir /tmp/figs
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
try:
    import solenoid_sim  # noqa: F401
except ImportError:  # pragma: no cover - running from a source tree without the package installed
    sys.path.insert(0, str(ROOT / "device_sim" / "src"))

from solenoid_sim import Hardware, Nonidealities, load_profile, load_scenario  # noqa: E402
from solenoid_sim.plant import measure_equilibrium, measure_impedance  # noqa: E402


def bench_speed(seconds: float, block_ms: float, repeat: int) -> dict:
    """Best simulated/wall ratio of ``repeat`` runs of ``seconds`` simulated in ``block_ms`` blocks."""
    profile = load_profile()
    scenario = load_scenario("free")
    best = best_cpu = float("inf")
    for _ in range(repeat):
        hw = Hardware(profile, Nonidealities(), seed=1)
        n_dac = int(round(block_ms * 1e-3 / hw.dac_period_s))
        n_blocks = int(round(seconds / (n_dac * hw.dac_period_s)))
        w = 2 * np.pi * 1000.0
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_blocks):
            t_dac = hw.t_s + np.arange(n_dac) * hw.dac_period_s
            ext = scenario.external(hw.sample_times_s(n_dac * hw.dac_oversample))
            hw.step(1.6 + 3.0 * np.sin(w * t_dac), ext)
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    sim_s = n_blocks * n_dac * hw.dac_period_s
    ticks = n_blocks * n_dac * hw.dac_oversample
    # Wall time is the figure asked for; CPU time is what this process used (the difference is
    # other load on the machine).
    return {
        "block_ms": block_ms,
        "simulated_s": sim_s,
        "wall_s": best,
        "realtime_factor": sim_s / best,
        "ns_per_adc_tick": best / ticks * 1e9,
        "cpu_s": best_cpu,
        "realtime_factor_cpu": sim_s / best_cpu,
    }


def first_call_s() -> float:
    """Import plus first step in a fresh interpreter: the numba cache load (or compile, if cold)."""
    import subprocess

    code = (
        "import time; t=time.perf_counter(); import numpy as np; from solenoid_sim import Hardware; "
        "Hardware('ds05a').step(np.zeros(10)); print(time.perf_counter()-t)"
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "device_sim" / "src"), env.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    return float(out.stdout.strip().splitlines()[-1])


def fig4_data(profile) -> dict:
    x = np.linspace(0.0, 5e-3, 21)
    w = 2 * np.pi * 1000.0
    z = np.array([measure_impedance(profile, xi, f_hz=1000.0, amplitude_v=3.0) for xi in x])
    l_sim = z.imag / w
    l_quad = profile.stored_calibration.inductance_h(x)
    return {
        "position_m": x.tolist(),
        "l_lcr_h": l_sim.tolist(),
        "r_lcr_ohm": z.real.tolist(),
        "l_quadratic_h": l_quad.tolist(),
        "l_dc_true_h": profile.inductance_h(x).tolist(),
        "max_abs_deviation": float(np.max(np.abs(l_sim / l_quad - 1.0))),
    }


def _paper_force(profile, i_a: np.ndarray) -> np.ndarray:
    """Fig. 5 curve: F = (alpha/2)|dL/dx(x)| i^2 at x = x0 - F/k (Eq. 21), solved by bisection."""
    cal, me = profile.stored_calibration, profile.mechanics
    out = []
    for i in i_a:
        lo, hi = 0.0, me.spring_k_n_per_m * me.x0_m  # F in [0, k x0]: the gap in [0, x0]
        for _ in range(80):
            f = 0.5 * (lo + hi)
            g = cal.magnetic_force_n(i, me.x0_m - f / me.spring_k_n_per_m) - f
            lo, hi = (f, hi) if g > 0 else (lo, f)
        out.append(0.5 * (lo + hi))
    return np.array(out)


def fig5_data(profile) -> dict:
    me = profile.mechanics
    currents = np.linspace(0.01, 0.13, 13)  # pull-in of the true model at 0.138 A
    r20 = profile.electrical.resistance_ohm
    res = {}
    for label, ni in (("default", Nonidealities()), ("no_friction", Nonidealities().replace(coulomb_friction=False))):
        pts = [measure_equilibrium(profile, i * r20, nonideal=ni) for i in currents]
        res[label] = {
            "current_a": [p[0] for p in pts],
            "elastic_force_n": [me.spring_k_n_per_m * (me.x0_m - p[1]) for p in pts],
        }
    i_line = np.linspace(0.0, 0.132, 100)
    res["paper"] = {"current_a": i_line.tolist(), "elastic_force_n": _paper_force(profile, i_line).tolist()}
    return res


def make_figures(out_dir: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    profile = load_profile()
    out_dir.mkdir(parents=True, exist_ok=True)
    d4 = fig4_data(profile)
    x_mm = np.array(d4["position_m"]) * 1e3
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(6.4, 6.0), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    xq = np.linspace(0, 5e-3, 200)
    ax.plot(
        xq * 1e3,
        profile.stored_calibration.inductance_h(xq) * 1e3,
        "k-",
        label="paper: x = aL² + bL + c (Eq. 20, Table 1)",
    )
    ax.plot(x_mm, np.array(d4["l_lcr_h"]) * 1e3, "o", mfc="none", label="simulator: LCR meter, 3 V, 1 kHz")
    ax.plot(xq * 1e3, profile.inductance_h(xq) * 1e3, "--", color="0.5", label="simulator: true DC L(x)")
    ax.set_ylabel("inductance (mH)")
    ax.set_title("Fig. 4: mover position and inductance (DS-05A)")
    ax.legend()
    ax.grid(alpha=0.3)
    ax2.plot(x_mm, (np.array(d4["l_lcr_h"]) / np.array(d4["l_quadratic_h"]) - 1) * 100, "o-", mfc="none")
    ax2.axhline(0, color="k", lw=0.8)
    ax2.set_xlabel("mover position x (mm)")
    ax2.set_ylabel("sim/paper - 1 (%)")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "fig4_inductance.png", dpi=120)
    plt.close(fig)

    d5 = fig5_data(profile)
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    ax.plot(
        np.array(d5["paper"]["current_a"]),
        np.array(d5["paper"]["elastic_force_n"]) * 1e3,
        "k-",
        label="paper: F = (α/2)|dL/dx| i² (Eq. 2, 21), α = 4.55",
    )
    ax.plot(
        d5["default"]["current_a"],
        np.array(d5["default"]["elastic_force_n"]) * 1e3,
        "s",
        mfc="none",
        label="simulator: equilibria (static friction on)",
    )
    ax.plot(
        d5["no_friction"]["current_a"],
        np.array(d5["no_friction"]["elastic_force_n"]) * 1e3,
        "x",
        label="simulator: equilibria (friction off)",
    )
    ax.set_xlabel("DC current (A)")
    ax.set_ylabel("elastic force k(x0 - x) (mN)")
    ax.set_title("Fig. 5: magnetic force characteristics (no load)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "fig5_magnetic_force.png", dpi=120)
    plt.close(fig)
    data = {"fig4": d4, "fig5": d5}
    (out_dir / "fig_data.json").write_text(json.dumps(data, indent=1))
    return data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--figures", action="store_true", help="also draw Fig. 4 and Fig. 5")
    ap.add_argument("--out-dir", type=Path, default=ROOT / "docs" / "figures", help="where the figures go")
    ap.add_argument("--no-bench", action="store_true", help="skip the speed measurement")
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per speed run")
    ap.add_argument("--repeat", type=int, default=3, help="speed runs per block size (best is kept)")
    ap.add_argument("--results", type=Path, default=ROOT / "bench" / "results" / "plant.json")
    args = ap.parse_args(argv)
    Hardware("ds05a").step(np.zeros(10))  # compile / load the kernel outside the timings
    if not args.no_bench:
        runs = [bench_speed(args.seconds, ms, args.repeat) for ms in (1.0, 10.0)]
        import numba

        result = {
            "benchmark": "plant",
            "command": "python bench/bench_plant.py" + (" " + " ".join(argv) if argv else ""),
            "runs": runs,
            "first_call_s": first_call_s(),
            "machine": {
                "platform": platform.platform(),
                "processor": platform.processor() or platform.machine(),
                "cpus": os.cpu_count(),
                "loadavg_1min": os.getloadavg()[0],
            },
            "versions": {"python": platform.python_version(), "numpy": np.__version__, "numba": numba.__version__},
        }
        for r in runs:
            print(
                f"plant, {r['block_ms']:g} ms blocks: {r['simulated_s']:.1f} s simulated in {r['wall_s']:.3f} s "
                f"-> {r['realtime_factor']:.0f}x real time ({r['ns_per_adc_tick']:.0f} ns per ADC tick; "
                f"{r['realtime_factor_cpu']:.0f}x by CPU time)"
            )
        print(
            f"first call (import + cached kernel): {result['first_call_s']:.2f} s; "
            f"load average {result['machine']['loadavg_1min']:.2f} on {os.cpu_count()} CPUs"
        )
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text(json.dumps(result, indent=1) + "\n")
    if args.figures:
        data = make_figures(args.out_dir)
        print(
            f"figures in {args.out_dir}: fig4 max |L_lcr/L_quadratic - 1| = "
            f"{100 * data['fig4']['max_abs_deviation']:.2f} %"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
