"""The service process runs its control thread at SCHED_FIFO 50 and every other thread, those
started later for a session included, at SCHED_FIFO 1: a thread holding the interpreter lock or
a zenoh queue is never preempted by an ordinary process while the control thread waits for it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.support.stack import Stack, wait_until

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root or CAP_SYS_NICE"),
]


def thread_policies(pid: int) -> dict[int, tuple[int, int]]:
    """``{tid: (policy, real-time priority)}`` of every thread of ``pid`` (from /proc)."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            fields = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:  # the thread ended meanwhile
            continue
        out[int(tid)] = (int(fields[38]), int(fields[37]))  # stat fields 41 (policy), 40 (rt_priority)
    return out


def test_service_threads_run_below_its_control_thread_at_a_realtime_priority(tmp_path):
    with Stack(tmp_path, api=False) as st:
        pid = st.procs["service"].pid
        st.start_sim("planar3", "r1")
        before = set(thread_policies(pid))
        created = st.rpc("session.create", {"body": {"robot_id": "r1"}})  # its recorder's writer starts
        assert created["ok"], created
        policies = wait_until(
            lambda: (p := thread_policies(pid)) and set(p) - before and p,
            20,
            message="a thread started for the session",
        )
        fifo = os.SCHED_FIFO
        assert [tid for tid, p in policies.items() if p == (fifo, 50)], "no control thread at priority 50"
        normal = {tid: p for tid, p in policies.items() if p not in ((fifo, 50), (fifo, 1))}
        assert not normal, f"threads of the service outside SCHED_FIFO 1 / 50: {normal}"
        assert all(policies[tid] == (fifo, 1) for tid in set(policies) - before)
