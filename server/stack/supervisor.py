"""Start, watch and stop a set of child processes (the embedded default, ``dmp-coach up``).

Children run in their own session (process group), so a Ctrl-C in the terminal reaches only
the supervisor, which then stops them in reverse start order: SIGINT, wait, SIGTERM, wait,
SIGKILL. Their output is copied line by line to the supervisor's stderr with a
``[name]`` prefix. If a child dies on its own, the supervisor reports which one and stops the
others.

If the supervisor itself dies without stopping them (SIGKILL, a crash), the children get
SIGTERM from the kernel (Linux ``PR_SET_PDEATHSIG``, see ``die_with_parent``), so nothing
keeps running and holding the ports. Elsewhere that guarantee is silently absent.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from typing import Callable, TextIO


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _find_prctl():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        prctl = libc.prctl
    except (OSError, AttributeError):
        return None
    prctl.restype = ctypes.c_int
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    return prctl


# Resolved once, in the parent: the forked child must only call it (no dlopen after fork).
_PRCTL = _find_prctl()


def die_with_parent(sig: int = signal.SIGTERM) -> Callable[[], None] | None:
    """A ``preexec_fn`` making the child receive ``sig`` when its parent dies (Linux), else None.

    The kernel sends it when the *thread* that started the child exits, so start children
    from a long-lived thread (the main thread). If the parent is already gone when the child
    runs it (a race with a SIGKILL), the child sends ``sig`` to itself. Failures are silent:
    the child then simply does not get the guarantee.
    """
    prctl = _PRCTL
    if prctl is None:
        return None
    parent = os.getpid()

    def preexec() -> None:  # runs in the forked child before exec: keep it minimal
        try:
            prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
            if os.getppid() != parent:
                os.kill(os.getpid(), sig)
        except Exception:
            pass

    return preexec


@dataclass
class ChildSpec:
    name: str
    argv: list[str]
    env: dict[str, str] = field(default_factory=dict)
    #: Called repeatedly after the start until it returns True (or ``ready_timeout``).
    ready: Callable[[], bool] | None = None
    ready_timeout: float = 60.0


class ChildDied(RuntimeError):
    def __init__(self, name: str, code: int | None):
        self.name = name
        self.code = code
        super().__init__(f"{name} exited with code {code}")


class Supervisor:
    def __init__(self, *, out: TextIO | None = None, stop_timeout: float = 10.0, name_width: int = 7):
        self.out = out or sys.stderr
        self.name_width = name_width
        self.stop_timeout = stop_timeout
        self.children: list[tuple[ChildSpec, subprocess.Popen]] = []
        self._stopping = threading.Event()
        self._pumps: list[threading.Thread] = []
        self._out_lock = threading.Lock()

    # -- output ------------------------------------------------------------------------------
    def say(self, text: str) -> None:
        with self._out_lock:
            try:
                self.out.write(text + "\n")
                self.out.flush()
            except Exception:
                pass

    def _pump(self, name: str, stream) -> None:
        width = max(self.name_width, len(name))
        try:
            for line in iter(stream.readline, ""):
                self.say(f"[{name:<{width}}] {line.rstrip()}")
        except Exception:
            pass
        finally:
            try:
                stream.close()
            except Exception:
                pass

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self, spec: ChildSpec) -> subprocess.Popen:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **spec.env}
        proc = subprocess.Popen(
            spec.argv, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, bufsize=1, errors="replace",
            start_new_session=True, preexec_fn=die_with_parent(),
        )
        self.children.append((spec, proc))
        t = threading.Thread(target=self._pump, args=(spec.name, proc.stdout), daemon=True,
                             name=f"pump-{spec.name}")
        t.start()
        self._pumps.append(t)
        if spec.ready is not None:
            self.wait_ready(spec, proc)
        return proc

    def wait_ready(self, spec: ChildSpec, proc: subprocess.Popen) -> None:
        deadline = time.monotonic() + spec.ready_timeout
        while True:
            self.check()
            if self._stopping.is_set():
                return
            try:
                if spec.ready():
                    return
            except Exception:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"{spec.name} did not become ready within {spec.ready_timeout:g} s")
            time.sleep(0.1)

    def check(self) -> None:
        """Raise ``ChildDied`` if a child has exited (while not stopping)."""
        if self._stopping.is_set():
            return
        for spec, proc in self.children:
            code = proc.poll()
            if code is not None:
                raise ChildDied(spec.name, code)

    def request_stop(self) -> None:
        """Make ``watch`` return (signal-safe)."""
        self._stopping.set()

    @property
    def stopping(self) -> bool:
        return self._stopping.is_set()

    def watch(self, period: float = 0.2) -> None:
        """Block until ``request_stop`` or until a child dies (``ChildDied``)."""
        while not self._stopping.wait(period):
            self.check()

    def stop_all(self) -> dict[str, int | None]:
        """Stop every child, the last started first; returns their exit codes."""
        self._stopping.set()
        codes: dict[str, int | None] = {}
        for spec, proc in reversed(self.children):
            codes[spec.name] = self._stop_one(spec, proc)
        for t in self._pumps:
            t.join(timeout=1.0)
        return codes

    def _stop_one(self, spec: ChildSpec, proc: subprocess.Popen) -> int | None:
        if proc.poll() is not None:
            return proc.returncode
        share = max(self.stop_timeout / 2, 0.5)
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                proc.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                return proc.wait(timeout=share)
            except subprocess.TimeoutExpired:
                continue
        self.say(f"{spec.name} did not stop, killing it")
        try:
            # Its own process group: helpers started in that group die too. Meshcat servers
            # are not among them (each runs in a session of its own); they stop by themselves
            # once their parent, the service, is gone.
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            proc.kill()
        try:
            return proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            return None


# -- readiness probes ----------------------------------------------------------------------------

def port_open(host: str, port: int, timeout: float = 0.5) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def port_free(host: str, port: int) -> bool:
    """True when a server could listen on ``host:port`` now.

    ``SO_REUSEADDR`` as the servers themselves set it: connections of a process stopped a
    moment ago that linger in TIME_WAIT do not count, a socket listening there does.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
            return True
        except OSError:
            return False


def http_json(url: str, timeout: float = 1.0):
    """The JSON body of a 2xx answer from ``url``, or None (not up, not 2xx, not JSON)."""
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            return json.loads(resp.read()) if 200 <= resp.status < 300 else None
    except (urllib.error.URLError, OSError, ValueError):
        return None

