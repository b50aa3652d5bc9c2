"""Force freshness: best-fit delay and noise of F_ext_hat per estimator setting, against the bound.

A benchmark, not a test. It runs the simulator's plant and board firmware (``solenoid_sim``,
profile ``ds05a``: the true plant differs from the nominal calibration the board stores) in
process, as fast as the CPU allows, and feeds the board's own SAMPLES through the service's
:class:`~solenoid_service.runtime.pipeline.BoardPipeline`, built from the board's INFO record
only (the service never sees the simulator's model). Three runs per estimator setting:

* **rest**: no external force, DC current ``--current-a``; ``force noise`` is the RMS of
  ``F_hat - mean(F_hat)`` (the mean is a bias, not noise);
* **random walk**: an Ornstein-Uhlenbeck force (sigma 30 mN, tau 0.2 s); the **best-fit delay**
  is the shift ``d`` (by each record's ``t_ns``) minimising ``RMS(F_hat(t) - F(t - d))``;
* **sines** at 1, 5, 10, 20 Hz: phase of ``F_hat`` minus ``F`` (by ``t_ns``) and the paper's
  ``Ef = 10 log10(|F| / |F_hat|)`` (Eq. 25).

The bound (``solenoid_service.estimate.observer`` docstring, "Delay against noise") is
computed from the position noise the pipeline shows at rest (low-frequency PSD of the direct
estimator's position, which is the measurement itself, as a white-equivalent level at 1 kHz)
and INFO's mass and stiffness (spring plus magnetic stiffness at the rest point): the
steady-state Kalman family on ``[x, v, F_ext]``. It bounds the noise at a given
**random-walk delay** ``Delta``, measured here as ``(MSE - N^2) / q`` on the OU run (``MSE``:
the bias-removed mean-square error at no shift, ``N``: the noise at rest, ``q = 2 sigma^2 /
tau``): the middle panel. The left panel shows the issue's best-fit delay with the same family's
best-fit delays as a reference curve; that delay is not bounded by it (an estimator whose error
sits near the resonance can fit a shorter delay), which the direct method shows.

Two kinds of mechanics per estimator setting: **INFO** (mass and spring from the board, no
damping: what the service runs without a calibration file) and **self-calibrated** (``+selfcal``:
INFO with the mass, rest gap and viscous damping a free flight of the same board gives, as
``solenoid-calibrate --self`` writes them). The flight is simulated in process too (an external
push released at zero current); :func:`identify_mechanics` fits the self-calibration's flight ODE
(:func:`solenoid_service.estimate.selfcal.simulate`) to the service's own position estimates, with
no truth. The OU force pushes the mover onto the end stops now and then, where the contact force
and INFO's least accurate part of its curve dominate the error; the random-walk delay is also
given **mid-stroke** (true position 0.5 mm or more from either stop: a selection by the truth,
the bench's only use of it besides the reference force).

Writes ``bench/results/force_delay.json`` and ``bench/results/fig_force_delay.png``.

Usage::

    .venv/bin/python bench/bench_force_delay.py [--short] [--settings ...] [--output-dir bench/results]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from solenoid_bench.meta import cpu_model, git_revision  # noqa: E402
from solenoid_protocol import DriveMode, InfoAssembler  # noqa: E402
from solenoid_service.estimate.models import Calibration  # noqa: E402
from solenoid_service.estimate.observer import delay_noise_frontier  # noqa: E402
from solenoid_service.runtime.pipeline import BoardPipeline  # noqa: E402
from solenoid_sim.board import Board  # noqa: E402
from solenoid_sim.plant import ExternalInput, Hardware  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FS_HZ, F_CARRIER_HZ = 20000.0, 1000.0
OU_SIGMA_N, OU_TAU_S = 0.030, 0.2
SINE_FREQS_HZ = (1.0, 5.0, 10.0, 20.0)
BEFORE_KALMAN = 0.1  # sqrt(q_F) of the default before issue 12 (marked "before" in the figure)
SINE_AMPLITUDE_N = 0.015  # per frequency (four at once; friction, 2-3 mN, is then a small part)


class ForceScenario:
    """A scenario object for :class:`solenoid_sim.board.Board`: ``F_ext(t)`` from a function, no drive offset."""

    def __init__(self, force):
        self.force = force

    def external(self, t_s):
        return ExternalInput(np.asarray(self.force(np.asarray(t_s, dtype=np.float64)), dtype=np.float64))

    def drive_offset(self, t_s, mode):
        return np.zeros(np.shape(t_s))


def ou_force(duration_s: float, seed: int, dt_s: float = 1e-4):
    """An OU path (sigma, tau) on a grid, linearly interpolated (starts at 0, so the first tau is a ramp-in)."""
    rng = np.random.default_rng(seed)
    n = int(duration_s / dt_s) + 2
    a = math.exp(-dt_s / OU_TAU_S)
    w = rng.standard_normal(n) * OU_SIGMA_N * math.sqrt(1 - a * a)
    f = np.zeros(n)
    for j in range(1, n):
        f[j] = a * f[j - 1] + w[j]
    grid = np.arange(n) * dt_s
    return lambda t: np.interp(t, grid, f)


@dataclass
class Run:
    t_s: np.ndarray  # t_ns of each record, as board seconds
    force_n: np.ndarray
    position_m: np.ndarray
    valid: np.ndarray
    truth_t_s: np.ndarray
    truth_force_n: np.ndarray
    truth_position_m: np.ndarray


class _Clock:
    """Board index -> 'host' ns with no offset: the bench compares in board time."""

    def to_host_ns(self, index):
        return np.round(np.asarray(index, dtype=np.float64) * (1e9 / FS_HZ)).astype(np.int64)


@dataclass
class Recording:
    """One simulated run: the board's INFO, its SAMPLES (first index, codes) and the truth."""

    info: object
    chunks: list
    truth_t_s: np.ndarray
    truth_force_n: np.ndarray
    truth_position_m: np.ndarray


def simulate(force, duration_s: float, current_a: float, seed: int = 0) -> Recording:
    """Run the board (constant current drive, ``F_ext = force(t)``); the plant does not depend on
    the estimator, so one recording serves every setting."""
    hw = Hardware("ds05a", seed=seed)
    board = Board(
        1, hw, scenario=ForceScenario(force), autostream=True, initial_drive=(DriveMode.CURRENT, current_a), boot_id=1
    )
    board.advance_s(0.06)  # boot
    asm = InfoAssembler()
    info = None
    for page in board.info_pages():
        info = asm.add(page) or info
    chunks, truths = [], []
    t = 0.06
    while t < duration_s:
        t += 0.05
        board.advance_s(0.05)
        board.pop_low_rate_tx()
        s = board.pop_samples()
        truths.extend(board.pop_truth())
        if s is not None and len(s):
            chunks.append((int(s.sample_index[0]), s.v_codes.reshape(-1), s.i_codes.reshape(-1)))
    tk = np.concatenate([(c.k0 + np.arange(len(c))) / FS_HZ for c in truths])
    return Recording(
        info,
        chunks,
        tk,
        np.concatenate([c.data["force_ext_n"] for c in truths]),
        np.concatenate([c.data["position_m"] for c in truths]),
    )


def run(rec: Recording, estimator: str, options: dict, settle_s: float = 0.5, calibration=None) -> Run:
    """The recording through a fresh BoardPipeline built from the board's INFO alone (or from
    ``calibration``: INFO's with self-calibrated mechanics, :func:`identify_mechanics`)."""
    cal = Calibration.from_info(rec.info.calibration) if calibration is None else calibration
    opts = dict(options)
    noise = opts.pop("measurement_noise_m", 10e-6)
    pipe = BoardPipeline(
        rec.info,
        cal,
        fs_hz=FS_HZ,
        f_carrier_hz=F_CARRIER_HZ,
        force_estimator=estimator,
        measurement_noise_m=noise,
        estimator_options=opts,
    )
    clock = _Clock()
    recs = []
    for first, v, i in rec.chunks:
        recs.extend(pipe.feed(first, v, i, after_gap=False, status=None, clock=clock))
    t_rec = np.array([r.t_ns for r in recs]) * 1e-9
    keep = t_rec > settle_s
    fe = np.array([r.force_ext_n for r in recs])[keep]
    xp = np.array([r.position_m for r in recs])[keep]
    return Run(t_rec[keep], fe, xp, np.isfinite(fe), rec.truth_t_s, rec.truth_force_n, rec.truth_position_m)


#: The free flight the mechanics are identified from: an external push holds the mover this far
#: toward the closed end (0.08 N / 50 N/m = 1.6 mm off its rest gap), released at RELEASE_AT_S, no
#: DC current. It rings down over ~0.5 s; no end stop is reached.
RELEASE_PUSH_N, RELEASE_AT_S, FLIGHT_S = 0.08, 0.6, 0.6


def simulate_release(seed: int = 3) -> Recording:
    """The same unseen board, pushed and released (a free flight, as ``--self`` records one)."""
    push = RELEASE_PUSH_N
    return simulate(lambda t: np.where(t < RELEASE_AT_S, push, 0.0), RELEASE_AT_S + FLIGHT_S, 0.0, seed=seed)


def identify_mechanics(rec: Recording) -> tuple[Calibration, dict]:
    """INFO's calibration with the mechanics of a free flight: ``omega``, ``zeta``, ``x0`` and the
    Coulomb friction fitted (least squares) to the service's own position estimates, by the
    self-calibration's flight model (:func:`solenoid_service.estimate.selfcal.simulate`: the ODE
    with viscous and Coulomb friction, no current here). No truth is used: only INFO, the estimates
    and the release instant (the drive's step, which a self-calibration knows too). As
    ``--self`` writes them: the mass ``k / omega**2`` (INFO's k) and ``c = 2 zeta omega m``."""
    from scipy.optimize import least_squares

    from solenoid_service.estimate.selfcal import simulate as flight

    info_cal = Calibration.from_info(rec.info.calibration)
    r = run(rec, "direct", {}, settle_s=RELEASE_AT_S + 0.003)  # the estimates themselves (window centre)
    ok = np.isfinite(r.position_m)
    t, x = r.t_s[ok], r.position_m[ok]
    stroke = info_cal.stroke_max_m - info_cal.stroke_min_m
    t0 = float(t[0])
    no_current = (np.array([t0, t0 + 10.0]), np.zeros(2))

    def model(th):
        tt, xx, _ = flight(t0, float(t[-1]) + 1e-3, [*th[:4], 0.3, th[4], th[5]], stroke, *no_current, 0.0, None)
        return np.interp(t, tt, xx)

    om0 = math.sqrt(info_cal.spring_k_n_per_m / info_cal.mass_kg)
    x_rest = float(np.mean(x[-100:]))
    th0 = [om0, 0.05, x_rest, 20e-6, float(x[0]) - info_cal.stroke_min_m, float((x[3] - x[0]) / (t[3] - t[0]))]
    fit = least_squares(
        lambda th: (model(th) - (x - info_cal.stroke_min_m)) * 1e6,
        th0,
        bounds=([0.5 * om0, 0.0, 0.0, 0.0, -stroke, -1.0], [2 * om0, 0.5, stroke, 0.1 * stroke, 2 * stroke, 1.0]),
        x_scale=[10.0, 0.01, 1e-4, 1e-5, 1e-4, 1e-2],
    )
    omega, zeta, x0, f_c = (float(v) for v in fit.x[:4])
    k = info_cal.spring_k_n_per_m
    mass = k / omega**2
    cal = dataclasses.replace(
        info_cal,
        mass_kg=mass,
        x0_m=x0 + info_cal.stroke_min_m,
        damping_n_s_per_m=2.0 * zeta * omega * mass,
        description="INFO with mechanics from a free flight (bench_force_delay.identify_mechanics)",
    )
    resid = float(np.sqrt(np.mean((fit.fun * 1e-6) ** 2)))
    return cal, {
        "omega_rad_s": omega,
        "zeta": zeta,
        "x0_m": x0 + info_cal.stroke_min_m,
        "coulomb_friction_n": f_c * k,
        "mass_kg": mass,
        "damping_n_s_per_m": cal.damping_n_s_per_m,
        "fit_residual_m": resid,
        "estimates": int(t.size),
    }


#: Mid-stroke: the true position at least this far from either end stop (for the random-walk delay
#: away from the stops: the OU force pushes the mover onto them, where the contact force and the
#: INFO quadratic's worst part dominate the error; a bench-side selection by the truth).
STOP_MARGIN_M = 0.5e-3


def mid_stroke(r: Run, info_cal: Calibration) -> np.ndarray:
    x = np.interp(r.t_s, r.truth_t_s, r.truth_position_m)
    return (x > info_cal.stroke_min_m + STOP_MARGIN_M) & (x < info_cal.stroke_max_m - STOP_MARGIN_M)


def best_fit_delay(r: Run, max_s: float = 0.03, mask: np.ndarray | None = None) -> tuple[float, float, float]:
    """Shift d minimising RMS(F_hat(t) - F(t - d)) (parabolic refinement on a 0.05 ms grid), that
    RMS, and the standard deviation of the error at no shift (over ``mask`` only, when given)."""
    ds = np.arange(-0.005, max_s, 5e-5)
    sel = (r.t_s > r.truth_t_s[0] + max_s) & np.isfinite(r.force_n)
    if mask is not None:
        sel &= mask
    t, y = r.t_s[sel], r.force_n[sel]
    cost = np.array([np.mean((y - np.interp(t - d, r.truth_t_s, r.truth_force_n)) ** 2) for d in ds])
    j = int(np.argmin(cost))
    # at no shift, bias removed: a static calibration error (the unseen board's alpha) is no delay
    err0 = y - np.interp(t, r.truth_t_s, r.truth_force_n)
    rms0 = float(np.std(err0))
    if 0 < j < len(ds) - 1:
        c0, c1, c2 = cost[j - 1 : j + 2]
        den = c0 - 2 * c1 + c2
        off = 0.5 * (c0 - c2) / den if den > 0 else 0.0
        return float(ds[j] + off * (ds[1] - ds[0])), float(math.sqrt(c1)), rms0
    return float(ds[j]), float(math.sqrt(cost[j])), rms0


def sine_fit(t, y, f_hz):
    w = 2 * math.pi * f_hz
    a = np.column_stack([np.cos(w * t), np.sin(w * t), np.ones_like(t), t - t.mean()])
    c, *_ = np.linalg.lstsq(a, y, rcond=None)
    return complex(c[0], -c[1])  # y ~ Re(C e^{jwt})


def multisine_fit(t, y, freqs):
    """Complex amplitudes at ``freqs`` (y ~ sum Re(C_f e^{jwt}) + a + b t), jointly."""
    cols = [np.ones_like(t), t - t.mean()]
    for f in freqs:
        w = 2 * math.pi * f
        cols += [np.cos(w * t), np.sin(w * t)]
    c, *_ = np.linalg.lstsq(np.column_stack(cols), y, rcond=None)
    return [complex(c[2 + 2 * j], -c[3 + 2 * j]) for j in range(len(freqs))]


def phase_ef(r: Run, freqs) -> dict:
    """Phase (deg) of F_hat minus F and Ef (dB, Eq. 25) at each frequency of a multisine run."""
    sel = np.isfinite(r.force_n)
    n_s = math.floor(r.t_s[sel][-1] - r.t_s[sel][0])  # whole seconds: whole periods of every frequency
    sel &= r.t_s < r.t_s[sel][0] + n_s
    ce = multisine_fit(r.t_s[sel], r.force_n[sel], freqs)
    tsel = (r.truth_t_s >= r.t_s[sel][0]) & (r.truth_t_s <= r.t_s[sel][-1])
    ct = multisine_fit(r.truth_t_s[tsel], r.truth_force_n[tsel], freqs)
    return {
        str(f): {
            "phase_deg": math.degrees(math.remainder(np.angle(e) - np.angle(t), 2 * math.pi)),
            "ef_db": 10 * math.log10(abs(t) / abs(e)),
        }
        for f, e, t in zip(freqs, ce, ct)
    }


def position_noise_density(r: Run) -> tuple[float, float]:
    """Two-sided low-frequency PSD (m^2 s) of the position at rest (10-150 Hz band), and its RMS (m)."""
    from scipy.signal import welch

    x = r.position_m[np.isfinite(r.position_m)]
    x = x - x.mean()
    f, p = welch(x, fs=1000.0, nperseg=512, detrend="linear")
    band = (f >= 10) & (f <= 150)
    return float(np.mean(p[band]) / 2.0), float(np.std(x))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="shorter runs (smoke test)")
    ap.add_argument("--output-dir", default=str(REPO / "bench" / "results"))
    ap.add_argument("--current-a", type=float, default=0.1)
    ap.add_argument("--plot-only", action="store_true", help="redraw the PNG from an existing force_delay.json")
    ap.add_argument(
        "--settings",
        default="kalman:0.03,0.1,0.15,0.3,1;direct:15,30,45,60;kalman+selfcal:0.03,0.1,0.15,0.3,1;direct+selfcal:30,60",
        help="estimator[+selfcal]:values;...  (kalman: sqrt(q_F) N/sqrt(s); direct: cutoff Hz; +selfcal: INFO "
        "with the mechanics of a free flight, as --self writes them)",
    )
    args = ap.parse_args(argv)
    if args.plot_only:
        out_dir = Path(args.output_dir)
        result = json.loads((out_dir / "force_delay.json").read_text())
        result["figures"] = summary(result)
        (out_dir / "force_delay.json").write_text(json.dumps(result, indent=1))
        plot(result, out_dir / "fig_force_delay.png")
        return 0
    dur_ou = 6.0 if args.short else 20.0
    dur_rest = 2.0 if args.short else 5.0
    t_start = time.time()
    settings = []
    for part in args.settings.split(";"):
        spec, vals = part.split(":")
        name, _, mech = spec.partition("+")
        if name not in ("kalman", "direct") or mech not in ("", "selfcal"):
            ap.error(f"--settings: unknown setting {spec!r} (kalman, direct, kalman+selfcal, direct+selfcal)")
        for v in vals.split(","):
            key = "force_rate_noise_n_per_sqrt_s" if name == "kalman" else "cutoff_hz"
            settings.append((name, {key: float(v)}, mech or "info"))
    from solenoid_service.estimate.observer import DirectEstimator, KalmanEstimator

    default_kf = KalmanEstimator.__init__.__kwdefaults__["force_rate_noise_n_per_sqrt_s"]
    default_direct = DirectEstimator.__init__.__kwdefaults__["cutoff_hz"]
    rows = []
    ou = ou_force(dur_ou + 1.0, seed=7)
    dur_sine = 4.5 if args.short else 10.5
    sim_rest = simulate(lambda t: np.zeros_like(t), dur_rest, args.current_a)
    sim_ou = simulate(ou, dur_ou, args.current_a)
    sim_sine = simulate(
        lambda t: SINE_AMPLITUDE_N * sum(np.sin(2 * np.pi * f * t + f) for f in SINE_FREQS_HZ), dur_sine, args.current_a
    )
    print(f"simulated in {time.time() - t_start:.0f} s", flush=True)
    mechanics = None
    if any(mech == "selfcal" for _, _, mech in settings):
        t_id = time.time()
        selfcal_cal, mechanics = identify_mechanics(simulate_release())
        mechanics["wall_s"] = time.time() - t_id
        print(
            "mechanics from a free flight: "
            + ", ".join(f"{k} {v:.4g}" for k, v in mechanics.items() if isinstance(v, float)),
            flush=True,
        )
    rest_direct = run(sim_rest, "direct", {})
    r_density, sigma_x = position_noise_density(rest_direct)
    info_cal = Calibration.from_info(sim_rest.info.calibration)
    for name, opts, mech in settings:
        cal_opt = {"calibration": selfcal_cal} if mech == "selfcal" else {}
        rest = run(sim_rest, name, opts, **cal_opt)
        fin = np.isfinite(rest.force_n)
        noise = float(np.std(rest.force_n[fin]))
        ou_run = run(sim_ou, name, opts, **cal_opt)
        delay, rms_err, rms0 = best_fit_delay(ou_run)
        # the random-walk delay the bound is stated in: E[(F_hat - F)^2] = N^2 + q Delta, with the
        # OU force's q = 2 sigma^2 / tau above 1/tau (the noise measured at rest)
        rw_delay = (rms0**2 - noise**2) / (2 * OU_SIGMA_N**2 / OU_TAU_S)
        _, _, rms0_mid = best_fit_delay(ou_run, mask=mid_stroke(ou_run, info_cal))
        rw_delay_mid = (rms0_mid**2 - noise**2) / (2 * OU_SIGMA_N**2 / OU_TAU_S)
        sines = phase_ef(run(sim_sine, name, opts, **cal_opt), SINE_FREQS_HZ)
        # what the board's info publishes for this setting (steady state at rest without current,
        # the configured 10 um), beside what this run measures
        pub_pipe = BoardPipeline(
            sim_rest.info,
            selfcal_cal if mech == "selfcal" else info_cal,
            fs_hz=FS_HZ,
            f_carrier_hz=F_CARRIER_HZ,
            force_estimator=name,
            estimator_options=opts,
        )
        published = {k: pub_pipe.estimator_dict()[k] for k in ("force_delay_s", "force_rw_delay_s", "force_noise_n")}
        value = opts.get("force_rate_noise_n_per_sqrt_s", opts.get("cutoff_hz"))
        default = value == (default_kf if name == "kalman" else default_direct) and mech == "info"
        selfcal_default = value == (default_kf if name == "kalman" else default_direct) and mech == "selfcal"
        before = name == "kalman" and value == BEFORE_KALMAN and mech == "info"
        rows.append(
            {
                "estimator": name,
                "mechanics": mech,
                "options": opts,
                "default": default,
                "selfcal_default": selfcal_default,
                "before_default": before,
                "force_noise_rest_n": noise,
                "force_delay_s": delay,
                "force_rms_error_ou_n": rms_err,
                "force_rms_error_ou_no_shift_n": rms0,
                "force_rw_delay_s": rw_delay,
                "force_rms_error_ou_mid_stroke_n": rms0_mid,
                "force_rw_delay_mid_stroke_s": rw_delay_mid,
                "published": published,
                "sines": sines,
            }
        )
        print(
            f"{name:6s} {mech:7s} {opts}: noise {noise * 1e3:.2f} mN  delay {delay * 1e3:.2f} ms  rw delay "
            f"{rw_delay * 1e3:.2f} ms (mid-stroke {rw_delay_mid * 1e3:.2f})  "
            + "  ".join(f"{f}: {s['phase_deg']:+.1f} deg {s['ef_db']:+.2f} dB" for f, s in sines.items()),
            flush=True,
        )
    # the bound, from the measured position noise and INFO's mass and stiffness
    info = sim_rest.info
    cal = Calibration.from_info(info.calibration)
    x_rest = float(np.nanmean(rest_direct.position_m))
    _, g = cal.force_mag_and_stiffness(x_rest, args.current_a)
    stiff = cal.spring_k_n_per_m + float(g)
    q_grid = np.geomspace(1e-4, 10.0, 31)
    front = delay_noise_frontier(
        cal.mass_kg,
        stiff,
        math.sqrt(r_density * 1e3),
        q_grid,
        dt_s=1e-3,
        lookahead_s=0.975e-3,
        window_s=2e-3,
        ou_tau_s=OU_TAU_S,
    )
    bound = [
        {
            "force_rate_noise_n_per_sqrt_s": float(q),
            "force_delay_s": float(d),
            "rw_delay_s": float(dd),
            "force_noise_n": float(n),
        }
        for q, d, dd, n in zip(q_grid, front.best_fit_delay_s, front.delay_s, front.force_noise_n)
    ]
    for row in rows:
        row["bound_noise_at_rw_delay_n"] = float(
            np.interp(row["force_rw_delay_s"], front.delay_s[::-1], front.force_noise_n[::-1])
        )
        row["noise_over_bound_rw"] = row["force_noise_rest_n"] / row["bound_noise_at_rw_delay_n"]
        row["bound_noise_at_rw_delay_mid_stroke_n"] = float(
            np.interp(row["force_rw_delay_mid_stroke_s"], front.delay_s[::-1], front.force_noise_n[::-1])
        )
        row["noise_over_bound_rw_mid_stroke"] = row["force_noise_rest_n"] / row["bound_noise_at_rw_delay_mid_stroke_n"]
        row["kalman_family_noise_at_delay_n"] = float(
            np.interp(row["force_delay_s"], front.best_fit_delay_s[::-1], front.force_noise_n[::-1])
        )
        row["noise_over_kalman_family"] = row["force_noise_rest_n"] / row["kalman_family_noise_at_delay_n"]
    out_dir = Path(args.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    result = {
        "schema": "solenoid-bench/result/v1",
        "benchmark": "force_delay",
        "title": "Force freshness: best-fit delay vs force noise at rest, against the bound",
        "git_rev": git_revision(),
        "cpu_model": cpu_model(),
        "mode": "short" if args.short else "full",
        "wall_s": time.time() - t_start,
        "settings": {
            "profile": "ds05a (service knows it only from INFO)",
            "current_a": args.current_a,
            "ou_sigma_n": OU_SIGMA_N,
            "ou_tau_s": OU_TAU_S,
            "ou_duration_s": dur_ou,
            "rest_duration_s": dur_rest,
            "sine_amplitude_n": SINE_AMPLITUDE_N,
            "delay": "best-fit shift d minimising RMS(F_hat(t_ns) - F(t_ns - d))",
            "noise": "RMS of F_hat - mean at rest",
            "position_noise_density_m2_s": r_density,
            "position_noise_equivalent_m": math.sqrt(r_density * 1e3),
            "position_std_per_estimate_m": sigma_x,
            "bound_stiffness_n_per_m": stiff,
            "bound_mass_kg": cal.mass_kg,
            "mid_stroke": f"true position at least {STOP_MARGIN_M * 1e3:g} mm from either end stop",
            "selfcal_mechanics": mechanics,
        },
        "rows": rows,
        "bound": bound,
    }
    result["figures"] = summary(result)
    (out_dir / "force_delay.json").write_text(json.dumps(result, indent=1))
    plot(result, out_dir / "fig_force_delay.png")
    print(
        f"position noise: {sigma_x * 1e6:.2f} um per estimate, {math.sqrt(r_density * 1e3) * 1e6:.2f} um "
        f"white-equivalent at 1 kHz; wrote {out_dir / 'force_delay.json'}"
    )
    return 0


def summary(result: dict) -> list[dict]:
    """The issue's figures for the default (INFO mechanics, and self-calibrated mechanics) and the
    former default, in the bench's result schema."""
    out = []
    for r in result["rows"]:
        if not (r["default"] or r.get("selfcal_default") or r["before_default"]):
            continue
        tag = f"{r['estimator']} {list(r['options'].values())[0]:g}" + (
            " (default)"
            if r["default"]
            else " (default, self-calibrated mechanics)"
            if r.get("selfcal_default")
            else " (before)"
        )
        sines = r["sines"]
        out += [
            {
                "name": "force_delay",
                "value": r["force_delay_s"] * 1e3,
                "unit": "ms",
                "setting": tag,
                "description": "best-fit delay of F_hat by t_ns, OU force 30 mN / 0.2 s",
                "goal": "<= 4 ms",
            },
            {
                "name": "force_noise_rest",
                "value": r["force_noise_rest_n"] * 1e3,
                "unit": "mN",
                "setting": tag,
                "description": "RMS of F_hat at rest",
                "goal": "<= 3 mN",
            },
            {
                "name": "force_rw_delay",
                "value": r["force_rw_delay_s"] * 1e3,
                "unit": "ms",
                "setting": tag,
                "description": "random-walk delay (MSE - N^2) / q, the bound's delay",
            },
            {
                "name": "noise_over_bound",
                "value": r["noise_over_bound_rw"],
                "unit": "1",
                "setting": tag,
                "description": "force noise / bound at the measured random-walk delay",
                "goal": "<= 1.5",
            },
            {
                "name": "noise_over_bound_mid_stroke",
                "value": r["noise_over_bound_rw_mid_stroke"],
                "unit": "1",
                "setting": tag,
                "description": "the same, random-walk delay away from the end stops (true x 0.5 mm off each)",
                "goal": "<= 1.5",
            },
            {
                "name": "noise_over_kalman_family",
                "value": r["noise_over_kalman_family"],
                "unit": "1",
                "setting": tag,
                "description": "force noise / exact-model Kalman family at the best-fit delay",
            },
            {
                "name": "force_phase_max_to_10hz",
                "value": max(abs(sines[f]["phase_deg"]) for f in sines if float(f) <= 10),
                "unit": "deg",
                "setting": tag,
                "description": "largest |phase| of F_hat - F at 1, 5, 10 Hz",
                "goal": "<= 15 deg",
            },
            {
                "name": "force_ef_max_to_20hz",
                "value": max(abs(s["ef_db"]) for s in sines.values()),
                "unit": "dB",
                "setting": tag,
                "description": "largest |Ef| at 1, 5, 10, 20 Hz",
                "goal": "<= 0.5 dB",
            },
        ]
    return out


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 5))
    b = result["bound"]
    panels = (
        (
            axes[0],
            "force_delay_s",
            "best-fit force delay by t_ns (ms), OU force 30 mN / 0.2 s",
            "Kalman family, exact model (reference)",
        ),
        (
            axes[1],
            "force_rw_delay_mid_stroke_s",
            "random-walk delay Delta = (MSE - N^2) / q, mid-stroke (ms)",
            "bound (observer docstring), measured position noise",
        ),
    )
    for ax, key, xlabel, blabel in panels:
        bkey = "force_delay_s" if key == "force_delay_s" else "rw_delay_s"
        ax.plot([p[bkey] * 1e3 for p in b], [p["force_noise_n"] * 1e3 for p in b], "k-", lw=2, label=blabel)
        ax.plot([p[bkey] * 1e3 for p in b], [1.5 * p["force_noise_n"] * 1e3 for p in b], "k:", label="1.5 x that")
        for name, mech, marker in (
            ("kalman", "info", "o-"),
            ("direct", "info", "s-"),
            ("kalman", "selfcal", "o--"),
            ("direct", "selfcal", "s--"),
        ):
            pts = sorted(
                (r for r in result["rows"] if r["estimator"] == name and r.get("mechanics", "info") == mech),
                key=lambda r: r[key],
            )
            if not pts:
                continue
            label = name + (", INFO mechanics" if mech == "info" else ", self-calibrated mechanics")
            ax.plot([r[key] * 1e3 for r in pts], [r["force_noise_rest_n"] * 1e3 for r in pts], marker, label=label)
            for r in pts:
                v = list(r["options"].values())[0]
                ax.annotate(
                    (
                        "default "
                        if r["default"] or r.get("selfcal_default")
                        else "before "
                        if r["before_default"]
                        else ""
                    )
                    + f"{v:g}",
                    (r[key] * 1e3, r["force_noise_rest_n"] * 1e3),
                    fontsize=8,
                )
        ax.axvline(4.0, color="g", ls="--", lw=0.8)
        ax.axhline(3.0, color="g", ls="--", lw=0.8, label="goal (4 ms, 3 mN)")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("force noise at rest (mN RMS)")
        ax.set_yscale("log")
        ax.set_xlim(0, 15 if key == "force_delay_s" else 35)
        ax.set_ylim(0.2, 50)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    ax2 = axes[2]
    for r in result["rows"]:
        if r["estimator"] == "direct" and not (r["default"] or r.get("selfcal_default")):
            continue  # (the direct family's other cutoffs are in the json)
        fs = [float(f) for f in r["sines"]]
        selfcal = r.get("mechanics") == "selfcal"
        ax2.plot(
            fs,
            [r["sines"][k]["phase_deg"] for k in r["sines"]],
            ("o" if r["estimator"] == "kalman" else "s") + ("--" if selfcal else "-"),
            label=f"{r['estimator']} {list(r['options'].values())[0]:g}"
            + (" self-cal." if selfcal else "")
            + (
                " (default)" if r["default"] or r.get("selfcal_default") else " (before)" if r["before_default"] else ""
            ),
        )
    ax2.axhspan(-15, 15, color="g", alpha=0.08)
    ax2.set_xscale("log")
    ax2.set_xlabel("force frequency (Hz)")
    ax2.set_ylabel("phase of F_hat - F by t_ns (deg)")
    ax2.grid(True, which="both", alpha=0.3)
    ax2.legend(fontsize=7)
    fig.suptitle(f"{result['title']} ({result['git_rev'][:8]}, {result['mode']})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    sys.exit(main())
