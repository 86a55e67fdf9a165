"""Start the dmp-coach processes for a test, on free loopback ports, and tear them down.

Every part runs as a SEPARATE subprocess (``.venv/bin/dmp-coach <command> ...``) with an
explicit zenoh endpoint (multicast scouting is off in every process); logs go to files in
``log_dir`` (``Stack.logs()`` returns their tails for failure messages).

Typical use::

    from tests.support.stack import Stack

    with Stack(tmp_path) as stack:               # router + service + API
        stack.start_sim("planar3", "r1")          # waits until the robot is live
        r = httpx.post(f"{stack.api_url}/api/sessions", json={"robot_id": "r1"})
        ...
        stack.kill_service()                      # SIGKILL
        stack.start_service()                     # same data dir
        stack.kill_sim("r1")

API
---
``Stack(base_dir, *, api=True, service=True, meshcat=False, service_id="main", env=None, secure=True)``
    ``base_dir`` holds ``data/`` (the service's SQLite and the stack's zenoh credentials) and
    ``logs/``. As ``dmp-coach up`` does, the credentials are created in ``data/`` and the
    router runs with them and the access control list; each process takes its identity from
    there. ``secure=False`` runs an open router (``router --open``) and no credentials;
    ``router=False`` starts no router (the test runs one on ``zenoh_endpoint``), ``users``
    (identity -> ``Credential``) are the credentials to use instead of new ones.
``.zenoh_endpoint``  ``"tcp/127.0.0.1:<port>"`` of the router
``.api_url``         ``"http://127.0.0.1:<port>"`` (None without the API)
``.data_dir``, ``.log_dir``, ``.service_id``
``start_router()``, ``start_service()``, ``start_api()``, ``start_sim(robot, rid)``
``kill_service(sig=SIGKILL)``, ``kill_sim(rid, sig=SIGKILL)``, ``kill_api(sig)``, ``stop(name)``
``zenoh()``          a client zenoh session of the test (opened once, closed with the stack),
                     with the ``service`` identity's rights (everything under ``coach/**``)
``open_zenoh(identity)``  a new session as ``identity`` (``"robot"``, ``"observer"``, ...; None:
                     no credentials), closed with the stack
``credentials``      the stack's ``Credentials`` (None when not ``secure``)
``rpc(op, args=None, token=None, timeout=10)`` -> reply dict (the service's RPC, directly)
``wait_until(predicate, timeout, interval, message)``
    polls ``predicate``; other exceptions are retried, ``ChildExited`` (a process of the
    stack died, raised by the readiness checks) is re-raised at once
``free_port()``      module function: a free TCP port on 127.0.0.1
``get_json(url, timeout=5)``  the decoded JSON body of a GET (raises on HTTP errors)

Every process is started with ``PR_SET_PDEATHSIG`` (Linux): if the test process is killed,
the kernel sends its children SIGTERM, so nothing is left behind holding ports.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Callable

from server.stack.supervisor import die_with_parent, port_open

ROOT = Path(__file__).resolve().parents[2]
DMP_COACH = str(Path(sys.executable).with_name("dmp-coach"))
if not Path(DMP_COACH).exists():  # pragma: no cover - fall back to the project venv
    DMP_COACH = str(ROOT / ".venv" / "bin" / "dmp-coach")
#: the dashboard the stack's API serves: the test build, with the test hook (window.dmpCoach;
#: ``npm run build:test``, rebuilt by tests/browser/conftest.py)
TEST_DASHBOARD = ROOT / "client_web" / "dist-test"

# How long a process may take to start (it is waited for, not slept on): a loaded 2-core machine
# compiling the service's numba kernels beside other stacks has taken over 60 s.
START_TIMEOUT_S = 180.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ChildExited(RuntimeError):
    """A process of the stack has exited while it was waited for (not worth polling on)."""


def get_json(url: str, timeout: float = 5.0):
    """The decoded JSON body of ``GET url`` (``urllib.error.HTTPError`` on a non-2xx answer)."""
    with urllib.request.urlopen(url, timeout=timeout) as resp:
        return json.loads(resp.read())


def in_own_thread(fn: Callable, *args, **kwargs):
    """``fn(*args, **kwargs)`` in a new thread: its result, or its exception raised here.

    For code that calls ``asyncio.run``: Playwright's sync API (the browser tests, which can run
    before in the same process in any order) keeps an event loop running in the main thread,
    where ``asyncio.run`` refuses to start another."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=1) as pool:
        return pool.submit(fn, *args, **kwargs).result()


def wait_until(
    predicate: Callable[[], object], timeout: float = 30.0, interval: float = 0.05, message: str = "condition"
) -> object:
    """Call ``predicate`` until it returns a truthy value (returned) or ``timeout`` passes.

    Exceptions from ``predicate`` are retried (the last one is named on timeout), except
    ``ChildExited``, which is re-raised at once.
    """
    end = time.monotonic() + timeout
    last_exc = None
    while True:
        try:
            value = predicate()
            if value:
                return value
        except ChildExited:
            raise
        except Exception as exc:  # keep polling; report the last error on timeout
            last_exc = exc
        if time.monotonic() > end:
            extra = f" (last error: {last_exc!r})" if last_exc else ""
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {message}{extra}")
        time.sleep(interval)


class Proc:
    """One child process and its log file."""

    def __init__(self, name: str, args: list[str], log_path: Path, env: dict):
        self.name = name
        self.args = args
        self.log_path = log_path
        self._log = open(log_path, "ab")
        self._log.write(f"\n=== {' '.join(args)}\n".encode())
        self._log.flush()
        try:
            self.popen = subprocess.Popen(
                args,
                stdout=self._log,
                stderr=subprocess.STDOUT,
                env=env,
                cwd=str(ROOT),
                start_new_session=True,
                preexec_fn=die_with_parent(),
            )
        except BaseException:
            self._log.close()
            raise

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def send_signal(self, sig: int) -> None:
        if self.alive():
            try:
                os.kill(self.popen.pid, sig)
            except ProcessLookupError:
                pass

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int | None:
        """Send ``sig``, wait, SIGKILL if it does not exit; returns the exit code.

        Also for a process that has already exited: its log file is closed either way.
        """
        try:
            self.send_signal(sig)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.send_signal(signal.SIGKILL)
                self.popen.wait(timeout=10)
        finally:
            self._log.close()
        return self.popen.returncode

    def tail(self, n: int = 40) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(lines[-n:])


class Stack:
    """Router, service, API and sims as separate processes (see the module docstring)."""

    def __init__(
        self,
        base_dir,
        *,
        api: bool = True,
        service: bool = True,
        meshcat: bool = False,
        service_id: str = "main",
        env: dict | None = None,
        secure: bool = True,
        router: bool = True,
        users: dict | None = None,
    ):
        self.base_dir = Path(base_dir)
        self.data_dir = self.base_dir / "data"
        self.log_dir = self.base_dir / "logs"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.service_id = service_id
        self.meshcat = meshcat
        self._want_api = api
        self._want_service = service
        self.zenoh_port = free_port()
        self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        self.api_port: int | None = None
        self.api_url: str | None = None
        self.procs: dict[str, Proc] = {}
        self._zenoh = None
        self._sessions: list = []
        self.secure = secure
        self._want_router = router
        if users is not None:  # given credentials (e.g. the docker compose ones)
            from server.wire.credentials import write_credentials

            self.credentials = write_credentials(self.data_dir, users)
        elif secure:
            from server.wire.credentials import ensure_credentials

            self.credentials = ensure_credentials(self.data_dir)
        else:
            self.credentials = None
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        # Settings come from flags; keep the environment from pointing anywhere else.
        for k in list(self.env):
            if k.startswith("DMP_COACH_"):
                del self.env[k]
        self.env["DMP_COACH_DATA_DIR"] = str(self.data_dir)
        self.env["DMP_COACH_DASHBOARD_DIR"] = str(TEST_DASHBOARD)
        self.env["DMP_COACH_ZENOH_CONNECT"] = self.zenoh_endpoint

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> "Stack":
        try:
            if self._want_router:
                self.start_router()
            if self._want_service:
                self.start_service()
            if self._want_api:
                self.start_api()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for z in self._sessions:
            try:
                z.close()
            except Exception:
                pass
        self._sessions.clear()
        self._zenoh = None
        # stop clients first, the router last
        for name in sorted(self.procs, key=lambda n: (n == "router", n)):
            # A dead process is only reaped and its log closed.
            self.procs[name].stop(signal.SIGTERM, timeout=10)
        self.procs.clear()

    # ------------------------------------------------------------------ processes
    def _spawn(self, name: str, args: list[str], env: dict | None = None) -> Proc:
        old = self.procs.get(name)
        if old is not None:
            if old.alive():
                raise RuntimeError(f"{name} is already running")
            old.stop()  # reaps it and closes its log
        proc = Proc(name, [DMP_COACH, *args], self.log_dir / f"{name}.log", {**self.env, **(env or {})})
        self.procs[name] = proc
        return proc

    def _check_alive(self, proc: Proc) -> bool:
        if not proc.alive():
            raise ChildExited(f"{proc.name} exited with {proc.popen.returncode}:\n{proc.tail()}")
        return True

    def start_router(self) -> Proc:
        guard = ["--data-dir", str(self.data_dir)] if self.secure else ["--open"]
        proc = self._spawn("router", ["router", "--listen", self.zenoh_endpoint, *guard])
        wait_until(
            lambda: self._check_alive(proc) and port_open("127.0.0.1", self.zenoh_port, timeout=0.2),
            START_TIMEOUT_S,
            message="the zenoh router",
        )
        return proc

    def start_service(
        self, extra_args: list[str] | None = None, *, service_id: str | None = None, name: str = "service"
    ) -> Proc:
        """The coaching service ``service_id`` (the stack's own by default) as process ``name``;
        another one (a fleet, docs/fleet.md) keeps its data in ``<base>/<name>-data``."""
        service_id = service_id or self.service_id
        data_dir = self.data_dir if name == "service" else self.base_dir / f"{name}-data"
        data_dir.mkdir(parents=True, exist_ok=True)
        args = ["service", "--connect", self.zenoh_endpoint, "--data-dir", str(data_dir), "--service-id", service_id]
        args.append("--meshcat" if self.meshcat else "--no-meshcat")
        # another data dir holds no credentials: the service identity's come in its environment
        env = self.identity_env("service") if name != "service" else None
        proc = self._spawn(name, args + list(extra_args or []), env=env)

        def ready():
            self._check_alive(proc)
            return self.rpc("health", timeout=1.0, service_id=service_id).get("ok")

        wait_until(ready, START_TIMEOUT_S, 0.2, message="the coaching service")
        return proc

    def start_api(self) -> Proc:
        if self.api_port is None:
            self.api_port = free_port()
            self.api_url = f"http://127.0.0.1:{self.api_port}"
        proc = self._spawn(
            "api",
            [
                "api",
                "--connect",
                self.zenoh_endpoint,
                "--host",
                "127.0.0.1",
                "--port",
                str(self.api_port),
                "--service-id",
                self.service_id,
                "--data-dir",
                str(self.data_dir),
            ],
        )
        import httpx

        def ready():
            self._check_alive(proc)
            return httpx.get(f"{self.api_url}/api/health", timeout=1.0).status_code == 200

        wait_until(ready, START_TIMEOUT_S, 0.2, message="the API")
        return proc

    def start_sim(self, robot: str = "planar3", rid: str = "r1", extra_args: list[str] | None = None) -> Proc:
        """Start a simulated robot and wait until the service sees it live."""
        proc = self._spawn(
            f"sim-{rid}",
            [
                "sim",
                "--robot",
                robot,
                "--id",
                rid,
                "--connect",
                self.zenoh_endpoint,
                "--data-dir",
                str(self.data_dir),
                *(extra_args or []),
            ],
        )

        def live():
            self._check_alive(proc)
            return self.robot_alive(rid)

        wait_until(live, START_TIMEOUT_S, 0.1, message=f"robot {rid} on the fabric")
        if "service" in self.procs and self.procs["service"].alive():
            wait_until(
                lambda: rid in (self.rpc("health", timeout=1.0).get("result") or {}).get("robots_alive", []),
                START_TIMEOUT_S,
                0.1,
                message=f"the service to see robot {rid}",
            )
        return proc

    def kill_sim(self, rid: str, sig: int = signal.SIGKILL) -> None:
        self.stop(f"sim-{rid}", sig)

    def kill_service(self, sig: int = signal.SIGKILL) -> None:
        self.stop("service", sig)

    def kill_api(self, sig: int = signal.SIGKILL) -> None:
        self.stop("api", sig)

    def stop(self, name: str, sig: int = signal.SIGTERM) -> int | None:
        proc = self.procs.pop(name, None)
        if proc is None:
            return None
        return proc.stop(sig)

    def logs(self, n: int = 40) -> str:
        """Tails of every process log (for assertion messages)."""
        return "\n".join(f"--- {name}\n{p.tail(n)}" for name, p in self.procs.items())

    # ------------------------------------------------------------------ fabric access
    def identity_env(self, identity: str) -> dict:
        """Environment giving a process ``identity``'s credentials (empty when not secure)."""
        if self.credentials is None:
            return {}
        c = self.credentials.of(identity)
        return {"DMP_COACH_ZENOH_USER": c.user, "DMP_COACH_ZENOH_PASSWORD": c.password}

    def open_zenoh(self, identity: str | None = "service", *, user: str | None = None, password: str | None = None):
        """A new client session as ``identity`` (None: without credentials), or as
        ``user``/``password``; closed with the stack. Raises if the router refuses it."""
        from server.wire.fabric import open_session

        if user is None and identity is not None and self.credentials is not None:
            c = self.credentials.of(identity)
            user, password = c.user, c.password
        z = open_session(self.zenoh_endpoint, user=user, password=password)
        self._sessions.append(z)
        return z

    def zenoh(self):
        """The test's own client zenoh session (multicast off, this stack's router), with the
        ``service`` identity's rights."""
        if self._zenoh is None:
            self._zenoh = self.open_zenoh("service")
        return self._zenoh

    def robot_alive(self, rid: str) -> bool:
        from server.wire import keys

        replies = self.zenoh().liveliness().get(keys.alive_robot(rid), timeout=1.0)
        return any(r.ok is not None for r in replies)

    def rpc(
        self,
        op: str,
        args: dict | None = None,
        token: str | None = None,
        timeout: float = 10.0,
        service_id: str | None = None,
    ) -> dict:
        """One RPC to the service (the stack's own, or ``service_id``); returns the reply as a
        dict ({"ok": False, "status": 503} if none)."""
        from server.wire import keys

        payload = json.dumps({"v": 1, "op": op, "token": token, "args": args or {}})
        key = keys.service_rpc(service_id or self.service_id)
        for reply in self.zenoh().get(key, payload=payload, timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        return {"ok": False, "status": 503, "error": "no reply"}


# ------------------------------------------------------------------ small REST helpers


def create_session(stack: Stack, robot_id: str, **body) -> tuple[str, str]:
    """Create a session over REST; returns (session_id, coach_token)."""
    import httpx

    r = httpx.post(f"{stack.api_url}/api/sessions", json={"robot_id": robot_id, **body}, timeout=90)
    if r.status_code != 201:
        raise AssertionError(f"session create failed: {r.status_code} {r.text}\n{stack.logs()}")
    data = r.json()
    return data["session"]["session_id"], data["coach_token"]


def commanding_session(stack: Stack, robot_id: str, **body):
    """Create a session and wait until it commands its robot; returns (session_id, coach_token,
    an httpx client on the API carrying the token)."""
    import httpx

    sid, token = create_session(stack, robot_id, **body)
    client = httpx.Client(base_url=stack.api_url, headers=auth(token), timeout=30)
    wait_until(lambda: client.get(f"/api/sessions/{sid}").json()["commanding"], 20, message="commanding")
    return sid, token, client


def auth(token: str | None) -> dict:
    """The Authorization header of a coach token."""
    return {} if token is None else {"Authorization": f"Bearer {token}"}


class StateRecorder:
    """Records a robot's published states (``(monotonic time, q, x)``) from a zenoh subscriber."""

    def __init__(self, stack: Stack, robot_id: str, key: str | None = None):
        import threading

        from server.wire import keys

        self._lock = threading.Lock()
        self.samples: list[tuple[float, list, list | None, dict]] = []
        key = key or keys.robot_state(robot_id)

        def on_sample(sample) -> None:  # zenoh thread: parse and store only
            try:
                msg = json.loads(sample.payload.to_bytes())
            except Exception:
                return
            with self._lock:
                self.samples.append((time.monotonic(), msg.get("q"), msg.get("x"), msg))

        self._sub = stack.zenoh().declare_subscriber(key, on_sample)

    def window(self, seconds: float) -> list[tuple[float, list, list | None, dict]]:
        """The samples of the last ``seconds``."""
        now = time.monotonic()
        with self._lock:
            return [s for s in self.samples if s[0] >= now - seconds]

    def since(self, t: float) -> list:
        with self._lock:
            return [s for s in self.samples if s[0] >= t]

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass
