"""Process-wide settings the running service needs: BLAS threads and the GIL switch interval.

Both change the whole interpreter, not one object, so they live here rather than in the
part that benefits: :class:`ProcessTuning` applies them when the service starts and puts
back what it changed when it stops. Nothing here knows CAN or Zenoh.
"""

from __future__ import annotations

import ctypes
import os
import sys

SWITCH_INTERVAL_S = 0.001  # GIL hand-over: a thread woken by its socket waits at most this long


def limit_blas_threads(n: int = 1) -> int:
    """Run every OpenBLAS loaded in this process (numpy's, scipy's) on ``n`` threads.

    The pipeline's matrices are tiny: BLAS threads gain nothing there, but an OpenBLAS worker
    spins for a while after every call it was woken for, which costs the service up to half a
    core at 16 boards. ``OPENBLAS_NUM_THREADS`` set by the user is respected. Returns the number
    of libraries changed (0 where none is loaded or this is not Linux).
    """
    if os.environ.get("OPENBLAS_NUM_THREADS") or not sys.platform.startswith("linux"):
        return 0
    try:
        with open("/proc/self/maps") as fh:
            libs = {ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ln.rstrip().split()[-1].startswith("/")}
    except OSError:
        return 0
    changed = 0
    for path in sorted(libs):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for sym in (
            "openblas_set_num_threads",
            "scipy_openblas_set_num_threads",
            "scipy_openblas_set_num_threads64_",
            "openblas_set_num_threads64_",
        ):
            fn = getattr(lib, sym, None)
            if fn is not None:
                fn.argtypes = [ctypes.c_int]
                fn.restype = None
                fn(int(n))
                changed += 1
                break
    return changed


class ProcessTuning:
    """One BLAS thread, and a GIL switch interval of at most :data:`SWITCH_INTERVAL_S`.

    The ingest thread wakes on a socket while estimation or Zenoh threads hold the GIL; with
    Python's default 5 ms interval a frame could wait that long before it is read. The interval
    is restored on :meth:`restore` unless someone else changed it meanwhile; the BLAS setting is
    left as it is (nothing else in the process gains from BLAS threads on these matrix sizes).
    """

    def __init__(self) -> None:
        self._prev_switch_s: float | None = None

    def apply(self) -> None:
        limit_blas_threads(1)
        if sys.getswitchinterval() > SWITCH_INTERVAL_S:
            self._prev_switch_s = sys.getswitchinterval()
            sys.setswitchinterval(SWITCH_INTERVAL_S)

    def restore(self) -> None:
        if self._prev_switch_s is not None and sys.getswitchinterval() == SWITCH_INTERVAL_S:
            sys.setswitchinterval(self._prev_switch_s)
