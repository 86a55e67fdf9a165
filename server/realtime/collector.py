"""Garbage collection in the control process: start-up objects frozen, every pause timed.

CPython's cyclic collector runs in whichever thread allocates when a generation's threshold is
crossed, and holds the interpreter lock until it is done. A full collection (generation 2)
walks every tracked object; in the service, after start-up (numba, Pinocchio, pydantic, the
restored sessions), that took 60-100 ms, and it ran in the middle of a control tick
(``dmp-coach bench scale``, README "Measured here"). :func:`freeze_start_up` collects once and
moves everything alive then to the permanent generation (:func:`gc.freeze`): those objects live
as long as the process anyway, and later collections walk only what came after them.
:class:`GcPauses` times every collection, per generation, for the service's stats.
"""

from __future__ import annotations

import gc
import time

GENERATIONS = 3


def freeze_start_up() -> int:
    """Collect once, then exclude every object alive now from later collections.

    Call it when start-up is over and before the control loop runs (the collection itself is a
    full one). Objects created later are collected as usual. Returns how many were frozen.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class GcPauses:
    """Counts and times the collector's runs (``gc.callbacks``), per generation.

    ``install`` / ``uninstall`` add and remove the callback; ``stats`` may be read from any
    thread (the figures are plain numbers, written by whichever thread collected).
    """

    def __init__(self, clock=time.perf_counter) -> None:
        self.clock = clock
        self.collections = [0] * GENERATIONS
        self.pause_s = [0.0] * GENERATIONS
        self.max_pause_s = [0.0] * GENERATIONS
        self._started = 0.0

    def install(self) -> None:
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)

    def uninstall(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._started = self.clock()
            return
        g = int(info["generation"])
        pause = self.clock() - self._started
        self.collections[g] += 1
        self.pause_s[g] += pause
        if pause > self.max_pause_s[g]:
            self.max_pause_s[g] = pause

    def stats(self) -> dict:
        """``collections``, ``pause_ms_total`` and ``pause_ms_max`` per generation (lists of
        three), and ``frozen``: the objects excluded by :func:`freeze_start_up`."""
        return {
            "collections": list(self.collections),
            "pause_ms_total": [round(1e3 * s, 3) for s in self.pause_s],
            "pause_ms_max": [round(1e3 * s, 3) for s in self.max_pause_s],
            "frozen": gc.get_freeze_count(),
        }
