"""``dmp-coach bench failover``: a fleet on three namespaced hosts, its services killed and cut off.

Three hosts (``server.bench.hosts``, network namespaces: needs root): ``h1`` and ``h2`` each run
a router and a coaching service (``a``, ``b``); ``h3`` runs a router, PostgreSQL (the fleet's
store) and the simulated robot. The routers are linked router to router over the hosts'
addresses and announce a 1 s lease (``router --lease-ms``). This process reaches the fabric
through h3's router's Unix socket: it creates the session, coaches, and watches the robot's
commands and states.

Each round coaches one step (acknowledged: ``coaching.stop`` answered), then ends the service
that holds the session: a *kill* (every process of its host, SIGKILL) or a *cut* (its link down
at the hub: its router, its service and its way to the store all cut off). Measured: the time
from then to the first command of the surviving service (a higher fence), how far that command
is from the robot's states around it (0: one of them, no jump), the acknowledged steps still there, and the commands of
the old owner on the robot's key after the new owner's first (two owners; the robot drops them:
their fence is older). Then the host is started again (or its link healed), and the next round
ends the other service.

``dmp-coach bench fleet-load`` (``fleet_load_benchmark``) runs the same hosts with many robots:
N sessions on service ``a`` alone, then N more on ``b``, each service's late-tick share.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from server.bench.common import BenchError, percentiles
from server.bench.hosts import Host, NamespaceHosts
from server.bench.postgres import PostgresServer, binaries
from server.rmw_zenoh.node import undeclare
from server.stack.commands import dmp_coach_argv
from server.wire import keys

ROBOT, ROBOT_ID = "planar3", "r1"
LEASE_MS = 1000
START_TIMEOUT_S = 180.0
FAILOVER_TIMEOUT_S = 60.0
POINT = {"kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0]}


def _wait(condition, timeout_s: float, what: str, poll_s: float = 0.05):
    end = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > end:
            raise BenchError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)  # polling the fabric for an event, not a wait for a result


class Watch:
    """The robot's commands ``(monotonic time, fence, q)`` and states ``(monotonic time, q)`` as
    this process receives them.

    Each key has a zenoh FIFO channel, filled on zenoh's side without Python, and a thread that
    takes its samples and stamps them: a starved interpreter delays the stamps a little but
    loses no sample (a Python callback would hold zenoh's reader, and the router then drops
    samples for this congested subscriber)."""

    #: states kept (a minute at 500 Hz; the benchmark looks back a second)
    STATES_KEPT = 30_000
    #: samples a channel holds before zenoh waits for its reader (minutes of 500 Hz samples)
    CHANNEL = 1 << 20

    def __init__(self, zsession, robot_id: str):
        import zenoh

        self._lock = threading.Lock()
        self.commands: list[tuple[float, int, list]] = []
        self.states: list[tuple[float, list]] = []
        self._subs, self._threads = [], []
        for key, keep in ((keys.robot_command(robot_id), self._command), (keys.robot_state(robot_id), self._state)):
            sub = zsession.declare_subscriber(key, zenoh.handlers.FifoChannel(self.CHANNEL))
            thread = threading.Thread(target=self._take, args=(sub, keep), daemon=True, name=f"watch {key}")
            thread.start()
            self._subs.append(sub)
            self._threads.append(thread)

    def _take(self, sub, keep) -> None:
        while True:
            try:
                sample = sub.recv()
            except Exception:  # undeclared: the channel is closed
                return
            try:
                keep(time.monotonic(), json.loads(sample.payload.to_bytes()))
            except Exception:  # not a payload of ours: not kept
                continue

    def _command(self, t: float, c: dict) -> None:
        with self._lock:
            self.commands.append((t, int(c.get("fence", 0)), c["q"]))

    def _state(self, t: float, state: dict) -> None:
        with self._lock:
            self.states.append((t, state["q"]))
            del self.states[: -self.STATES_KEPT]

    def highest_fence(self) -> int:
        with self._lock:
            return max((c[1] for c in self.commands), default=0)

    def first_above(self, fence: int, since: float):
        with self._lock:
            return next((c for c in self.commands if c[0] >= since and c[1] > fence), None)

    def stale_after(self, fence: int, t: float) -> int:
        """Commands of a fence at most ``fence`` received after ``t``."""
        with self._lock:
            return sum(1 for c in self.commands if c[0] > t and c[1] <= fence)

    def jump(self, q, since: float, until: float) -> float | None:
        """How far (rad, the largest joint) ``q`` is from the nearest state received between
        ``since`` and ``until``: 0 when it is one of them."""
        with self._lock:
            near = [s[1] for s in self.states if since <= s[0] <= until]
        if not near:
            return None
        return float(min(np.max(np.abs(np.asarray(q) - np.asarray(x))) for x in near))

    def close(self) -> None:
        undeclare(*self._subs)
        for thread in self._threads:
            thread.join(timeout=5)


class FleetOnHosts:
    """Routers, two services, PostgreSQL and the robot on three namespaced hosts."""

    def __init__(self, run_dir: Path, robots: int = 1):
        self.run_dir = Path(run_dir)
        #: the simulated robots on h3 (one process): ``r1``, or ``r-1 ... r-<robots>``
        self.robot_ids = [ROBOT_ID] if robots == 1 else keys.robot_ids("r", robots)
        self.hosts = NamespaceHosts(self.run_dir)
        self.h1, self.h2, self.h3 = (self.hosts.add(n) for n in ("h1", "h2", "h3"))
        self.service_host = {"a": self.h1, "b": self.h2}
        self.pg: PostgresServer | None = None
        self.services: dict = {}  # service id -> its process
        self.zsession = None

    def socket(self, host: Host) -> Path:
        return self.run_dir / f"{host.name}-router.sock"

    def _log(self, name: str) -> Path:
        return self.run_dir / f"{name}.log"

    def start(self) -> None:
        bin_dir = binaries()
        if bin_dir is None:
            raise BenchError(
                "no PostgreSQL server binaries (/usr/lib/postgresql/*/bin/initdb): apt-get install postgresql"
            )
        self.pg = PostgresServer(bin_dir, netns=self.h3.netns, listen=self.h3.address).start()
        self.store_url = self.pg.url(self.pg.database())
        self.start_router(self.h3)
        for sid in ("a", "b"):
            self.start_host(sid)
        base, count = (ROBOT_ID, 1) if self.robot_ids == [ROBOT_ID] else ("r", len(self.robot_ids))
        self.hosts.popen(
            self.h3,
            [
                *dmp_coach_argv(),
                "sim",
                "--robot",
                ROBOT,
                "--id",
                base,
                "--count",
                str(count),
                "--connect",
                self.h3.endpoint(),
                # its own data dir, as the services have: without one it would log in with the
                # credentials of the user's default data dir, which the open routers refuse
                "--data-dir",
                str(self.run_dir / "data-sim"),
            ],
            self._log("sim"),
        )
        from server.wire.fabric import open_session

        self.zsession = open_session(f"unixsock-stream/{self.socket(self.h3)}")
        for sid in ("a", "b"):
            self.wait_service(sid)

    def start_router(self, host: Host) -> None:
        sock = self.socket(host)
        sock.unlink(missing_ok=True)
        argv = [*dmp_coach_argv(), "router", "--open", "--lease-ms", str(LEASE_MS)]
        argv += ["--listen", f"{host.endpoint()},unixsock-stream/{sock}"]
        if host is not self.h3:  # a star around the robots' host: h1 and h2 reach each other through it
            argv += ["--connect", self.h3.endpoint()]
        self.hosts.popen(host, argv, self._log(f"router-{host.name}"))
        _wait(sock.exists, START_TIMEOUT_S, f"the router of {host.name}")

    def start_host(self, sid: str) -> None:
        """The router and service ``sid`` of its host, waited for until the service answers."""
        host = self.service_host[sid]
        self.start_router(host)
        data_dir = self.run_dir / f"data-{sid}"
        self.services[sid] = self.hosts.popen(
            host,
            [
                *dmp_coach_argv(),
                "service",
                "--service-id",
                sid,
                "--connect",
                host.endpoint(),
                "--data-dir",
                str(data_dir),
                "--store",
                self.store_url,
                "--no-meshcat",
                "--no-record",
            ],
            self._log(f"service-{sid}"),
        )
        if self.zsession is not None:
            self.wait_service(sid)

    def wait_robots_seen(self) -> None:
        """Until both services see every robot."""
        _wait(
            lambda: all(
                set(self.robot_ids)
                <= set((self.rpc(s, "health", timeout=1.0).get("result") or {}).get("robots_alive", []))
                for s in ("a", "b")
            ),
            START_TIMEOUT_S,
            "both services to see the robots",
        )

    def wait_service(self, sid: str) -> None:
        """Until service ``sid`` answers its RPC key; a BenchError with its log if it exited."""

        def up():
            proc = self.services[sid]
            if proc.poll() is not None:
                tail = self._log(f"service-{sid}").read_text(errors="replace")[-2000:]
                raise BenchError(f"service {sid} exited with {proc.returncode}:\n{tail}")
            return self.rpc(sid, "health", timeout=1.0).get("ok")

        _wait(up, START_TIMEOUT_S, f"service {sid}")

    def rpc(self, sid: str | None, op: str, args: dict | None = None, token: str | None = None, timeout=10.0) -> dict:
        """One RPC to service ``sid``, or (``sid`` None) to the owner of ``args.session_id``."""
        key = keys.service_rpc(sid) if sid is not None else keys.session_rpc(args["session_id"])
        payload = json.dumps({"v": 1, "op": op, "token": token, "args": args or {}})
        try:
            for reply in self.zsession.get(key, payload=payload, timeout=timeout):
                if reply.ok is not None:
                    return json.loads(reply.ok.payload.to_bytes())
        except Exception as exc:
            return {"ok": False, "status": 503, "error": str(exc)}
        return {"ok": False, "status": 503, "error": "no reply"}

    def holder(self, session_id: str) -> str | None:
        for sid in ("a", "b"):
            reply = self.rpc(sid, "session.list", timeout=2.0)
            if reply.get("ok") and any(s["session_id"] == session_id for s in reply["result"]):
                return sid
        return None

    def close(self) -> None:
        if self.zsession is not None:
            try:
                self.zsession.close()
            except Exception:
                pass
        try:
            if self.pg is not None:
                self.pg.stop()  # in its host's namespace: before the namespaces go
        finally:
            self.hosts.close()


def _coach_step(fleet: FleetOnHosts, session_id: str, token: str) -> None:
    args = {"session_id": session_id}
    for op, extra in (("coaching.start", {}), ("gestures", {"body": {"gestures": [POINT]}}), ("coaching.stop", {})):
        reply = _wait(
            lambda: (r := fleet.rpc(None, op, {**args, **extra}, token)).get("status") != 503 and r,
            FAILOVER_TIMEOUT_S,
            f"{op} on the session's owner",
        )
        if not reply.get("ok"):
            raise BenchError(f"{op} refused: {reply}")


def _end_owner(fleet: FleetOnHosts, watch: Watch, session_id: str, owner: str, kind: str, acknowledged: int) -> dict:
    """One round after its step: ``owner`` killed or cut off, the survivor's first command and
    the session's steps on it, then ``owner`` back (holding nothing); the round's figures."""
    fence = watch.highest_fence()
    host = fleet.service_host[owner]
    t0 = time.monotonic()
    if kind == "kill":
        fleet.hosts.kill(host)
    else:
        fleet.hosts.cut(host)
    first = _wait(lambda: watch.first_above(fence, t0), FAILOVER_TIMEOUT_S, "the survivor's first command")
    steps = _wait(
        lambda: (
            (r := fleet.rpc(None, "session.get", {"session_id": session_id}, timeout=2.0)).get("ok")
            and r["result"]["steps"]
        ),
        FAILOVER_TIMEOUT_S,
        "the session on its new owner",
    )
    # the state the survivor started from came between a second before the end and
    # its first command (20 ms more for the two paths; not longer: the robot moves
    # toward a command that jumped, and later states would hide the jump). Measured
    # now, before the states of that span are let go.
    jump = watch.jump(first[2], t0 - 1.0, first[0] + 0.02)
    if kind == "kill":
        fleet.start_host(owner)
    else:
        fleet.hosts.heal(host)
        fleet.wait_service(owner)
    # the old owner, back, holds nothing: it has given the session up (or never had it)
    _wait(lambda: fleet.holder(session_id) not in (None, owner), FAILOVER_TIMEOUT_S, "one owner again")
    return {
        "kind": kind,
        "from": owner,
        "failover_s": first[0] - t0,
        "fence": first[1],
        "first_command_jump_rad": jump,
        "steps_lost": acknowledged - int(steps),
        "old_owner_commands_after": watch.stale_after(fence, first[0]),
    }


def _rounds(fleet: FleetOnHosts, kills: int, cuts: int) -> list[dict]:
    """A session on the fleet, then ``kills`` rounds of kills and ``cuts`` of cuts of its owner."""
    created = fleet.rpc("a", "session.create", {"body": {"robot_id": ROBOT_ID}}, timeout=60.0)
    if not created.get("ok"):
        raise BenchError(f"session.create refused: {created}")
    session_id, token = created["result"]["session"]["session_id"], created["result"]["coach_token"]
    watch = Watch(fleet.zsession, ROBOT_ID)
    rounds: list[dict] = []
    try:
        _wait(lambda: watch.highest_fence() >= 1, START_TIMEOUT_S, "the first commands")
        for i in range(kills + cuts):
            kind = "kill" if i < kills else "cut"
            owner = _wait(lambda: fleet.holder(session_id), FAILOVER_TIMEOUT_S, "the session's owner")
            _coach_step(fleet, session_id, token)
            rounds.append(_end_owner(fleet, watch, session_id, owner, kind, acknowledged=i + 1))
    finally:
        watch.close()
    return rounds


def failover_benchmark(kills: int = 20, cuts: int = 5, run_dir: str | None = None) -> dict:
    """Rounds of kills, then cuts, of the session's owner; figures (see the module docstring)."""
    own_dir = run_dir is None
    run = Path(run_dir or tempfile.mkdtemp(prefix="dmp-coach-failover-"))
    fleet = FleetOnHosts(run)
    try:
        fleet.start()
        fleet.wait_robots_seen()
        rounds = _rounds(fleet, kills, cuts)
    finally:
        fleet.close()
        if own_dir:
            shutil.rmtree(run, ignore_errors=True)
    out = {"benchmark": "failover", "kills": kills, "cuts": cuts, "lease_ms": LEASE_MS, "rounds": rounds}
    for kind in ("kill", "cut"):
        rs = [r for r in rounds if r["kind"] == kind]
        out[kind] = {
            "failover": percentiles([r["failover_s"] for r in rs]),
            "steps_lost": sum(r["steps_lost"] for r in rs),
            "old_owner_commands_after": sum(r["old_owner_commands_after"] for r in rs),
            "first_command_jump_rad_max": max((r["first_command_jump_rad"] or 0.0 for r in rs), default=None),
        }
    out["steps_acknowledged"] = len(rounds)
    return out


def fleet_load_benchmark(per_service: int = 10, duration_s: float = 20.0, run_dir: str | None = None) -> dict:
    """``per_service`` planar3 robots at 500 Hz on service ``a`` alone, then as many more on
    ``b`` (two namespaced hosts): each service's late-tick share over ``duration_s``, alone and
    side by side. On one machine the "hosts" share its cores, so side by side is an upper bound
    of what two real hosts would show."""
    own_dir = run_dir is None
    run = Path(run_dir or tempfile.mkdtemp(prefix="dmp-coach-fleet-load-"))
    fleet = FleetOnHosts(run, robots=2 * per_service)
    try:
        fleet.start()
        fleet.wait_robots_seen()

        def place(sid: str, robot_ids: list[str]) -> None:
            for rid in robot_ids:
                created = fleet.rpc(sid, "session.create", {"body": {"robot_id": rid}}, timeout=60.0)
                if not created.get("ok"):
                    raise BenchError(f"session.create for {rid} on {sid} refused: {created}")
            _wait(
                lambda: (
                    sum(s["commanding"] for s in fleet.rpc(sid, "session.list", timeout=5.0).get("result") or [])
                    == len(robot_ids)
                ),
                START_TIMEOUT_S,
                f"the sessions of {sid} to command",
            )

        def late_shares(sids: list[str]) -> dict:
            def counters(sid):
                scheduler = fleet.rpc(sid, "health", timeout=5.0)["result"]["scheduler"]
                return scheduler["ticks"], scheduler["late"]

            before = {sid: counters(sid) for sid in sids}
            time.sleep(duration_s)  # the measured window
            out = {}
            for sid in sids:
                (t0, l0), (t1, l1) = before[sid], counters(sid)
                out[sid] = {"ticks": t1 - t0, "late": l1 - l0, "late_share": (l1 - l0) / max(t1 - t0, 1)}
            return out

        half = len(fleet.robot_ids) // 2
        place("a", fleet.robot_ids[:half])
        alone = late_shares(["a"])
        place("b", fleet.robot_ids[half:])
        side_by_side = late_shares(["a", "b"])
    finally:
        fleet.close()
        if own_dir:
            shutil.rmtree(run, ignore_errors=True)
    return {
        "benchmark": "fleet-load",
        "robots_per_service": per_service,
        "duration_s": duration_s,
        "alone": alone,
        "side_by_side": side_by_side,
    }
