"""Real-time scheduling of the loop's process and its helper threads (Linux).

The loop's process asks for SCHED_FIFO (root or CAP_SYS_NICE) and a CPU of its own; the threads
beside the loop in that process (the skeleton worker, the snapshot publisher, the pumps) inherit
both, so they give the priority back: the loop preempts them whenever a tick is due. Every step says in words
what it got, and where it was not permitted, why.
"""

from __future__ import annotations

import os


def promote_process() -> str:
    """SCHED_FIFO (else nice -10, else nothing), pinning to the last CPU where allowed, and a
    0.2 ms GIL switch interval (a helper thread holding the GIL yields it that fast)."""
    import sys

    sys.setswitchinterval(2e-4)
    got = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        got.append("SCHED_FIFO")
    except (AttributeError, OSError, PermissionError):
        try:
            os.nice(-10)
            got.append("nice -10 (SCHED_FIFO not permitted: run as root or grant CAP_SYS_NICE)")
        except (AttributeError, OSError, PermissionError):
            got.append("normal priority (neither SCHED_FIFO nor nice permitted)")
    try:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) > 1:
            os.sched_setaffinity(0, {cpus[-1]})
            got.append(f"pinned to CPU {cpus[-1]}")
        else:
            got.append("one CPU: not pinned")
    except (AttributeError, OSError, PermissionError):
        got.append("CPU affinity not permitted")
    return ", ".join(got)


def demote_current_thread() -> None:
    """This thread back to normal priority (Linux: pid 0 = the calling thread), on the loop's CPU:
    the SCHED_FIFO loop then preempts it the moment a tick is due, and with a short GIL switch
    interval (:func:`promote_process`) takes the GIL back within ~0.2 ms. (Moved to another CPU
    instead, it would run in parallel and hold the GIL when the loop wakes: measured worse.)
    Silently nothing where not permitted or not Linux."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError, PermissionError):
        pass


PR_SET_TIMERSLACK = 29  # linux/prctl.h


def tighten_timer_slack() -> str:
    """This thread's timer slack to 1 ns (Linux ``prctl(PR_SET_TIMERSLACK)``, allowed without
    privileges): a normal thread's sleeps may end up to 50 us late by default, which is jitter the
    loop need not have (SCHED_FIFO threads have no slack anyway). Says in words what it got."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) != 0:
            return f"timer slack not changed (prctl: errno {ctypes.get_errno()})"
        return "timer slack 1 ns"
    except (OSError, AttributeError):
        return "timer slack not changed (not Linux)"
