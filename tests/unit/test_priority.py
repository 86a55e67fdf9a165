"""Real-time priority of a process's threads (``server.realtime.priority``), in a child process:
raising the pytest process itself would leave it at a real-time priority."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root or CAP_SYS_NICE")

CHILD = r"""
import json, os, subprocess, sys, threading
from server.realtime.priority import raise_process_threads, reset_priority, set_realtime_priority

def policy(tid=0):
    return [os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority]

ready, stop = threading.Event(), threading.Event()
before = {}
def early():
    before["tid"] = threading.get_native_id(); ready.set(); stop.wait()
def control():
    set_realtime_priority(50); before["control"] = threading.get_native_id(); ready2.set(); stop.wait()
ready2 = threading.Event()
threading.Thread(target=early).start(); ready.wait()
threading.Thread(target=control).start(); ready2.wait()
raised = raise_process_threads(1)
late = {}
def later():
    late["policy"] = policy()
t = threading.Thread(target=later); t.start(); t.join()
child = subprocess.run([sys.executable, "-c",
    "import os, json; from server.realtime.priority import reset_priority as r\n"
    "a = os.sched_getscheduler(0); r(); print(json.dumps([a, os.sched_getscheduler(0)]))"],
    capture_output=True, text=True, check=True)
print(json.dumps({"raised": raised, "main": policy(), "early": policy(before["tid"]),
                  "control": policy(before["control"]), "later": late["policy"],
                  "child": json.loads(child.stdout)}))
stop.set()
"""


def test_every_thread_is_raised_below_the_control_thread_and_a_helper_process_resets_itself():
    out = subprocess.run(
        [sys.executable, "-c", CHILD],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))),
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    fifo, other = os.SCHED_FIFO, os.SCHED_OTHER
    assert got["main"] == [fifo, 1] and got["early"] == [fifo, 1]
    assert got["control"] == [fifo, 50], "a thread already at a real-time priority keeps it"
    assert got["later"] == [fifo, 1], "a thread started by a raised thread inherits the priority"
    assert got["raised"] >= 2
    assert got["child"] == [fifo, other], "a child process inherits the policy until reset_priority()"
