"""Where the simulator's ground truth goes: Zenoh (TRUTH v1), an .npz file, or memory.

The boards produce truth at the stream rate (sample ``k`` is the physical state at stream sample
``k``'s instant); :mod:`solenoid_sim.runner` stamps it with host ``CLOCK_REALTIME`` nanoseconds and
hands :class:`~solenoid_protocol.payloads.TruthBlock`\\ s to a :class:`TruthSink`. Truth never goes on
the CAN bus and the service never reads it; tests and benchmarks compare the service's estimates with
it. The Zenoh session is loopback-only unless the user hands a config file of their own:
:func:`zenoh_config` builds one with explicit ``tcp/127.0.0.1`` endpoints and scouting off.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import defaultdict
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from solenoid_protocol import payloads
from solenoid_protocol.payloads import TRUTH_FIELDS, TruthBlock

log = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_ZENOH_LISTEN",
    "zenoh_config",
    "TruthSink",
    "MemoryTruthSink",
    "NpzTruthRecorder",
    "ZenohTruthPublisher",
    "TeeTruthSink",
    "concat_blocks",
    "load_truth_file",
    "window_mean",
]

#: The simulator listens here by default; subscribers (tests, benchmarks) connect to it.
DEFAULT_ZENOH_LISTEN = "tcp/127.0.0.1:7448"


def zenoh_config(
    listen: Sequence[str] | None = (DEFAULT_ZENOH_LISTEN,),
    connect: Sequence[str] = (),
    config_file: str | os.PathLike | None = None,
) -> Any:
    """A ``zenoh.Config``: a standard JSON5 file as is, or explicit loopback endpoints, no scouting.

    With explicit endpoints both lists are always written (an unset ``listen`` would make a peer
    listen on every interface); an endpoint off the loopback interface is a ``ValueError``
    (:func:`solenoid_protocol.zenoh_config.loopback_config`): beyond loopback, hand a config file.
    """
    import zenoh

    from solenoid_protocol.zenoh_config import loopback_config

    if config_file is not None:
        return zenoh.Config.from_file(os.fspath(config_file))
    return loopback_config(listen=list(listen or ()), connect=list(connect or ()))


class TruthSink:
    """Receives truth blocks per board (``board`` is ``payloads.board_name(serial)``)."""

    def publish(self, board: str, block: TruthBlock) -> None:
        raise NotImplementedError

    def close(self) -> None:
        """Flush and release resources (idempotent)."""

    def __enter__(self) -> TruthSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def concat_blocks(blocks: Iterable[TruthBlock]) -> dict[str, np.ndarray]:
    """Join blocks into arrays: ``t_ns``, ``sample_index`` and one array per truth field."""
    blocks = list(blocks)
    if not blocks:
        return {
            "t_ns": np.zeros(0, np.int64),
            "sample_index": np.zeros(0, np.int64),
            **{f: np.zeros(0) for f in TRUTH_FIELDS},
        }
    out: dict[str, np.ndarray] = {
        "t_ns": np.concatenate([b.t_ns for b in blocks]),
        "sample_index": np.concatenate(
            [b.sample_index0 + np.arange(len(b.data[TRUTH_FIELDS[0]]), dtype=np.int64) for b in blocks]
        ),
    }
    for f in blocks[0].data:
        out[f] = np.concatenate([np.asarray(b.data[f]) for b in blocks])
    return out


def window_mean(
    sample_index: np.ndarray, values: np.ndarray, first_index, n_samples: int, *, full: bool = False
) -> np.ndarray:
    """Mean of a truth series over the sample windows ``[first, first + n_samples)``, one per ``first``.

    An estimate describes its demodulation window (whole carrier cycles), not an instant: the
    truth at one sample carries the carrier's own ripple (a weight riding on the mover feels
    the 1 kHz force of the excitation, several mN), and estimates phase-locked to the carrier
    sample it at the same phase every time, which turns the ripple into an offset. Comparing
    with the truth averaged over the estimate's own window removes it.

    Parameters
    ----------
    sample_index : ndarray of int, shape (n,)
        The truth's board sample indices, ascending (gaps allowed).
    values : ndarray, shape (n,)
        The truth field at those indices (SI).
    first_index : array_like of int
        First sample index of each window (fractional values are rounded).
    n_samples : int
        Window length (samples).
    full : bool
        Require every sample of a window to be in the truth (else NaN); by default a window
        partly outside the truth is averaged over the samples it has (NaN only if none).

    Returns
    -------
    ndarray of float, shape of ``first_index``
    """
    if n_samples < 1:
        raise ValueError(f"window_mean: n_samples must be >= 1, got {n_samples}")
    idx = np.asarray(sample_index)
    v = np.asarray(values, dtype=np.float64)
    if idx.shape != v.shape or idx.ndim != 1:
        raise ValueError(f"window_mean: sample_index {idx.shape} and values {v.shape} must be equal 1-d shapes")
    first = np.round(np.asarray(first_index, dtype=np.float64)).astype(np.int64)
    lo = np.searchsorted(idx, first, "left")
    hi = np.searchsorted(idx, first + int(n_samples), "left")
    bad = ~np.isfinite(v)
    # Cumulative sums make every window O(1); a non-finite sample is counted apart so that it
    # spoils only the windows that contain it, not every later one.
    csum = np.concatenate([[0.0], np.cumsum(np.where(bad, 0.0, v))])
    nbad = np.concatenate([[0], np.cumsum(bad)])
    count = hi - lo
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (csum[hi] - csum[lo]) / count
    out[(count < (int(n_samples) if full else 1)) | (nbad[hi] > nbad[lo])] = np.nan
    return out


class MemoryTruthSink(TruthSink):
    """Keeps every block in memory (tests)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.blocks: dict[str, list[TruthBlock]] = defaultdict(list)

    def publish(self, board: str, block: TruthBlock) -> None:
        with self._lock:
            self.blocks[board].append(block)

    def arrays(self, board: str) -> dict[str, np.ndarray]:
        with self._lock:
            blocks = list(self.blocks.get(board, ()))
        return concat_blocks(blocks)


class NpzTruthRecorder(MemoryTruthSink):
    """Records truth and writes ``path`` (``.npz``) at :meth:`close`.

    Arrays are named ``<board>/<field>`` (plus ``<board>/t_ns`` and ``<board>/sample_index``);
    :func:`load_truth_file` reads them back per board.
    """

    def __init__(self, path: str | os.PathLike):
        super().__init__()
        self.path = os.fspath(path)
        self._closed = False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        arrays = {}
        for board in list(self.blocks):
            for name, arr in self.arrays(board).items():
                arrays[f"{board}/{name}"] = arr
        tmp = self.path + ".tmp.npz"
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, self.path)
        log.info("truth written to %s (%d boards)", self.path, len(self.blocks))


def load_truth_file(path: str | os.PathLike) -> dict[str, dict[str, np.ndarray]]:
    """``{board: {field: array}}`` from a file written by :class:`NpzTruthRecorder`."""
    out: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    with np.load(os.fspath(path)) as z:
        for key in z.files:
            board, _, name = key.partition("/")
            out[board][name] = z[key]
    return dict(out)


class ZenohTruthPublisher(TruthSink):
    """Publishes TRUTH v1 payloads on ``<truth_prefix>/<board>/truth``."""

    def __init__(self, config: Any = None, prefix: str = payloads.DEFAULT_TRUTH_PREFIX, session: Any = None):
        import zenoh

        self._zenoh = zenoh
        self._own_session = session is None
        self.session = session if session is not None else zenoh.open(config if config is not None else zenoh_config())
        self.prefix = prefix
        self._encoding = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(payloads.TRUTH_SCHEMA)
        self._publishers: dict[str, Any] = {}
        self._closed = False

    def publish(self, board: str, block: TruthBlock) -> None:
        pub = self._publishers.get(board)
        if pub is None:
            pub = self.session.declare_publisher(payloads.truth_key(board, self.prefix), encoding=self._encoding)
            self._publishers[board] = pub
        pub.put(payloads.encode_truth(block))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:  # pragma: no cover - best effort on shutdown
                pass
        if self._own_session:
            self.session.close()


class TeeTruthSink(TruthSink):
    """Hands every block to several sinks."""

    def __init__(self, sinks: Iterable[TruthSink | None]):
        self.sinks = [s for s in sinks if s is not None]

    def publish(self, board: str, block: TruthBlock) -> None:
        for s in self.sinks:
            s.publish(board, block)

    def close(self) -> None:
        for s in self.sinks:
            s.close()
