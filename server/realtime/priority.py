"""Real-time scheduling: the control thread's own priority, and the threads it waits on.

The service's scheduler thread runs at SCHED_FIFO ``priority``. It still waits on the other
threads of its process: on the interpreter lock, which any Python thread may hold (an RPC
worker, a zenoh callback, a recording writer), and on zenoh's own queues, shared with its
rx/tx threads. A thread at normal priority that holds one of them and is preempted by another
process stalls the control thread for a scheduler time slice (milliseconds): a priority
inversion. :func:`raise_process_threads` lifts every thread of the process to a real-time
priority below the control thread's, so such a holder is never preempted by an ordinary
process (docs/architecture.md).
"""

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
        log.info("real-time priority %d not available (%s): the control thread runs at normal priority", priority, exc)
        return False
    log.info("control thread at SCHED_FIFO priority %d", priority)
    return True


def raise_process_threads(priority: int) -> int:
    """Give every thread of this process that runs at normal priority SCHED_FIFO ``priority``.

    Threads already at a real-time priority keep theirs; threads started later by a raised
    thread inherit the priority (a child *process* does too: see :func:`reset_priority`).
    Returns how many threads were raised (0 where the process may not, logged).
    """
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError as exc:
        log.info("threads not raised to real-time priority (%s)", exc)
        return 0
    raised = 0
    for tid in tids:
        try:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                continue
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(priority)))
            raised += 1
        except ProcessLookupError:  # the thread ended meanwhile
            continue
        except (AttributeError, OSError, ValueError) as exc:
            log.info("threads not raised to real-time priority %d (%s)", priority, exc)
            return raised
    log.info("%d thread(s) of the process at SCHED_FIFO priority %d (below the control thread)", raised, priority)
    return raised


def reset_priority() -> None:
    """Run the calling process at normal priority (a child started by a real-time thread
    inherits its policy; a helper process such as the Meshcat server must not keep it)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
