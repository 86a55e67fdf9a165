"""What every benchmark shares: one error type, free ports, percentiles, CPU seconds per process.

Figures are printed (JSON), never asserted; see the README's "Measured" figures.
"""

from __future__ import annotations

import asyncio
import socket
from concurrent.futures import ThreadPoolExecutor

import numpy as np

HOST = "127.0.0.1"


class BenchError(RuntimeError):
    """The benchmark could not run (a process died, a step timed out): one line for the CLI."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def percentiles(samples_s) -> dict:
    """``n``, p50/p90/p99/max/mean in ms of durations given in seconds."""
    a = np.asarray(samples_s, dtype=float) * 1000.0
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "p50_ms": float(np.percentile(a, 50)),
        "p90_ms": float(np.percentile(a, 90)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "mean_ms": float(a.mean()),
    }


def cpu_seconds(pids: dict[str, int]) -> dict[str, float | None]:
    """User + system CPU seconds of each named process so far (None once it is gone)."""
    import psutil

    out = {}
    for name, pid in pids.items():
        try:
            t = psutil.Process(pid).cpu_times()
            out[name] = t.user + t.system
        except psutil.Error:
            out[name] = None
    return out


def run_coroutine(coroutine):
    """Run ``coroutine`` to its end on an event loop of its own, and return its result.

    A thread of its own when the calling thread already runs a loop (Playwright's sync API
    keeps one running in the main thread of a test session), where ``asyncio.run`` refuses.
    """
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coroutine)
    with ThreadPoolExecutor(1, thread_name_prefix="bench-loop") as worker:
        return worker.submit(asyncio.run, coroutine).result()  # re-raises the coroutine's error here
