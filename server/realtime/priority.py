"""Real-time scheduling of the calling thread (the service's scheduler, the simulator's loop)."""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)


def set_realtime_priority(priority: int) -> bool:
    """Give the calling thread SCHED_FIFO ``priority`` if the process may (root or
    CAP_SYS_NICE); log and go on without it otherwise. Returns whether it was set."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (AttributeError, OSError, ValueError) as exc:
        log.info("real-time priority %d not available (%s): the control thread runs at normal priority",
                 priority, exc)  # fmt: skip
        return False
    log.info("control thread at SCHED_FIFO priority %d", priority)
    return True
