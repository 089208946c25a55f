"""Scheduling requests for the Z loop's thread, at normal priority (Linux).

``request_short_slice``: ask the kernel's EEVDF scheduler (Linux 6.12 and later) for a
short time slice for the calling thread, policy ``SCHED_OTHER`` and nice unchanged (no
privilege needed). A thread with a shorter slice gets an earlier virtual deadline when
it wakes and may preempt a CPU-bound thread at once instead of waiting for its slice to
end; its share of the CPU is unchanged. Measured on the 2-core VM with three CPU-bound
processes beside a thread waking on a 30 ms grid: the worst lateness went from about
7 ms to about 5 ms. Older kernels take the call and ignore the slice.
"""

from __future__ import annotations

import ctypes
import os
import sys

#: ``sched_setattr`` on x86-64 Linux.
_SYS_SCHED_SETATTR = 314


class _SchedAttr(ctypes.Structure):
    _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32), ("sched_flags", ctypes.c_uint64),
                ("sched_nice", ctypes.c_int32), ("sched_priority", ctypes.c_uint32),
                ("sched_runtime", ctypes.c_uint64), ("sched_deadline", ctypes.c_uint64),
                ("sched_period", ctypes.c_uint64), ("sched_util_min", ctypes.c_uint32),
                ("sched_util_max", ctypes.c_uint32)]


def request_short_slice(slice_s: float) -> bool:
    """Ask for a ``slice_s`` time slice (s; the kernel accepts 0.1 ms to 100 ms) for the
    calling thread at its present nice value, ``SCHED_OTHER``. True when the kernel took
    the request; False (nothing changed) elsewhere than x86-64 Linux or when refused."""
    if not sys.platform.startswith("linux") or os.uname().machine != "x86_64":
        return False
    attr = _SchedAttr()
    attr.size = ctypes.sizeof(_SchedAttr)
    attr.sched_policy = 0  # SCHED_OTHER
    attr.sched_nice = os.getpriority(os.PRIO_PROCESS, 0)
    attr.sched_runtime = int(slice_s * 1e9)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.syscall(_SYS_SCHED_SETATTR, 0, ctypes.byref(attr), 0) == 0
    except (OSError, AttributeError):
        return False
