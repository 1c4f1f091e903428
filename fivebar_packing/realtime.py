"""Real-time scheduling for the motor-rate threads, where the OS permits it."""

from __future__ import annotations

import os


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
