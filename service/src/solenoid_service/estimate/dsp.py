"""Synchronous (lock-in) demodulation of the coil's voltage and current.

The board drives the coil with a DC level plus an AC excitation at ``f_carrier_hz`` and
streams voltage ``v`` and current ``i`` at ``fs_hz`` with an absolute sample index ``k``
(instant ``k / fs_hz``). This module turns those samples into one complex phasor per
window for each signal (the carrier) plus the DC level and DC slope under it.
:mod:`.estimation` turns phasors into inductance and resistance; :mod:`.models`
turns inductance into position. Everything here is pure array code, shaped like
:mod:`scipy.signal` (``axis=-1``, ``fs_hz``); the only state is the small
:class:`StreamingDemodulator` dataclass that carries a partial window between calls.

Signal model and estimator
--------------------------
Within one window of ``W = n_cycles * N`` samples (``N = fs / f_c`` samples per carrier
cycle, an integer), with ``n`` the sample offset in the window, ``phi_n = 2 pi n / N`` and
``u_n = (n - (W - 1) / 2) / ((W - 1) / 2)`` in ``[-1, 1]``::

    y_n = sum_{p <= P} d_p u_n**p                               (DC level + slope [+ curvature])
        + a_1 cos(phi_n) + b_1 sin(phi_n)                        (the carrier)
        + sum_{h = 2..H} a_h cos(h phi_n) + b_h sin(h phi_n)     (nuisance harmonics)
        + noise

The coefficients are the linear least-squares solution ``c = A^+ y`` where ``A`` holds the
basis columns above; ``A^+`` (the pseudo-inverse) depends only on ``(N, n_cycles, P, H)``
and is computed once and cached. All windows are then solved in one matmul over a
strided view, without a Python loop.

Why the polynomial: the DC terms move whenever the drive steps or the mover moves
(``V_dc = R I_dc + d(L I_dc)/dt``), and a ramp is *not* orthogonal to the carrier over a
whole cycle. Over one period ``T`` the Fourier sine coefficient of ``s t`` (t centred) is
``(2/T) * integral(s t sin(w t) dt) = s T / pi``: a ramp of 1 V/ms adds 0.32 V to a 3 V
carrier phasor (about 10 %), and the current ramp of an R-L transient adds even more.
Fitting the ramp jointly with the carrier removes this exactly (``trend_order >= 1``).

Why the harmonics and why two cycles: once a ramp column is in the model, the carrier
estimator is no longer orthogonal to the carrier's harmonics, because a ramp over the
window is "almost" a sawtooth, which is made of harmonics. For ``N = 20`` (least-squares
gain of the carrier estimate for a unit harmonic at the worst phase):

=========  =====  ===  ========================  ===============================
n_cycles   order  H    harmonic 2, 3 -> carrier  noise std / sigma sqrt(2/W), worst
=========  =====  ===  ========================  ===============================
1          0      1    0, 0                      1.00
1          1      1    0.81, 0.55                1.60
1          1      3    0, 0 (h=4: 1.05)          2.21
2          1      1    0.09, 0.06                1.09
2          1      3    0, 0 (h=4: 0.05)          1.09
=========  =====  ===  ========================  ===============================

A saturating iron core with a DC bias makes a few per cent of 2nd (and some 3rd)
harmonic, so a one-cycle window with a ramp term would turn that into per-cent errors in
L. The defaults are therefore ``n_cycles=2`` (a 2 ms window at 1 kHz, still hopped by
one cycle: one estimate per carrier cycle), ``trend_order=2`` and ``n_harmonics=3``
(harmonics 2 and 3 fitted and discarded): ramp and curvature no longer leak, harmonics 2
and 3 do not leak, higher ones leak at most 5 %, and noise is within 9 % of the plain
DFT's ``sigma sqrt(2/W)``. Curvature matters because the DC drive itself moves: a DC
current modulated at ``f_m`` with amplitude ``A`` is curved over the window, and with a
ramp-only trend that curvature leaks into the carrier at ``~5e-3 A`` for ``f_m = 50 Hz``
(``2e-4 A`` at 10 Hz), a few per cent of the carrier current when the Ep row drives
0.1 A of modulation. ``trend_order=2`` cuts this ~10x (``5e-4 A`` at 50 Hz) at no cost in
the worse quadrature's noise (1.09 either way; the better one goes 1.00 -> 1.03);
``trend_order=3`` another ~15x for +13 % noise. Use
:func:`projection_matrix` to compute the exact noise gain of any configuration.

Phasor and phase convention: ``y(k) ~ Re(Y * exp(1j * 2 pi f_c k / fs)) + DC terms``, with
``k`` the board's absolute sample index (the board generates its excitation from the
same sample clock, so the carrier phase of sample ``k`` is ``2 pi (k mod N) / N``). The
DC level is the polynomial's value at the window centre (for ``trend_order <= 1`` this is
also the window mean), the slope is its time derivative there. ``|Y|`` is an amplitude
(peak), not an RMS value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

__all__ = [
    "Demodulated",
    "demodulate",
    "projection_matrix",
    "samples_per_cycle",
    "StreamingDemodulator",
]

DEFAULT_N_CYCLES = 2
DEFAULT_TREND_ORDER = 2
DEFAULT_N_HARMONICS = 3


@dataclass(frozen=True)
class Demodulated:
    """Per-window result of :func:`demodulate` (arrays: window axis in place of ``axis``).

    Attributes
    ----------
    v_ac_v, i_ac_a : ndarray of complex
        Carrier phasors of voltage (V) and current (A): ``y ~ Re(Y exp(j w k / fs))``,
        phase referenced to the absolute sample index ``k``. ``abs()`` is the amplitude.
    v_dc_v, i_dc_a : ndarray
        DC voltage (V) and current (A) at the window centre.
    dv_dt_v_per_s, di_dt_a_per_s : ndarray
        DC slopes at the window centre (V/s, A/s); zero when ``trend_order == 0``.
    v_resid_rms_v, i_resid_rms_a : ndarray
        ``sqrt(SSR / (W - n_params))`` of the fit: an unbiased estimate of the white noise
        standard deviation when the model holds; it rises in windows with a step, a
        clipped sample or a strong unmodelled harmonic (a quality indicator). Computed
        as ``y.y - |Q'y|**2`` (``A = QR``) without forming the fit, so its resolution is
        about 1e-8 of the window's RMS signal (far below the ADC noise).
    start_index : ndarray of int64, shape (n_windows,)
        Absolute sample index of each window's first sample.
    after_gap : ndarray of bool, shape (n_windows,)
        True for the first window after lost samples (streaming only).
    fs_hz, f_carrier_hz : float
        Stream rate and carrier frequency (Hz).
    window_samples, hop_samples : int
        Window length ``W`` and hop (samples).
    """

    v_ac_v: np.ndarray
    i_ac_a: np.ndarray
    v_dc_v: np.ndarray
    i_dc_a: np.ndarray
    dv_dt_v_per_s: np.ndarray
    di_dt_a_per_s: np.ndarray
    v_resid_rms_v: np.ndarray
    i_resid_rms_a: np.ndarray
    start_index: np.ndarray
    after_gap: np.ndarray
    fs_hz: float
    f_carrier_hz: float
    window_samples: int
    hop_samples: int

    def __len__(self) -> int:
        return int(self.start_index.shape[0])

    @property
    def center_index(self) -> np.ndarray:
        """Sample index of each window's centre, ``start + (W - 1) / 2`` (float; half-integer for even W)."""
        return self.start_index + 0.5 * (self.window_samples - 1)

    @property
    def end_index(self) -> np.ndarray:
        """Absolute index of each window's newest (last) sample."""
        return self.start_index + (self.window_samples - 1)

    @property
    def t_center_s(self) -> np.ndarray:
        """Board time of each window centre, ``center_index / fs_hz`` (s): the instant a window describes."""
        return self.center_index / self.fs_hz

    @property
    def delay_s(self) -> float:
        """Age of the window centre when its last sample arrives, ``(W - 1) / (2 fs)`` (s)."""
        return 0.5 * (self.window_samples - 1) / self.fs_hz

    @property
    def omega_rad_s(self) -> float:
        """Carrier angular frequency ``2 pi f_c`` (rad/s)."""
        return 2.0 * math.pi * self.f_carrier_hz

    @staticmethod
    def concatenate(parts: list[Demodulated]) -> Demodulated:
        """Join results along the window (last) axis; all parts must share fs, carrier, window, hop."""
        if not parts:
            raise ValueError("concatenate needs at least one Demodulated")
        p0 = parts[0]
        for p in parts[1:]:
            if (p.fs_hz, p.f_carrier_hz, p.window_samples, p.hop_samples) != (
                p0.fs_hz,
                p0.f_carrier_hz,
                p0.window_samples,
                p0.hop_samples,
            ):
                raise ValueError("cannot concatenate Demodulated results with different fs/carrier/window/hop")
        arrays = {}
        for name in (
            "v_ac_v",
            "i_ac_a",
            "v_dc_v",
            "i_dc_a",
            "dv_dt_v_per_s",
            "di_dt_a_per_s",
            "v_resid_rms_v",
            "i_resid_rms_a",
            "start_index",
            "after_gap",
        ):
            arrays[name] = np.concatenate([getattr(p, name) for p in parts], axis=-1)
        return Demodulated(
            **arrays,
            fs_hz=p0.fs_hz,
            f_carrier_hz=p0.f_carrier_hz,
            window_samples=p0.window_samples,
            hop_samples=p0.hop_samples,
        )


def samples_per_cycle(fs_hz: float, f_carrier_hz: float) -> int:
    """Integer ``N = fs_hz / f_carrier_hz``; ``ValueError`` unless it is an integer >= 4.

    Parameters
    ----------
    fs_hz : float
        Sampling rate (Hz), > 0.
    f_carrier_hz : float
        Carrier frequency (Hz), > 0.
    """
    fs = float(fs_hz)
    fc = float(f_carrier_hz)
    if not (math.isfinite(fs) and fs > 0):
        raise ValueError(f"fs_hz must be a positive finite number, got {fs_hz!r}")
    if not (math.isfinite(fc) and fc > 0):
        raise ValueError(f"f_carrier_hz must be a positive finite number, got {f_carrier_hz!r}")
    ratio = fs / fc
    n = round(ratio)
    if abs(ratio - n) > 1e-9 * ratio:
        raise ValueError(
            f"fs_hz / f_carrier_hz must be an integer (whole samples per carrier cycle), got {fs} / {fc} = {ratio!r}"
        )
    if n < 4:
        raise ValueError(f"need at least 4 samples per carrier cycle, got fs_hz / f_carrier_hz = {n}")
    return int(n)


def _check_config(n_per_cycle: int, n_cycles, hop, trend_order, n_harmonics) -> tuple[int, int, int, int]:
    if isinstance(n_cycles, bool) or int(n_cycles) != n_cycles or n_cycles < 1:
        raise ValueError(f"n_cycles must be an integer >= 1, got {n_cycles!r}")
    n_cycles = int(n_cycles)
    if hop is None:
        hop = n_per_cycle
    if isinstance(hop, bool) or int(hop) != hop or hop < 1:
        raise ValueError(f"hop must be an integer number of samples >= 1, got {hop!r}")
    if trend_order not in (0, 1, 2, 3):
        raise ValueError(f"trend_order must be 0, 1, 2 or 3, got {trend_order!r}")
    if isinstance(n_harmonics, bool) or int(n_harmonics) != n_harmonics or n_harmonics < 1:
        raise ValueError(f"n_harmonics must be an integer >= 1, got {n_harmonics!r}")
    if 2 * n_harmonics >= n_per_cycle:
        raise ValueError(
            f"n_harmonics must be below Nyquist: need 2 * n_harmonics < {n_per_cycle} "
            f"samples per cycle, got n_harmonics = {n_harmonics}"
        )
    return n_cycles, int(hop), int(trend_order), int(n_harmonics)


@lru_cache(maxsize=64)
def _basis_and_pinv(n_per_cycle: int, n_cycles: int, trend_order: int, n_harmonics: int):
    """Basis ``A`` (W x p), ``A^+`` (p x W), and ``[A^+; Q^T]`` (2p x W) with ``A = QR``.

    The extra rows ``Q^T`` give ``||Q^T y||**2 = y' A A^+ y``, the fitted energy, so one
    matmul yields both the coefficients and what the residual needs.
    """
    w = n_per_cycle * n_cycles
    n = np.arange(w, dtype=np.float64)
    half = 0.5 * (w - 1)
    u = (n - half) / half
    phi = 2.0 * np.pi * (np.arange(w) % n_per_cycle) / n_per_cycle
    cols = [u**p for p in range(trend_order + 1)]
    for h in range(1, n_harmonics + 1):
        cols += [np.cos(h * phi), np.sin(h * phi)]
    a = np.stack(cols, axis=1)
    if np.linalg.matrix_rank(a) < a.shape[1]:  # pragma: no cover - excluded by the config checks
        raise ValueError("demodulation basis is rank-deficient for this configuration")
    pinv = np.linalg.pinv(a)
    q, _ = np.linalg.qr(a)
    both = np.ascontiguousarray(np.concatenate([pinv, q.T]).T)  # (W, 2p), for y @ both
    for arr in (a, pinv, both):
        arr.setflags(write=False)
    return a, pinv, both


@lru_cache(maxsize=64)
def _rotations(n_per_cycle: int) -> np.ndarray:
    """``exp(-j 2 pi m / N)`` for ``m = 0..N-1``: phasor rotation for a window starting at phase m."""
    rot = np.exp(-2j * np.pi * np.arange(n_per_cycle) / n_per_cycle)
    rot.setflags(write=False)
    return rot


def projection_matrix(
    n_per_cycle: int,
    n_cycles: int = DEFAULT_N_CYCLES,
    trend_order: int = DEFAULT_TREND_ORDER,
    n_harmonics: int = DEFAULT_N_HARMONICS,
) -> tuple[np.ndarray, np.ndarray]:
    """Basis ``A`` (W x p) and projection ``A^+`` (p x W) used by :func:`demodulate`.

    Columns of ``A``: ``u**0 .. u**trend_order``, then ``cos(h phi), sin(h phi)`` for
    ``h = 1..n_harmonics`` (phase relative to the window's first sample). The carrier
    phasor (relative to the window start) is ``c[P+1] - 1j * c[P+2]`` with
    ``c = A^+ y`` and ``P = trend_order``; for white noise of variance ``sigma**2`` its
    covariance is ``sigma**2 * A^+ A^+.T`` (exact), which is how the noise tables in the
    module docstring and the tests were computed.

    Parameters
    ----------
    n_per_cycle : int
        Samples per carrier cycle ``N``.
    n_cycles, trend_order, n_harmonics : int
        As in :func:`demodulate`.

    Returns
    -------
    basis, pinv : ndarray
        Read-only arrays (cached).
    """
    n_cycles, _, trend_order, n_harmonics = _check_config(int(n_per_cycle), n_cycles, None, trend_order, n_harmonics)
    a, pinv, _ = _basis_and_pinv(int(n_per_cycle), n_cycles, trend_order, n_harmonics)
    return a, pinv


def demodulate(
    v,
    i,
    fs_hz: float,
    f_carrier_hz: float,
    axis: int = -1,
    n_cycles: int = DEFAULT_N_CYCLES,
    hop: int | None = None,
    trend_order: int = DEFAULT_TREND_ORDER,
    n_harmonics: int = DEFAULT_N_HARMONICS,
    first_index: int = 0,
) -> Demodulated:
    """Carrier phasors, DC levels and DC slopes of ``v`` and ``i``, one set per window.

    Windows of ``W = n_cycles * fs_hz / f_carrier_hz`` samples start at offsets
    ``0, hop, 2 hop, ...`` along ``axis`` (only complete windows); each is fitted by
    linear least squares with a polynomial DC trend of ``trend_order`` plus harmonics
    ``1..n_harmonics`` of the carrier (see the module docstring for why).

    Parameters
    ----------
    v : array_like
        Coil voltage samples (V).
    i : array_like
        Coil current samples (A), same shape as ``v``.
    fs_hz : float
        Sampling rate (Hz).
    f_carrier_hz : float
        Excitation frequency (Hz); ``fs_hz / f_carrier_hz`` must be an integer.
    axis : int, optional
        Time axis of ``v`` and ``i``. In the result this axis indexes windows.
    n_cycles : int, optional
        Window length in carrier cycles (default 2).
    hop : int, optional
        Samples between window starts (default one carrier cycle, ``N``).
    trend_order : {0, 1, 2, 3}, optional
        Degree of the DC polynomial (default 2: level, slope and curvature).
    n_harmonics : int, optional
        Highest carrier harmonic fitted (default 3; only the first is reported).
    first_index : int, optional
        Absolute board sample index of the first sample along ``axis``; sets the carrier
        phase reference (``2 pi f_c k / fs``) and ``start_index`` of the result.

    Returns
    -------
    Demodulated
        Per-window arrays of shape ``v.shape`` with ``axis`` replaced by the window count.

    Raises
    ------
    ValueError
        Non-integer samples per cycle, invalid options, mismatched shapes, or fewer
        than ``W`` samples along ``axis``.

    Notes
    -----
    A non-finite sample makes only the windows that contain it non-finite.
    """
    n_per_cycle = samples_per_cycle(fs_hz, f_carrier_hz)
    n_cycles, hop, trend_order, n_harmonics = _check_config(n_per_cycle, n_cycles, hop, trend_order, n_harmonics)
    v = np.asarray(v, dtype=np.float64)
    i = np.asarray(i, dtype=np.float64)
    if v.shape != i.shape:
        raise ValueError(f"v and i must have the same shape, got {v.shape} and {i.shape}")
    if v.ndim == 0:
        raise ValueError("v and i must be arrays with a time axis, got scalars")
    if isinstance(axis, bool) or int(axis) != axis or not -v.ndim <= axis < v.ndim:
        raise ValueError(f"axis {axis!r} is out of bounds for arrays of dimension {v.ndim}")
    axis = int(axis) % v.ndim
    if isinstance(first_index, bool) or int(first_index) != first_index:
        raise ValueError(f"first_index must be an integer sample index, got {first_index!r}")
    first_index = int(first_index)
    w = n_per_cycle * n_cycles
    n = v.shape[axis]
    if n < w:
        raise ValueError(f"need at least one window of {w} samples along axis {axis}, got {n}")
    y = np.stack([np.moveaxis(v, axis, -1), np.moveaxis(i, axis, -1)])  # (2, ..., n)
    res = _demodulate_last_axis(y, float(fs_hz), n_per_cycle, n_cycles, hop, trend_order, n_harmonics, first_index)
    for name, arr in res.items():
        if name != "start_index":
            res[name] = np.moveaxis(arr, -1, axis)
    nw = res["start_index"].shape[0]
    return Demodulated(
        **res,
        after_gap=np.zeros(nw, dtype=bool),
        fs_hz=float(fs_hz),
        f_carrier_hz=float(f_carrier_hz),
        window_samples=w,
        hop_samples=hop,
    )


def _demodulate_last_axis(
    y: np.ndarray,
    fs_hz: float,
    n_per_cycle: int,
    n_cycles: int,
    hop: int,
    trend_order: int,
    n_harmonics: int,
    first_index: int,
    windows: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Core: ``y`` is ``(2, ..., n)`` (voltage, current) with time on the last axis, n >= W.

    ``windows`` may supply the ``(2, ..., nw, W)`` window view directly (the streaming path
    builds it without :func:`sliding_window_view`'s overhead).
    """
    a, _, both = _basis_and_pinv(n_per_cycle, n_cycles, trend_order, n_harmonics)
    w, n_par = a.shape
    if windows is None:
        windows = sliding_window_view(y, w, axis=-1)[..., ::hop, :]  # (2, ..., nw, W), a view
    nw = windows.shape[-2]
    out = windows @ both  # (2, ..., nw, 2p): every window solved at once
    coef = out[..., :n_par]
    ortho = out[..., n_par:]
    # Residual sum of squares without forming the fit: SSR = y.y - ||Q'y||^2.
    ssr = (windows * windows).sum(axis=-1) - (ortho * ortho).sum(axis=-1)
    resid_rms = np.sqrt(np.maximum(ssr, 0.0) * (1.0 / (w - n_par)))
    start = first_index + hop * np.arange(nw, dtype=np.int64)
    # Phasor relative to the window start, rotated to the absolute index reference:
    # y = Re(Y_rel e^{j phi(k - s)}) = Re((Y_rel e^{-j phi(s)}) e^{j phi(k)}), phi(k) = 2 pi (k mod N) / N.
    rot = _rotations(n_per_cycle)[start % n_per_cycle]
    p = trend_order
    phasor = (coef[..., p + 1] - 1j * coef[..., p + 2]) * rot
    dc = coef[..., 0]
    # u = (n - c) / h with h = (W - 1) / 2 and t = (n - c) / fs, so d/dt = (fs / h) d/du.
    slope = coef[..., 1] * (fs_hz / (0.5 * (w - 1))) if trend_order >= 1 else np.zeros_like(dc)
    return {
        "v_ac_v": phasor[0],
        "i_ac_a": phasor[1],
        "v_dc_v": dc[0],
        "i_dc_a": dc[1],
        "dv_dt_v_per_s": slope[0],
        "di_dt_a_per_s": slope[1],
        "v_resid_rms_v": resid_rms[0],
        "i_resid_rms_a": resid_rms[1],
        "start_index": start,
    }


@dataclass
class StreamingDemodulator:
    """Streaming :func:`demodulate` over one board's sample stream, aligned to absolute phase.

    Windows start at absolute sample indices that are multiples of ``hop`` (so a given
    window is the same whatever the chunking, and phases agree across calls and gaps).
    Each :meth:`feed` returns every window completed by the new samples.

    Parameters
    ----------
    fs_hz, f_carrier_hz : float
        Stream rate and carrier frequency (Hz).
    n_cycles, hop, trend_order, n_harmonics : int
        As in :func:`demodulate`.

    Notes
    -----
    Indices are the board's *unwrapped* sample index (the wire carries it modulo 2**24;
    the ingest layer unwraps). A chunk starting past the next expected index is a gap:
    the partial window is dropped, demodulation resumes at the next aligned window, and
    that window has ``after_gap`` set. A chunk starting before the expected index
    (repeated or old samples) raises ``ValueError`` and leaves the state unchanged.
    """

    fs_hz: float
    f_carrier_hz: float
    n_cycles: int = DEFAULT_N_CYCLES
    hop: int | None = None
    trend_order: int = DEFAULT_TREND_ORDER
    n_harmonics: int = DEFAULT_N_HARMONICS
    next_index: int | None = None  # absolute index of the next expected sample (None before the first)
    _buf: np.ndarray = field(default_factory=lambda: np.empty((2, 0)), repr=False)
    _n_buf: int = field(default=0, repr=False)  # samples held: _buf[:, :_n_buf]
    _tail_start: int = field(default=0, repr=False)  # absolute index of _buf[:, 0]
    _gap_pending: bool = field(default=False, repr=False)

    def __post_init__(self) -> None:
        self._n_per_cycle = samples_per_cycle(self.fs_hz, self.f_carrier_hz)
        self.n_cycles, self.hop, self.trend_order, self.n_harmonics = _check_config(
            self._n_per_cycle, self.n_cycles, self.hop, self.trend_order, self.n_harmonics
        )
        self.window_samples = self._n_per_cycle * self.n_cycles
        _basis_and_pinv(self._n_per_cycle, self.n_cycles, self.trend_order, self.n_harmonics)
        self._buf = np.empty((2, 4 * (self.window_samples + self.hop)))

    def reset(self) -> None:
        """Forget all samples and the expected index (the next feed starts afresh, not as a gap)."""
        self.next_index = None
        self._n_buf = 0
        self._tail_start = 0
        self._gap_pending = False

    @property
    def delay_s(self) -> float:
        """Age of a window's centre when its last sample arrives, ``(W - 1) / (2 fs)`` (s)."""
        return 0.5 * (self.window_samples - 1) / float(self.fs_hz)

    def feed(self, v, i, first_index: int) -> Demodulated:
        """Add consecutive samples; return the windows they complete (possibly none).

        Parameters
        ----------
        v, i : array_like, 1-D
            Voltage (V) and current (A) samples, same length.
        first_index : int
            Absolute (unwrapped) board index of ``v[0]``.

        Returns
        -------
        Demodulated
            Windows completed by this call, oldest first (``len()`` may be 0).

        Raises
        ------
        ValueError
            Mismatched or non-1-D inputs, or ``first_index`` before the next expected index.
        """
        v = np.asarray(v, dtype=np.float64)
        i = np.asarray(i, dtype=np.float64)
        if v.ndim != 1 or i.ndim != 1 or v.shape != i.shape:
            raise ValueError(f"feed needs 1-D v and i of equal length, got shapes {v.shape} and {i.shape}")
        if isinstance(first_index, bool) or int(first_index) != first_index or first_index < 0:
            raise ValueError(f"first_index must be a non-negative integer, got {first_index!r}")
        first_index = int(first_index)
        if self.next_index is not None and first_index < self.next_index:
            raise ValueError(
                f"sample index {first_index} repeats or precedes the next expected index "
                f"{self.next_index} (old or duplicated samples)"
            )
        m = v.size
        if m == 0:
            return self._empty()
        if self.next_index is None or first_index > self.next_index:
            if self.next_index is not None:
                self._gap_pending = True
            self._n_buf = 0
            self._tail_start = first_index
        # Invariant: _buf[:, :_n_buf] holds samples _tail_start .. next_index - 1, contiguous.
        if self._n_buf + m > self._buf.shape[1]:
            grown = np.empty((2, 2 * (self._n_buf + m)))
            grown[:, : self._n_buf] = self._buf[:, : self._n_buf]
            self._buf = grown
        self._buf[0, self._n_buf : self._n_buf + m] = v
        self._buf[1, self._n_buf : self._n_buf + m] = i
        self._n_buf += m
        self.next_index = first_index + m
        hop, w = self.hop, self.window_samples
        s0 = -(-self._tail_start // hop) * hop  # first aligned window start not before the tail
        end = self.next_index
        n_win = (end - s0 - w) // hop + 1 if end - s0 >= w else 0
        res = None
        if n_win > 0:
            off = s0 - self._tail_start
            buf = self._buf
            # (2, n_win, W) view: window j starts at column off + j * hop.
            windows = np.ndarray(
                (2, n_win, w),
                dtype=np.float64,
                buffer=buf,
                offset=off * buf.strides[1],
                strides=(buf.strides[0], hop * buf.strides[1], buf.strides[1]),
            )
            res = _demodulate_last_axis(
                None,
                float(self.fs_hz),
                self._n_per_cycle,
                self.n_cycles,
                hop,
                self.trend_order,
                self.n_harmonics,
                s0,
                windows=windows,
            )
            keep_from = s0 + n_win * hop  # the next window's start
        else:
            keep_from = s0
        keep_from = min(keep_from, end)
        drop = keep_from - self._tail_start
        if drop > 0:
            keep = self._n_buf - drop
            self._buf[:, :keep] = self._buf[:, drop : self._n_buf]  # numpy handles the overlap
            self._n_buf = keep
            self._tail_start = keep_from
        if res is None:
            return self._empty()
        after_gap = np.zeros(n_win, dtype=bool)
        if self._gap_pending:
            after_gap[0] = True
            self._gap_pending = False
        return Demodulated(
            **res,
            after_gap=after_gap,
            fs_hz=float(self.fs_hz),
            f_carrier_hz=float(self.f_carrier_hz),
            window_samples=w,
            hop_samples=hop,
        )

    def _empty(self) -> Demodulated:
        z = np.zeros(0)
        zc = np.zeros(0, dtype=complex)
        return Demodulated(
            zc,
            zc,
            z,
            z,
            z,
            z,
            z,
            z,
            np.zeros(0, dtype=np.int64),
            np.zeros(0, dtype=bool),
            float(self.fs_hz),
            float(self.f_carrier_hz),
            self.window_samples,
            self.hop,
        )
