"""Start, watch and stop a set of child processes (the embedded default, ``dmp-coach up``).

Children run in their own session (process group), so a Ctrl-C in the terminal reaches only
the supervisor, which then stops them in reverse start order: SIGINT, wait, SIGTERM, wait,
SIGKILL. Their output is copied line by line to the supervisor's stderr with a
``[name]`` prefix. A child that dies once the stack is up is restarted with a backoff (the
others go on); one that keeps failing at start stops the stack (``Supervisor``, docs/architecture.md).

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
    #: Called repeatedly after the first start until it returns True (or ``ready_timeout``).
    ready: Callable[[], bool] | None = None
    ready_timeout: float = 60.0
    #: A line of the child's output containing this means it has started (its restarts are
    #: judged by it; without it, by ``Supervisor.min_uptime``).
    ready_line: str | None = None


class ChildDied(RuntimeError):
    def __init__(self, name: str, code: int | None, why: str = ""):
        self.name = name
        self.code = code
        super().__init__(why or f"{name} exited with code {code}")


@dataclass
class Child:
    """One supervised child: its spec, its current process and its history."""

    spec: ChildSpec
    proc: subprocess.Popen
    started_at: float  # monotonic
    ready: threading.Event = field(default_factory=threading.Event)
    restarts: int = 0
    crashes_in_a_row: int = 0
    start_failures: int = 0
    last_exit: dict | None = None
    restart_at: float | None = None  # monotonic time of the pending restart
    pump: threading.Thread | None = None  # copies the current process's output


def exit_description(code: int | None) -> str:
    """``code 1`` or ``signal SIGKILL`` (Popen's negative return codes)."""
    if code is not None and code < 0:
        try:
            return f"signal {signal.Signals(-code).name}"
        except ValueError:
            return f"signal {-code}"
    return f"code {code}"


class Supervisor:
    """Start children, restart the ones that crash, stop them all on request.

    A child that exits after the stack is up is restarted after a backoff (``backoff_s``,
    doubled per crash in a row up to ``max_backoff_s``; the count resets once it ran
    ``stable_s``). One that exits before it has started (its ``ready_line`` not printed yet,
    or within ``min_uptime`` without one) ``max_start_failures`` times in a row stops the
    stack (``ChildDied``): it would only fail again. Restarts and last exits go to the log and,
    as JSON, to ``status_file`` (``/api/health`` shows it).
    """

    def __init__(
        self,
        *,
        out: TextIO | None = None,
        stop_timeout: float = 10.0,
        name_width: int = 7,
        status_file: str | os.PathLike | None = None,
        backoff_s: float = 0.5,
        max_backoff_s: float = 10.0,
        stable_s: float = 30.0,
        min_uptime: float = 10.0,
        max_start_failures: int = 3,
    ):
        self.out = out or sys.stderr
        self.name_width = name_width
        self.stop_timeout = stop_timeout
        self.status_file = None if status_file is None else os.fspath(status_file)
        self.backoff_s, self.max_backoff_s, self.stable_s = backoff_s, max_backoff_s, stable_s
        self.min_uptime, self.max_start_failures = min_uptime, max_start_failures
        self.members: list[Child] = []
        self._stopping = threading.Event()
        self._pumps: list[threading.Thread] = []
        self._out_lock = threading.Lock()
        self._status_lock = threading.Lock()  # the main thread and the pumps write the status
        self.started_at = time.time()

    @property
    def children(self) -> list[tuple[ChildSpec, subprocess.Popen]]:
        return [(c.spec, c.proc) for c in self.members]

    # -- output ------------------------------------------------------------------------------
    def say(self, text: str) -> None:
        with self._out_lock:
            try:
                self.out.write(text + "\n")
                self.out.flush()
            except Exception:
                pass

    def _pump(self, child: Child, proc: subprocess.Popen) -> None:
        name, stream = child.spec.name, proc.stdout
        width = max(self.name_width, len(name))
        marker = child.spec.ready_line
        try:
            for line in iter(stream.readline, ""):
                if marker is not None and marker in line and child.proc is proc and not child.ready.is_set():
                    child.ready.set()
                    self.write_status()  # "starting" -> "running"
                self.say(f"[{name:<{width}}] {line.rstrip()}")
        except Exception:
            pass
        finally:
            try:
                stream.close()
            except Exception:
                pass

    def write_status(self) -> None:
        """The children's state as JSON in ``status_file`` (replaced atomically; never raises)."""
        if self.status_file is None:
            return
        with self._status_lock:
            self._write_status()

    def _write_status(self) -> None:
        now = time.monotonic()
        children = {}
        for c in self.members:
            running = c.proc.poll() is None
            children[c.spec.name] = {
                "pid": c.proc.pid if running else None,
                "state": ("running" if c.ready.is_set() or now - c.started_at >= self.min_uptime else "starting")
                if running
                else ("restarting" if c.restart_at is not None else "stopped"),
                "restarts": c.restarts,
                "uptime_s": round(now - c.started_at, 3) if running else None,
                "last_exit": c.last_exit,
            }
        body = {
            "pid": os.getpid(),
            "started_at": self.started_at,
            "updated_at": time.time(),
            "stopping": self.stopping,
            "children": children,
        }
        tmp = f"{self.status_file}.{os.getpid()}.tmp"
        try:
            with open(tmp, "w") as f:
                json.dump(body, f)
            os.replace(tmp, self.status_file)
        except OSError:
            pass

    # -- lifecycle ---------------------------------------------------------------------------
    def _spawn(self, spec: ChildSpec) -> subprocess.Popen:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **spec.env}
        return subprocess.Popen(
            spec.argv,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            errors="replace",
            start_new_session=True,
            preexec_fn=die_with_parent(),
        )

    def _pump_thread(self, child: Child) -> None:
        t = threading.Thread(target=self._pump, args=(child, child.proc), daemon=True, name=f"pump-{child.spec.name}")
        child.pump = t
        t.start()
        self._pumps = [p for p in self._pumps if p.is_alive()] + [t]

    def start(self, spec: ChildSpec) -> subprocess.Popen:
        child = Child(spec, self._spawn(spec), time.monotonic())
        self.members.append(child)
        self._pump_thread(child)
        if spec.ready is not None:
            self.wait_ready(spec, child.proc)
        self.write_status()
        return child.proc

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
        """Raise ``ChildDied`` if a child has exited (while not stopping): the first start."""
        if self._stopping.is_set():
            return
        for c in self.members:
            code = c.proc.poll()
            if code is not None:
                raise ChildDied(c.spec.name, code)

    def heal(self) -> None:
        """Restart the children that exited (after their backoff); ``ChildDied`` for one that
        keeps failing at start."""
        if self._stopping.is_set():
            return
        now, changed = time.monotonic(), False
        for c in self.members:
            if c.restart_at is None:
                code = c.proc.poll()
                if code is not None:
                    self._exited(c, code, now)
                    changed = True
            if c.restart_at is not None and now >= c.restart_at and not self._stopping.is_set():
                c.proc, c.started_at, c.restart_at = self._spawn(c.spec), time.monotonic(), None
                c.ready = threading.Event()
                c.restarts += 1
                self._pump_thread(c)
                self.say(f"{c.spec.name} restarted (pid {c.proc.pid}, restart {c.restarts})")
                changed = True
        if changed:
            self.write_status()

    def _exited(self, c: Child, code: int, now: float) -> None:
        uptime = now - c.started_at
        if c.pump is not None:  # its last lines (a ready line among them) are read first
            c.pump.join(timeout=1.0)
        started = c.ready.is_set() if c.spec.ready_line is not None else uptime >= self.min_uptime
        c.last_exit = {
            "code": code,
            "what": exit_description(code),
            "at": time.time(),
            "uptime_s": round(uptime, 3),
            "started": started,
        }
        c.start_failures = 0 if started else c.start_failures + 1
        c.crashes_in_a_row = 1 if uptime >= self.stable_s else c.crashes_in_a_row + 1
        if c.start_failures >= self.max_start_failures:
            self.write_status()
            raise ChildDied(
                c.spec.name,
                code,
                f"{c.spec.name} keeps failing at start ({c.start_failures} times in a "
                f"row, last {exit_description(code)})",
            )
        delay = min(self.max_backoff_s, self.backoff_s * 2 ** (c.crashes_in_a_row - 1))
        c.restart_at = now + delay
        self.say(f"{c.spec.name} exited ({exit_description(code)}) after {uptime:.1f} s; restarting in {delay:g} s")

    def request_stop(self) -> None:
        """Make ``watch`` return (signal-safe)."""
        self._stopping.set()

    @property
    def stopping(self) -> bool:
        return self._stopping.is_set()

    def watch(self, period: float = 0.2, status_every: float = 5.0) -> None:
        """Block until ``request_stop``, restarting children that exit (``heal``); ``ChildDied``
        when one keeps failing at start."""
        last = time.monotonic()
        while not self._stopping.wait(period):
            self.heal()
            if time.monotonic() - last >= status_every:  # uptimes and states move on
                self.write_status()
                last = time.monotonic()

    def stop_all(self) -> dict[str, int | None]:
        """Stop every child, the last started first; returns their exit codes."""
        self._stopping.set()
        codes: dict[str, int | None] = {}
        for c in reversed(self.members):
            c.restart_at = None
            codes[c.spec.name] = self._stop_one(c.spec, c.proc)
        for t in self._pumps:
            t.join(timeout=1.0)
        self.write_status()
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
        self.say(f"{spec.name} did not stop on SIGINT and SIGTERM within {self.stop_timeout:g} s, killing it")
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
