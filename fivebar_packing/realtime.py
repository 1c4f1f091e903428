"""Keeping the motor-rate threads on time: real-time scheduling where the OS permits it, and no
long garbage collections."""

from __future__ import annotations

import gc
import os


def freeze_long_lived() -> None:
    """Collect once, then move every object alive now (modules, nodes, start-up data: they live as
    long as the process) out of the collector's sight. A full collection holds the GIL while it
    walks every object; over a whole process that is many motor periods of the Python threads."""
    gc.collect()
    gc.freeze()


def release_long_lived() -> None:
    """Undo freeze_long_lived as the process ends: what the node held (native objects too, such as
    ruckig's moves) is collected while the interpreter still runs, rather than left alive into its
    finalisation, where nanobind reports each such object as a leak."""
    gc.unfreeze()
    gc.collect()


def realtime_priority(priority: int) -> bool:
    """SCHED_FIFO at `priority` for the calling thread; False where not permitted (it needs root
    or CAP_SYS_NICE: `setcap cap_sys_nice+ep` on the interpreter, or a systemd unit with
    LimitRTPRIO). On a loaded machine a motor-rate thread's timing error is mostly the wait for a
    CPU; these threads sleep most of each period, so they cannot starve the rest."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, OSError):
        return False


def name_native_thread(name: str) -> None:
    """The calling thread's name as the OS shows it (top -H, ps -L, /proc/*/task/*/comm; at most
    15 bytes): Python's thread names stay inside Python, and a CPU figure per thread needs them."""
    try:
        import ctypes
        ctypes.CDLL(None).prctl(15, name.encode()[:15])  # PR_SET_NAME
    except (OSError, AttributeError):
        pass
