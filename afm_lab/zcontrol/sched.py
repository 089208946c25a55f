"""Scheduling requests for the Z loop's thread and process, at normal priority (Linux).

``request_short_slice``: ask the kernel's EEVDF scheduler (Linux 6.12 and later) for a
short time slice for the calling thread, policy ``SCHED_OTHER`` and nice unchanged (no
privilege needed). A thread with a shorter slice gets an earlier virtual deadline when
it wakes and may preempt a CPU-bound thread at once instead of waiting for its slice to
end; its share of the CPU is unchanged. Measured on the 2-core VM with three CPU-bound
processes beside a thread waking on a 30 ms grid: the worst lateness went from about
7 ms to about 5 ms. Older kernels take the call and ignore the slice.

``own_session``: make the calling process the leader of a session of its own. With the
kernel's automatic task groups (``/proc/sys/kernel/sched_autogroup_enabled``, on by
default in desktop kernels) every session is a group that gets its fair share of the CPU
as a whole, so the CPU-bound work of the session it left (the GUI's plots, analyses,
studies, the virtual plant, anything started from the same terminal) no longer competes
with it thread by thread. Measured with the short slice and no spin before the deadline
(``zcontrol.loop_process.HOST_SPIN_S``), three CPU-bound processes beside it: p99 of
|period - 30 ms| 0.04-0.07 ms, against 2.4-4 ms without its own session. Beside the
GUI's load, though, a group of its own was now and then starved for 10-100 ms, so the Z
loop's host does not use it (``loop_process.HOST_OWN_SESSION``).

Why no spin: a thread that busy-waits the last millisecond runs past its 0.1 ms slice
and owes the CPU when it next wakes (EEVDF: not eligible), so it waits for the
scheduler's next tick (4 ms at 250 Hz) instead of preempting at once: lateness spread
over 0-4 ms.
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


def own_session() -> bool:
    """Make the calling process a session leader (``os.setsid``), so it is a scheduling
    group of its own under the kernel's automatic task groups. The process keeps its
    parent; it no longer gets the terminal's signals (Ctrl-C). True when it is the leader
    of its own session afterwards; False (nothing changed) where sessions do not exist
    or the call is refused (already a process-group leader)."""
    if not hasattr(os, "setsid"):
        return False
    try:
        os.setsid()
    except OSError:
        pass
    return in_own_session()


def in_own_session() -> bool:
    """True when the calling process leads its own session (``own_session``)."""
    try:
        return os.getsid(0) == os.getpid()
    except (AttributeError, OSError):
        return False
