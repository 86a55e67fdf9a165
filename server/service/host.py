"""The sessions host: the coaching service's link to the Zenoh fabric.

``SessionsHost`` owns one zenoh session, the store, and the :class:`~server.service.scheduler.
Scheduler` that steps every session in one thread. It keeps the sessions (one per robot),
builds them from the store at start, and serves

- the RPC queryable ``coach/service/<sid>/rpc`` (operations: :mod:`server.service.rpc`, the
  table :mod:`server.wire.operations`), the same RPC on ``coach/session/<id>/rpc`` for each
  session it owns, and the session-state queryable;
- its membership of a fleet (:class:`~server.service.fleet.FleetMember`, docs/fleet.md): the
  other services' tokens, and the check that gives up the sessions another service claimed
  and takes over the orphans (``take``, ``give_up``);
- the gesture subscriber (every robot's gesture key: validated, queued in its session);
- the robots' liveliness tokens (a robot's session stops commanding while it is gone).

Per session it declares the command and telemetry publishers and a subscriber on the robot's
state key with a ``RingChannel``: states wait in zenoh until the scheduler takes them at its
next tick, so no Python callback runs per state sample.

Threads and the zenoh API: zenoh callbacks never call the zenoh API (the gesture callback
queues, the liveliness callback hands an event to the events thread); queries arrive through
FIFO channels and are answered by a pool of worker threads.
"""

from __future__ import annotations

import logging
import queue
import secrets
import sys
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from server.models.robots import RobotError, load_robot
from server.coaching.batch import compile_batch_kernels
from server.coaching.limiter import compile_kernels as compile_limiter_kernels
from server.coaching.parameters import paper_coupling
from server.coaching.session import compile_kernels
from server.realtime.collector import GcPauses, freeze_start_up
from server.service import demonstrations, rpc
from server.service.rpc import RpcError
from server.service.behaviours import Behaviours, new_id
from server.service.fleet import FleetMember
from server.service.ownership import review
from server.service.runtime import STATE_RING
from server.service.scheduler import Scheduler
from server.service.session import Session, engine_parameters, hash_token
from server.store import SessionRow, StaleOwner
from server.store.location import is_unreachable, open_store, parse as parse_store
from server.wire import keys
from server.wire.fabric import payload_bytes, replier_zid, source_info_of
from server.wire.protocol import ProtocolError, RobotInfo, RpcReply, RpcRequest, SessionCreate, decode, encode

log = logging.getLogger(__name__)

#: Meshcat ports per service: session viewers get ``meshcat_port + i``, i < MESHCAT_PORTS.
MESHCAT_PORTS = 10
#: Recorded events after which the weights in force differ (their configuration is recorded too).
WEIGHT_CHANGES = frozenset({"coaching_stop", "undo", "redo", "load"})
#: Worker threads answering queries (RPC and session state).
QUERY_WORKERS = 8


class SessionsHost:
    """All sessions of one service on one zenoh session.

    Parameters
    ----------
    connect : endpoints of the fabric (the router)
    data_dir : where the SQLite database (and the session recordings) live
    store : the store (``--store``): None / ``sqlite`` the SQLite file in ``data_dir``, or a
        ``postgresql://`` URL (docs/store.md)
    service_id : id on the fabric (``coach/service/<sid>/rpc``)
    meshcat : start a Meshcat viewer per session (never fatal if it fails)
    record : record every session to MCAP in ``data_dir/recordings``
    realtime_priority : SCHED_FIFO priority of the scheduler thread when allowed (0: never)
    """

    def __init__(
        self,
        connect,
        data_dir,
        *,
        service_id: str = "main",
        meshcat: bool = False,
        meshcat_host: str = "127.0.0.1",
        meshcat_port: int | None = None,
        user: str | None = None,
        password: str | None = None,
        control_period: float = 0.002,
        gesture_timeout: float = 0.2,
        mode: str = "client",
        zsession=None,
        record: bool = True,
        realtime_priority: int = 0,
        clock=time.monotonic,
        store: str | None = None,
    ):
        from server.wire.fabric import open_session

        self.service_id = keys.check_id(service_id)
        self.connect = connect
        self.data_dir = Path(data_dir)
        self.meshcat = bool(meshcat)
        self.meshcat_host = meshcat_host
        self.meshcat_port = meshcat_port
        self._meshcat_ports_claimed: set[int] = set()
        self.control_period = float(control_period)
        self.gesture_timeout = float(gesture_timeout)
        self.record = bool(record)
        from server.recording.kept import KeptRecordings

        #: the recordings sessions left when they ended (``kept_recording.*`` RPCs)
        self.kept = KeptRecordings(self.data_dir / "recordings")
        self.store = open_store(parse_store(store, self.data_dir))
        self.behaviours = Behaviours(self.store, self.service_id)
        self.scheduler = Scheduler(self.control_period, clock=clock, realtime_priority=realtime_priority)
        self.gc_pauses = GcPauses()
        self._own_zsession = zsession is None
        self.zsession = (
            zsession if zsession is not None else open_session(connect, mode=mode, user=user, password=password)
        )
        self.sessions: dict[str, Session] = {}  # by session id
        self.by_robot: dict[str, Session] = {}
        #: stored sessions that could not be restored, by id (health, API; their robot stays theirs)
        self.unrestored: dict[str, dict] = {}
        self.alive: set[str] = set()
        self.infos: dict[str, RobotInfo] = {}
        #: robot id -> zenoh id of the session that answered its info query (its states' source)
        self.robot_zids: dict[str, str] = {}
        self.drops: Counter = Counter()
        self.clock = clock
        self._lock = threading.RLock()
        self._create_lock = threading.Lock()
        self._events: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._drop_log_at = 0.0
        self._drop_log_suppressed = 0
        self._pool = ThreadPoolExecutor(max_workers=QUERY_WORKERS, thread_name_prefix="rpc")
        # robot info queries (a hung robot can take seconds): never on the events or RPC threads
        self._info_pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="info")
        self._info_pending: set[str] = set()
        self._threads: list[threading.Thread] = []
        self._entities: list = []
        self._session_entities: dict[str, list] = {}
        self.started_at = time.time()
        #: the other services of the fleet and this one's ownership of its sessions (docs/fleet.md)
        self.fleet = FleetMember(self)

    # ------------------------------------------------------------------ helpers
    def log_drop(self, message: str) -> None:
        now = time.monotonic()
        if now - self._drop_log_at >= 2.0:
            extra = f" (+{self._drop_log_suppressed} more dropped since)" if self._drop_log_suppressed else ""
            log.warning("%s%s", message[:300], extra)
            self._drop_log_at = now
            self._drop_log_suppressed = 0
        else:
            self._drop_log_suppressed += 1

    def count_drop(self, reason: str) -> None:
        """Count a service-wide dropped input (any thread)."""
        with self._lock:
            self.drops[reason] += 1

    def claim_meshcat_port(self) -> int | None:
        """The lowest free port of ``meshcat_port + i`` (i < MESHCAT_PORTS), None when there is
        no base port or all are taken (Meshcat then searches a free one itself)."""
        if not self.meshcat_port:
            return None
        with self._lock:
            for i in range(MESHCAT_PORTS):
                port = int(self.meshcat_port) + i
                if port not in self._meshcat_ports_claimed:
                    self._meshcat_ports_claimed.add(port)
                    return port
        log.warning(
            "all %d meshcat ports from %s are taken: the viewer picks a free port", MESHCAT_PORTS, self.meshcat_port
        )
        return None

    def release_meshcat_port(self, port: int | None) -> None:
        if port is not None:
            with self._lock:
                self._meshcat_ports_claimed.discard(port)

    def record_event(self, s: Session, kind: str, detail: dict) -> None:
        recorder = s.runtime.recorder
        if recorder is not None:
            now = time.time()
            recorder.event(now, kind, detail)
            if kind in WEIGHT_CHANGES:  # the weights in force changed: the recording keeps them
                recorder.configuration(now, s.recording_configuration(kind, detail.get("step")))

    # ------------------------------------------------------------------ start / stop
    def start(self) -> None:
        # a finer GIL switch interval keeps the scheduler on time while another thread computes
        sys.setswitchinterval(0.0005)
        compile_kernels()  # before anything is announced: the first session must not wait for numba
        compile_batch_kernels()
        compile_limiter_kernels()
        z = self.zsession
        import zenoh

        self.fleet.look_up_peers()  # before any session is claimed: a live peer's sessions stay its own
        self._session_rpcs: queue.Queue = queue.Queue()
        self._restore()

        def on_gesture(sample) -> None:
            rid = keys.robot_id_of(str(sample.key_expr))
            s = self.by_robot.get(rid) if rid else None
            if s is None:
                self.count_drop("gesture_no_session")
                self.log_drop(f"dropped a gesture on {sample.key_expr}: no session for this robot")
                return
            try:
                s.runtime.on_zenoh_gesture(payload_bytes(sample))
            except ProtocolError as exc:
                self.log_drop(str(exc))
            except Exception as exc:  # never let a hostile payload escape into zenoh
                s.runtime.drops["zenoh_gesture_error"] += 1
                self.log_drop(f"session {s.id}: dropped a zenoh gesture ({type(exc).__name__}): {exc}")

        def on_alive(sample) -> None:
            self._events.put(("robot", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        def on_service(sample) -> None:
            self._events.put(("service", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        self._entities.append(z.declare_subscriber(keys.ALL_GESTURES, on_gesture))
        # robots take commands and the API RPC answers only from the zenoh id named here: declared
        # before the first answer can leave (else the API drops it as "not a running instance")
        self._instance_token = z.liveliness().declare_token(keys.alive_service_instance(self.service_id, str(z.zid())))
        self._rpc_q = z.declare_queryable(keys.service_rpc(self.service_id), zenoh.handlers.FifoChannel(256))
        self._session_q = z.declare_queryable(keys.ALL_SESSIONS, zenoh.handlers.FifoChannel(256))
        self._entities += [self._rpc_q, self._session_q]
        self._entities.append(z.liveliness().declare_subscriber(keys.ALIVE_ROBOTS, on_alive, history=True))
        self._entities.append(z.liveliness().declare_subscriber(keys.ALIVE_SERVICES, on_service, history=True))
        for name, target in (
            ("rpc", lambda: self._serve(self._rpc_q, self._handle_rpc)),
            ("session-rpc", lambda: self._serve(self._session_rpcs, self._handle_rpc)),
            ("session-q", lambda: self._serve(self._session_q, self._handle_session_query)),
            ("events", self._events_run),
            ("ownership", lambda: self.fleet.run(self._stop)),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        # start-up objects out of every later collection (a full one paused a tick for 60-100 ms)
        log.info("%d start-up objects frozen out of the garbage collector", freeze_start_up())
        self.gc_pauses.install()  # the collections of the running service, not of its start-up
        self.scheduler.start()
        self._token = z.liveliness().declare_token(keys.alive_service(self.service_id))
        log.info(
            "service %s up: %d session(s) restored, data in %s", self.service_id, len(self.sessions), self.data_dir
        )

    def close(self) -> None:
        self._stop.set()
        for token in (getattr(self, "_instance_token", None), getattr(self, "_token", None)):
            try:
                token.undeclare()
            except Exception:
                pass
        self.scheduler.close()
        for s in list(self.sessions.values()):
            self._detach(s)
        for e in self._entities:
            try:
                e.undeclare()
            except Exception:
                pass
        self._events.put(None)
        self.fleet.wake()
        if hasattr(self, "_session_rpcs"):
            self._session_rpcs.put(None)
        for t in self._threads:
            t.join(timeout=2.0)
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._info_pool.shutdown(wait=False, cancel_futures=True)
        if self._own_zsession:
            try:
                self.zsession.close()
            except Exception:
                pass
        self.store.close()
        self.gc_pauses.uninstall()

    # ------------------------------------------------------------------ sessions on the fabric
    def _build(self, row: SessionRow, steps: list, undone: list = (), robot=None) -> Session:
        return Session(
            row,
            steps,
            self.store,
            self.scheduler.lock,
            control_period=self.control_period,
            gesture_timeout=self.gesture_timeout,
            undone=undone,
            robot=robot,
        )

    def _attach(self, s: Session) -> None:
        """Declare the session's publishers and state subscriber, start recording and its viewer,
        and hand it to the scheduler."""
        import zenoh

        z, rt = self.zsession, s.runtime
        # not express: an express put is a synchronous send (about 25 us of the scheduler thread
        # per command, measured); zenoh's transmit task sends queued commands as fast (docs/architecture.md)
        rt.cmd_pub = z.declare_publisher(keys.robot_command(s.robot_id), express=False)
        rt.tel_pub = z.declare_publisher(keys.robot_telemetry(s.robot_id))
        rt.state_sub = z.declare_subscriber(keys.robot_state(s.robot_id), zenoh.handlers.RingChannel(STATE_RING))
        rt.cmd_source = source_info_of(rt.cmd_pub)
        rt.robot_zid = self.robot_zids.get(s.robot_id)
        self._session_entities[s.id] = [rt.cmd_pub, rt.tel_pub, rt.state_sub, self._declare_session_rpc(s.id)]
        if self.record:
            try:
                from server.recording.recorder import SessionRecorder

                rt.recorder = SessionRecorder(
                    self.data_dir / "recordings",
                    s.id,
                    robot={
                        "robot_id": s.robot_id,
                        "model": s.model,
                        "n_joints": len(s.joint_names),
                        "joint_names": list(s.joint_names),
                        "active_joints": s.active_joints,
                        "task_dim": s.task_dim,
                    },
                    encode_in_writer=False,  # the scheduler encodes in its slack (scheduler.py)
                    configuration=s.recording_configuration("start"),
                )
            except Exception as exc:
                log.warning("session %s: recording unavailable, going on without it: %s", s.id, exc)
        if self.meshcat:
            # before the session is stepped: loading meshes holds the GIL
            s.open_viewer(self.meshcat_host, self.claim_meshcat_port())
        self.scheduler.add(rt)

    def _declare_session_rpc(self, session_id: str):
        """``coach/session/<id>/rpc``, answered like the service's own RPC key: the API reaches
        the session there wherever it lives (docs/fleet.md). Its queries join the service's
        worker pool through one queue (the callback only queues: it never calls zenoh)."""
        return self.zsession.declare_queryable(keys.session_rpc(session_id), self._session_rpcs.put)

    def _detach(self, s: Session) -> None:
        self.scheduler.remove(s.runtime)
        s.close()
        self.release_meshcat_port(s.meshcat_port)
        for e in self._session_entities.pop(s.id, []):
            try:
                e.undeclare()
            except Exception:
                pass
        if s.runtime.recorder is not None:
            kept = s.runtime.recorder.close()
            if kept is not None:  # deleting the kept recording needs the session's coach token
                from server.recording.kept import write_owner

                write_owner(kept.parent, s.id, s.token_hash)

    def _restore(self) -> None:
        """At start, the sessions this service takes (``ownership.review``: its own, those of
        no owner, and orphans the rendezvous rule gives it), each claimed in the store."""
        rows, unreadable = self.store.readable_sessions()
        ownerships = {r.id: (r.owner, r.fence) for r in rows}
        for entry in unreadable:  # kept by the service that would hold it
            owner = self.store.ownership(entry["session_id"])
            if owner is None or owner[0] in (None, self.service_id) or owner[0] not in self.fleet.services_alive:
                self._not_restored(entry)
        now = self.clock()
        taken = review(self.service_id, {}, ownerships, self.fleet.services_alive, {}, now)
        by_id = {r.id: r for r in rows}
        for sid, fence in taken.claim:
            self.take(by_id[sid], fence, robot_alive=False)  # gone until its token is seen
        for sid in self.unrestored:
            self._session_entities[sid] = [self._declare_session_rpc(sid)]

    def held_fences(self) -> dict[str, int]:
        """The sessions this service runs, each with its fence (``FleetMember``)."""
        with self._lock:
            return {sid: s.runtime.fence for sid, s in self.sessions.items()}

    def take(self, row: SessionRow, fence: int, *, robot_alive: bool) -> Session | None:
        """Claim ``row`` in the store (it holds ``fence`` there now) and run it; None when
        another service claimed it first. A session that cannot be built is kept as unrestored."""
        new_fence = self.store.claim_session(row.id, self.service_id, fence)
        if new_fence is None:
            return None
        try:
            s = self._build(row, self.store.steps(row.id), self.store.redo_stack(row.id))
        except Exception as exc:
            self._not_restored(
                {
                    "session_id": row.id,
                    "robot_id": row.robot_id,
                    "model": row.model,
                    "token_hash": row.token_hash,
                    "error": f"{type(exc).__name__}: {exc}",
                }
            )
            self._session_entities[row.id] = [self._declare_session_rpc(row.id)]
            return None
        s.own(new_fence)
        s.runtime.robot_alive_at_start(robot_alive)
        with self._lock:
            self.sessions[s.id] = s
            self.by_robot[s.robot_id] = s
        self._attach(s)
        return s

    def give_up(self, sid: str, stored) -> None:
        """Stop running a session another service holds now (nothing of it is deleted)."""
        with self._lock:
            s = self.sessions.pop(sid, None)
            if s is not None and self.by_robot.get(s.robot_id) is s:
                self.by_robot.pop(s.robot_id, None)
        if s is None:
            return
        self._detach(s)
        owner, fence = stored if stored is not None else (None, None)
        log.warning(
            "session %s given up: %s",
            sid,
            "it was deleted" if stored is None else f"service {owner} holds it now (fence {fence})",
        )

    def _not_restored(self, entry: dict) -> None:
        """Keep a stored session that cannot run: shown in health and by the API, and its robot
        refused to new sessions until it is deleted (docs/store.md)."""
        entry["error"] = str(entry["error"])[:300]
        log.error(
            "session %s (robot %s) could not be restored: %s", entry["session_id"], entry["robot_id"], entry["error"]
        )
        self.unrestored[entry["session_id"]] = entry

    def unrestored_public(self) -> list[dict]:
        return [{k: v for k, v in e.items() if k != "token_hash"} for e in self.unrestored.values()]

    def delete_unrestored(self, sid: str) -> None:
        self.store.delete_session(sid)
        self.unrestored.pop(sid, None)
        for e in self._session_entities.pop(sid, []):
            try:
                e.undeclare()
            except Exception:
                pass
        log.info("unrestorable session %s deleted", sid)

    def create_session(self, req: SessionCreate) -> dict:
        rid = req.robot_id
        with self._create_lock:
            if rid in self.by_robot:
                raise RpcError(409, f"robot {rid} already has a session ({self.by_robot[rid].id})")
            for e in list(self.unrestored.values()):
                if e["robot_id"] == rid:
                    raise RpcError(
                        409,
                        f"robot {rid} has a stored session ({e['session_id']}) that could not be "
                        f"restored ({e['error']}); delete it with its coach token, or restore the "
                        f"database (docs/store.md)",
                    )
            if rid not in self.alive:
                raise RpcError(404, f"robot {rid} is not on the fabric (no liveliness token)")
            other = self.store.session_of_robot(rid)
            if other is not None:  # of another service of the fleet (docs/fleet.md)
                raise RpcError(409, f"robot {rid} already has a session ({other}) on another service")
            info = self.robot_info(rid)
            try:
                robot = load_robot(info.model)
            except RobotError as exc:
                raise RpcError(422, f"robot model {info.model!r} cannot be loaded here: {exc}") from None
            if robot.n_joints != info.n_joints:
                raise RpcError(
                    409, f"robot {rid} reports {info.n_joints} joints, model {info.model} has {robot.n_joints}"
                )
            params = {
                "learner": req.learner,
                "coupling": req.coupling.model_dump(exclude_none=True) if req.coupling else {},
                "gesture": req.gesture.model_dump(exclude_none=True) if req.gesture else {},
                # the joints that take part, where the others are held, what it learns from
                **demonstrations.session_plan(self, rid, info, robot, req),
            }
            coached, behaviour_id = [], None
            if req.behaviour_id is not None:
                b = self.behaviours.get(req.behaviour_id)
                n_kernels = engine_parameters(info.model, params, self.control_period).dmp.n_kernels
                n_active = len(params["joints"]) if params.get("joints") else robot.n_joints
                coached = self.behaviours.weights_for(b, info.model, (n_active, n_kernels)).tolist()
                behaviour_id = b.id
            token = secrets.token_urlsafe(24)
            now = time.time()
            row = SessionRow(
                id=new_id("s"),
                robot_id=rid,
                model=info.model,
                params=params,
                token_hash=hash_token(token),
                created_at=now,
                updated_at=now,
                coached_weights=coached,
                pattern="coached",
                behaviour_id=behaviour_id,
                calibration=None,
                owner=self.service_id,
                fence=1,
            )
            try:
                s = self._build(row, [], robot=robot)
            except ValueError as exc:  # e.g. a model whose limits the limiter cannot work with
                raise RpcError(422, f"robot {rid} ({info.model}) cannot be coached: {exc}") from None
            except RpcError:
                raise
            except Exception as exc:  # e.g. Pinocchio refusing a narrowed model: never a 500
                raise RpcError(
                    422, f"robot {rid} ({info.model}) cannot be coached: {type(exc).__name__}: {exc}"
                ) from None
            row.coached_weights = s.steps.coached_weights.tolist()
            self.store.save_session(row)
            s.own(row.fence)
            s.runtime.robot_alive_at_start(rid in self.alive)
            with self._lock:
                self.sessions[s.id] = s
                self.by_robot[rid] = s
            self._attach(s)
        log.info("session %s created for robot %s (%s)", s.id, rid, info.model)
        return {"session": s.state(self.scheduler.stats()), "coach_token": token}

    def delete_session(self, s: Session) -> None:
        with self._lock:
            self.sessions.pop(s.id, None)
            if self.by_robot.get(s.robot_id) is s:
                self.by_robot.pop(s.robot_id, None)
        self._detach(s)
        self.store.delete_session(s.id)
        log.info("session %s deleted", s.id)

    # ------------------------------------------------------------------ robots
    def _events_run(self) -> None:
        while not self._stop.is_set():
            ev = self._events.get()
            if ev is None:
                return
            kind, key, alive = ev
            if kind == "service":
                self.fleet.service_seen(keys.service_id_of(key), alive)
                continue
            rid = keys.robot_id_of(key)
            if rid is None:
                continue
            with self._lock:
                if alive:
                    self.alive.add(rid)
                else:
                    self.alive.discard(rid)
                    self.infos.pop(rid, None)
                    self.robot_zids.pop(rid, None)
                s = self.by_robot.get(rid)
            if s is not None and not alive:
                s.runtime.robot_zid = None
            if s is not None:
                s.runtime.robot_alive(alive)
            if alive:
                self._refresh_info(rid)

    def _refresh_info(self, rid: str) -> None:
        """Query a robot's info on the info pool (one query per robot at a time)."""
        with self._lock:
            if rid in self._info_pending or self._stop.is_set():
                return
            self._info_pending.add(rid)

        def run() -> None:
            try:
                self.robot_info(rid, refresh=True)
            except RpcError as exc:
                log.debug("%s", exc)
            finally:
                with self._lock:
                    self._info_pending.discard(rid)

        try:
            self._info_pool.submit(run)
        except RuntimeError:  # shut down
            with self._lock:
                self._info_pending.discard(rid)

    def robot_info(self, rid: str, *, refresh: bool = False, timeout: float = 2.0) -> RobotInfo:
        if not refresh and rid in self.infos:
            return self.infos[rid]
        info = zid = None
        for _ in range(3):
            try:
                for reply in self.zsession.get(keys.robot_info(rid), timeout=timeout):
                    if reply.ok is None:
                        continue
                    try:
                        info = decode(RobotInfo, payload_bytes(reply.ok))
                    except ProtocolError as exc:
                        self.count_drop("info_invalid")
                        self.log_drop(f"robot {rid}: invalid info: {exc}")
                        continue
                    if info.robot_id != rid:
                        self.count_drop("info_invalid")
                        self.log_drop(f"robot {rid}: its info names robot {info.robot_id}")
                        info = None
                        continue
                    zid = replier_zid(reply)
                    break
            except Exception as exc:
                log.debug("info query for %s failed: %s", rid, exc)
            if info is not None:
                break
            time.sleep(0.1)
        if info is None:
            raise RpcError(503, f"robot {rid} does not answer its info query")
        with self._lock:
            if rid in self.alive:  # not gone meanwhile
                self.infos[rid] = info
                if zid is not None:
                    self.robot_zids[rid] = zid
                    s = self.by_robot.get(rid)
                    if s is not None:
                        s.runtime.robot_zid = zid
        return info

    def robots_list(self) -> list[dict]:
        """The live robots with their cached info (never waits for a robot: a robot whose info
        is not known yet is listed with what its session knows, and its info is asked for)."""
        with self._lock:
            alive = sorted(self.alive)
            infos = {rid: self.infos.get(rid) for rid in alive}
        out = []
        for rid in alive:
            info, s = infos[rid], self.by_robot.get(rid)
            entry = {"robot_id": rid, "alive": True, "session_id": s.id if s is not None else None}
            if info is None:
                self._refresh_info(rid)
                if s is not None:
                    entry.update(
                        model=s.model,
                        n_joints=s.n_joints,
                        joint_names=list(s.robot.joint_names),
                        paper_coupling=asdict(paper_coupling(s.model)),
                    )
                out.append(entry)
                continue
            entry.update(
                model=info.model,
                n_joints=info.n_joints,
                joint_names=info.joint_names,
                lower=info.lower,
                upper=info.upper,
                velocity_limit=info.velocity_limit,
                active_joints=info.active_joints,
                **demonstrations.robot_entry(info.model),
            )
            if info.link is not None:  # a driven (ROS 2) robot: its link as of the last info query
                entry["link"] = info.link.model_dump()
                self._refresh_info(rid)  # in the background: fresh figures for the next listing
            out.append(entry)
        return out

    def health(self) -> dict:
        return {
            "status": "degraded" if self.unrestored else "ok",  # a stored session does not run
            "service_id": self.service_id,
            "sessions": len(self.sessions),
            "fleet": self.fleet.health(),
            "unrestored_sessions": self.unrestored_public(),
            "robots_alive": sorted(self.alive),
            "demonstration_recordings": demonstrations.recording_now(),
            "meshcat": {"enabled": self.meshcat, "host": self.meshcat_host, "port": self.meshcat_port},
            "control_period": self.control_period,
            "gesture_timeout": self.gesture_timeout,
            "drops": dict(self.drops),
            "uptime_s": time.time() - self.started_at,
            "scheduler": self.scheduler.stats(),
            "gc": self.gc_pauses.stats(),
        }

    # ------------------------------------------------------------------ queries
    def _serve(self, queries, handler: Callable) -> None:
        """Hand each query of ``queries`` (a zenoh FIFO channel, or the queue of the session
        RPC keys) to the worker pool, until it closes."""
        receive = queries.get if isinstance(queries, queue.Queue) else queries.recv
        while not self._stop.is_set():
            try:
                query = receive()
            except Exception:
                return  # channel closed
            if query is None:
                return
            self._pool.submit(self._answer, query, handler)

    def _answer(self, query, handler: Callable) -> None:
        try:
            with query:
                try:
                    payload = handler(query)
                except Exception as exc:  # handler bug: still answer
                    log.exception("query handler failed")
                    payload = encode(RpcReply(ok=False, status=500, error=f"internal error: {type(exc).__name__}"))
                query.reply(query.key_expr, payload)
        except Exception as exc:
            log.debug("reply failed: %s", exc)

    def _handle_session_query(self, query) -> bytes:
        rid = keys.robot_id_of(str(query.key_expr))
        s = self.by_robot.get(rid) if rid else None
        if s is None:
            return encode(RpcReply(ok=False, status=404, error=f"no session for robot {rid}"))
        return encode(RpcReply(ok=True, status=200, result=s.state(self.scheduler.stats())))

    def _handle_rpc(self, query) -> bytes:
        try:
            data = payload_bytes(query)
            if data is None:
                raise ProtocolError("empty RPC request")
            req = decode(RpcRequest, data)
        except ProtocolError as exc:
            self.count_drop("rpc_invalid")
            self.log_drop(f"dropped an RPC request: {exc}")
            return encode(RpcReply(ok=False, status=400, error=str(exc)))
        return self.call(req.op, req.args, req.token)

    def call(self, op: str, args: dict, token: str | None = None) -> bytes:
        """Carry out one RPC; returns the encoded ``RpcReply``."""
        try:
            status, result = rpc.dispatch(self, op, args or {}, token)
            reply = RpcReply(ok=True, status=status, result=result)
        except RpcError as exc:
            reply = RpcReply(ok=False, status=exc.status, error=exc.message)
        except StaleOwner as exc:  # another service holds the session now: this one gives it up
            self.fleet.wake()
            reply = RpcReply(ok=False, status=409, error=f"{exc}; nothing was changed, ask again")
        except ProtocolError as exc:
            reply = RpcReply(ok=False, status=exc.status, error=str(exc))
        except Exception as exc:
            if is_unreachable(exc):  # nothing of it was stored; running sessions go on
                log.error("rpc %s: the store %s cannot be used: %s", op, self.store.where, exc)
                reply = RpcReply(
                    ok=False,
                    status=503,
                    error=f"the store cannot be used now ({str(exc).splitlines()[0][:200]}): {op} was not stored; "
                    "coaching goes on with the last behaviour, try again when the store is back",
                )
            else:
                log.exception("rpc %s failed", op)
                reply = RpcReply(ok=False, status=500, error=f"internal error in {op}: {type(exc).__name__}: {exc}")
        try:
            return encode(reply)
        except Exception as exc:  # e.g. a NaN in a result: never expected
            log.exception("rpc %s: reply not encodable", op)
            return encode(RpcReply(ok=False, status=500, error=f"reply of {op} not encodable: {exc}"))
