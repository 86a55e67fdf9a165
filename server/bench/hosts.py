"""Separate hosts on one machine: Linux network namespaces (``ip netns``, as root).

``NamespaceHosts`` makes a hub namespace with a bridge and, per host, a namespace linked to
the bridge by a veth pair, with its own loopback and one address ``10.213.0.<k>/24`` (traffic
stays inside these namespaces: nothing is routed out of them). A host's processes run with
``ip netns exec``; ``kill`` ends every process of a host's namespace (the host dies), ``cut``
and ``heal`` set the hub's end of its link down and up (a partition). Everything is removed by
``close`` (also after a failure: use it as a context manager).

The root namespace (the benchmark or the test itself) reaches the hosts only through files:
each router also listens on a Unix socket in ``run_dir``, PostgreSQL has its socket there too.
Used by ``dmp-coach bench failover`` and ``tests/integration/test_fleet_hosts.py``.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from server.bench.common import BenchError

SUBNET = "10.213.0"


def namespaces_available() -> str | None:
    """None when this process can make network namespaces, else why not."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is missing"
    return None


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30, stdin=subprocess.DEVNULL)
    if check and result.returncode != 0:
        raise BenchError(f"ip {' '.join(args)} failed: {result.stderr.strip()}")
    return result


@dataclass
class Host:
    """One namespaced host: its namespace, address and the hub's end of its link."""

    name: str
    netns: str
    address: str
    hub_link: str

    def endpoint(self, port: int = 7447) -> str:
        return f"tcp/{self.address}:{port}"


class NamespaceHosts:
    """Hosts as network namespaces around one bridge (see the module docstring)."""

    def __init__(self, run_dir: str | os.PathLike):
        reason = namespaces_available()
        if reason is not None:
            raise BenchError(reason)
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.tag = secrets.token_hex(3)
        self.hub = f"dmpc-{self.tag}-hub"
        self.hosts: dict[str, Host] = {}
        self.procs: list[subprocess.Popen] = []
        _ip("netns", "add", self.hub)
        try:
            _ip("-n", self.hub, "link", "set", "lo", "up")
            _ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.hub, "link", "set", "br0", "up")
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> "NamespaceHosts":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def add(self, name: str) -> Host:
        """A new host ``name``, linked to the hub."""
        k = len(self.hosts) + 1
        netns = f"dmpc-{self.tag}-{name}"
        host = Host(name, netns, f"{SUBNET}.{k}", f"h{self.tag}{k}")  # interface names: at most 15 characters
        _ip("netns", "add", netns)
        self.hosts[name] = host
        peer = f"e{self.tag}{k}"
        _ip("link", "add", host.hub_link, "netns", self.hub, "type", "veth", "peer", "name", peer, "netns", netns)
        _ip("-n", self.hub, "link", "set", host.hub_link, "master", "br0")
        _ip("-n", self.hub, "link", "set", host.hub_link, "up")
        _ip("-n", netns, "link", "set", "lo", "up")
        _ip("-n", netns, "addr", "add", f"{host.address}/24", "dev", peer)
        _ip("-n", netns, "link", "set", peer, "up")
        return host

    def popen(self, host: Host, argv: list[str], log_path: str | os.PathLike, env: dict | None = None):
        """Run ``argv`` on ``host`` (its output to ``log_path``)."""
        log = open(log_path, "ab")
        try:
            proc = subprocess.Popen(
                ["ip", "netns", "exec", host.netns, *argv],
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
            )
        finally:
            log.close()
        self.procs.append(proc)
        return proc

    def pids(self, host: Host) -> list[int]:
        out = _ip("netns", "pids", host.netns, check=False).stdout
        return [int(p) for p in out.split()]

    def kill(self, host: Host) -> int:
        """SIGKILL every process of ``host`` (the host dies); how many there were."""
        pids = self.pids(host)
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for proc in self.procs:
            if proc.pid in pids:
                proc.wait(timeout=30)
        end = time.monotonic() + 30
        while self.pids(host) and time.monotonic() < end:  # reaped by their parents
            time.sleep(0.05)
        return len(pids)

    def cut(self, host: Host) -> None:
        """Take ``host``'s link down at the hub: it reaches no other host, nor they it."""
        _ip("-n", self.hub, "link", "set", host.hub_link, "down")

    def heal(self, host: Host) -> None:
        _ip("-n", self.hub, "link", "set", host.hub_link, "up")

    def close(self) -> None:
        """End every process of every host and remove the namespaces."""
        for host in self.hosts.values():
            try:
                self.kill(host)
            except Exception:
                pass
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    proc.kill()
                    proc.wait(timeout=10)
                except Exception:
                    pass
        for netns in [h.netns for h in self.hosts.values()] + [self.hub]:
            _ip("netns", "del", netns, check=False)
        self.hosts.clear()
