"""The Meshcat ports of one service: each session's viewer gets its own port.

With ``--meshcat-port P`` the viewers take ``P``, ``P + 1``, ... (``MESHCAT_PORTS`` of them, the
lowest free first; a session gives its port back when it ends). Without it, or when every port
is taken, Meshcat picks a free port itself.
"""

from __future__ import annotations

import logging
import threading

log = logging.getLogger(__name__)

#: Meshcat ports per service: session viewers get ``port + i``, i < MESHCAT_PORTS.
MESHCAT_PORTS = 10


class MeshcatPorts:
    """The port pool of the sessions' Meshcat viewers.

    Parameters
    ----------
    enabled : start a viewer per session (``--meshcat``)
    host : the viewers' bind address
    port : the first port of the pool, None for a free port per viewer
    """

    def __init__(self, enabled: bool, host: str, port: int | None):
        self.enabled = bool(enabled)
        self.host = host
        self.port = port
        self._claimed: set[int] = set()
        self._lock = threading.Lock()

    def claim(self) -> int | None:
        """The lowest free port of the pool, None when there is no pool or all are taken."""
        if not self.port:
            return None
        with self._lock:
            for i in range(MESHCAT_PORTS):
                port = int(self.port) + i
                if port not in self._claimed:
                    self._claimed.add(port)
                    return port
        log.warning("all %d meshcat ports from %s are taken: the viewer picks a free port", MESHCAT_PORTS, self.port)
        return None

    def release(self, port: int | None) -> None:
        """Give ``port`` back to the pool (None: nothing was claimed)."""
        if port is not None:
            with self._lock:
                self._claimed.discard(port)

    def open_viewer(self, s) -> None:
        """Start session ``s``'s viewer on a port of the pool, when viewers are on."""
        if self.enabled:
            s.open_viewer(self.host, self.claim())

    def health(self) -> dict:
        """The ``meshcat`` entry of the ``health`` RPC."""
        return {"enabled": self.enabled, "host": self.host, "port": self.port}
