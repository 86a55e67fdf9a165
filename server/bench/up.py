"""A benchmark's own ``dmp-coach up``: its processes, and a small HTTP client for its API.

The processes of ``up`` (router, service, one sim per robot, API; its plan and credentials,
``server.stack.commands.build_plan``) run as separate processes in a temporary data dir under
a ``Supervisor`` that always stops them (``bench api``, ``bench soak``).
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from server.bench.common import HOST, BenchError, free_port


@dataclass
class UpProcesses:
    """The running processes of ``up``: what a benchmark reaches them by."""

    api_port: int
    pids: dict[str, int]  # by child name ("service", "sim planar3", ...)
    observer: object  # a zenoh session of the observer identity, on the stack's router
    supervisor: object  # server.stack.supervisor.Supervisor
    log_text: str = ""  # every process's output, once they are stopped

    def check(self) -> None:
        """``ChildDied`` if a process has died."""
        self.supervisor.check()


@contextmanager
def up_processes(robots, prefix: str, failed_log: Path, service_env: dict[str, str] | None = None):
    """Start the processes of ``up`` for ``robots``, yield them as :class:`UpProcesses`, stop them.

    A process that dies or a step that fails (``ChildDied``, a timeout, ``OSError``,
    ``BenchError``, ``ValueError``), at the start or in the body, becomes one ``BenchError``
    naming ``failed_log``, where the processes' log is kept. ``service_env`` is added to the
    service's environment.
    """
    from server.stack.commands import build_plan
    from server.stack.supervisor import ChildDied, Supervisor
    from server.wire.credentials import ensure_credentials
    from server.wire.fabric import open_session

    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        data = Path(tmp) / "data"
        creds = ensure_credentials(data)  # as `up` does at its first start
        zport, aport = free_port(), free_port()
        plan = build_plan(
            data_dir=data, api_port=aport, zenoh_port=zport, robots=list(robots), meshcat=False, meshcat_port=7000
        )
        for spec in plan:
            if spec.name.split()[0] == "service":
                spec.env.update(service_env or {})
        log_path = Path(tmp) / "stack.log"
        with open(log_path, "w") as log:
            sup = Supervisor(out=log)
            zsession = None
            try:
                for spec in plan:
                    sup.start(spec)
                observer = creds.of("observer")
                zsession = open_session(f"tcp/{HOST}:{zport}", user=observer.user, password=observer.password)
                up = UpProcesses(aport, {spec.name: proc.pid for spec, proc in sup.children}, zsession, sup)
                yield up
            except (ChildDied, TimeoutError, asyncio.TimeoutError, OSError, BenchError, ValueError) as exc:
                log.flush()
                shutil.copy(log_path, failed_log)
                raise BenchError(f"{type(exc).__name__}: {exc} (the processes' log: {failed_log})") from None
            finally:
                if zsession is not None:
                    zsession.close()
                sup.stop_all()
        up.log_text = log_path.read_text(errors="replace")


def machine_figures(loadavg_start: tuple[float, ...]) -> dict:
    """The machine's CPUs and its load average at the start (given) and now."""
    return {
        "cpus": os.cpu_count(),
        "loadavg_start": [round(v, 2) for v in loadavg_start],
        "loadavg_end": [round(v, 2) for v in os.getloadavg()],
    }


class Http:
    """A minimal HTTP/1.1 keep-alive client (one connection, one request at a time)."""

    def __init__(self, port: int, headers: dict[str, str] | None = None):
        self.port = port
        self.extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())

    async def __aenter__(self):
        self.reader, self.writer = await asyncio.open_connection(HOST, self.port)
        return self

    async def __aexit__(self, *exc):
        self.writer.close()

    async def request(self, method: str, path: str, body=None) -> tuple[int, bytes]:
        data = b"" if body is None else json.dumps(body).encode()
        head = (
            f"{method} {path} HTTP/1.1\r\nHost: {HOST}:{self.port}\r\n{self.extra}"
            f"Content-Type: application/json\r\nContent-Length: {len(data)}\r\n\r\n"
        )
        self.writer.write(head.encode() + data)
        line = await self.reader.readline()
        if not line:
            raise ConnectionResetError(f"{method} {path}: the API closed the connection")
        status = int(line.split()[1])
        length = None
        while True:
            line = await self.reader.readline()
            if line in (b"\r\n", b""):
                break
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        if length is None:
            raise BenchError(f"{method} {path}: answer without Content-Length")
        return status, await self.reader.readexactly(length)


async def api_call(port: int, method: str, path: str, body=None, token: str | None = None):
    """One request on a connection of its own: the answer's JSON (``BenchError`` unless 2xx)."""
    async with Http(port, {"Authorization": f"Bearer {token}"} if token else None) as http:
        status, data = await http.request(method, path, body)
    if status >= 300:
        raise BenchError(f"{method} {path}: {status} {data[:200].decode(errors='replace')}")
    return json.loads(data)


async def poll_until(predicate, timeout: float, what: str, period: float = 0.2):
    """The first true value of ``predicate()`` (or of the coroutine it returns), polled every
    ``period`` s; ``BenchError`` after ``timeout`` s."""
    end = time.monotonic() + timeout
    while True:
        value = predicate()
        if asyncio.iscoroutine(value):
            value = await value
        if value:
            return value
        if time.monotonic() > end:
            raise BenchError(f"timed out after {timeout:g} s waiting for {what}")
        await asyncio.sleep(period)
