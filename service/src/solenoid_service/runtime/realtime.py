"""What a real-time host gives the service: CPU affinity, scheduling policy and priority, locked memory.

Opt-in (``[realtime]`` in the config; everything off by default) and applied once, by
:func:`apply_realtime`, before the service starts its threads or opens Zenoh. Linux threads
inherit their creator's CPU mask and scheduling policy (glibc's default ``PTHREAD_INHERIT_SCHED``),
so the ingest thread, the command sender, python-can's and Zenoh's own threads run with what was
asked; threads that already exist (OpenBLAS starts its pool when numpy is imported, which any
import of the protocol package does) are set one by one, from ``/proc/self/task``.
``mlockall(MCL_CURRENT | MCL_FUTURE)`` keeps every page resident, so a page fault on a cold code
path cannot stall the ingest loop.

Strict: a setting that cannot be applied (no ``CAP_SYS_NICE`` or ``LimitRTPRIO=`` for a real-time
policy, no ``CAP_IPC_LOCK`` or ``LimitMEMLOCK=`` for locking, a CPU the process may not use) stops
the start with a :class:`~solenoid_service.errors.ConfigError` naming the key and what to grant,
rather than running with less than the operator asked for and calling it real-time.
Measured effect and recommended values: deploy/README.md, "A real-time host".
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import threading

from ..config import RealtimeConfig
from ..errors import ConfigError

__all__ = ["apply_realtime", "current_realtime"]

POLICIES = {
    "other": os.SCHED_OTHER,
    "batch": os.SCHED_BATCH,
    "idle": os.SCHED_IDLE,
    "fifo": os.SCHED_FIFO,
    "rr": os.SCHED_RR,
}
_NAMES = {v: k for k, v in POLICIES.items()}
MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux


def _mlockall() -> None:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def _each_thread(apply) -> None:
    """``apply(tid)`` for this process's threads, the calling one first. A thread that ends in
    between is skipped; an error on the calling thread is raised (it decides for all)."""
    me = threading.get_native_id()
    apply(me)
    try:
        others = [int(t) for t in os.listdir("/proc/self/task") if int(t) != me]
    except OSError:  # no /proc: the calling thread only (later threads still inherit it)
        others = []
    for tid in others:
        try:
            apply(tid)
        except ProcessLookupError:
            pass


def apply_realtime(rt: RealtimeConfig) -> dict:
    """Apply ``rt`` to this process (call from the main thread before any other thread exists).

    Returns :func:`current_realtime` afterwards (for the log and health). Raises ConfigError when a
    setting cannot be applied.
    """
    if rt.cpu_affinity:
        allowed = os.sched_getaffinity(0)
        missing = sorted(set(rt.cpu_affinity) - allowed)
        if missing:
            raise ConfigError(
                f"realtime.cpu_affinity: CPU(s) {missing} are not available to this process "
                f"(allowed: {sorted(allowed)}), got {list(rt.cpu_affinity)}"
            )
        _each_thread(lambda tid: os.sched_setaffinity(tid, set(rt.cpu_affinity)))
    if rt.scheduling_policy != "other" or rt.scheduling_priority:
        policy = POLICIES[rt.scheduling_policy]
        try:
            _each_thread(lambda tid: os.sched_setscheduler(tid, policy, os.sched_param(rt.scheduling_priority)))
        except PermissionError as err:
            raise ConfigError(
                f"realtime.scheduling_policy: {rt.scheduling_policy} at priority "
                f"{rt.scheduling_priority} not permitted ({err.strerror}); grant CAP_SYS_NICE or "
                f'LimitRTPRIO={rt.scheduling_priority} (systemd), or choose policy "other"'
            ) from err
    if rt.lock_memory:
        try:
            _mlockall()
        except OSError as err:
            hint = (
                "grant CAP_IPC_LOCK or LimitMEMLOCK=infinity (systemd)"
                if err.errno in (errno.EPERM, errno.ENOMEM)
                else "see mlockall(2)"
            )
            raise ConfigError(f"realtime.lock_memory: mlockall failed ({err.strerror}); {hint}") from err
    return current_realtime()


def current_realtime() -> dict:
    """This thread's CPU mask and policy, and the process's locked memory (health's ``realtime``)."""
    locked_kib = None
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmLck:"):
                    locked_kib = int(line.split()[1])
    except OSError:
        pass
    policy = os.sched_getscheduler(0)
    return {
        "cpu_affinity": sorted(os.sched_getaffinity(0)),
        "scheduling_policy": _NAMES.get(policy & ~getattr(os, "SCHED_RESET_ON_FORK", 0), str(policy)),
        "scheduling_priority": os.sched_getparam(0).sched_priority,
        "locked_memory_kib": locked_kib,
    }
