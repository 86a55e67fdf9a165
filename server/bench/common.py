"""What every benchmark shares: one error type, free ports, percentiles, CPU seconds per process.

Figures are printed (JSON), never asserted; see the README's "Measured" figures.
"""

from __future__ import annotations

import socket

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
