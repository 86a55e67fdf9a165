"""The sessions host: the coaching service's link to the Zenoh fabric, and its sessions' lifecycle.

``SessionsHost`` owns one zenoh session, the store, and the :class:`~server.service.scheduler.
Scheduler` that steps every session in one thread. It keeps the sessions (one per robot, in a
:class:`~server.service.registry.SessionRegistry`): builds them from the store at start,
creates, deletes, takes and gives them up. It declares the gesture subscriber (every robot's
gesture key: validated, queued in its session), the service's liveliness tokens, and per session
the command and telemetry publishers and a subscriber on the robot's state key with a
``RingChannel`` (a :class:`~server.service.robot_link.RobotChannel`, declared before the session
is built and passed to it): states wait in zenoh until the scheduler takes them at its next
tick, so no Python callback runs per state sample. Its parts are objects of their own:

- :class:`~server.service.queries.QueryServer`: the RPC and session-state queryables and their
  workers; the RPC handlers see the host only as a :class:`~server.service.rpc.Service`;
- :class:`~server.service.robot_directory.RobotDirectory`: the robots' liveliness tokens (a
  robot's session stops commanding while it is gone) and their info;
- :class:`~server.service.fleet.FleetMember`: the other services, and the check that gives up
  the sessions another service claimed and takes over the orphans (``take``, ``give_up``);
- :class:`~server.service.meshcat_ports.MeshcatPorts` and :class:`~server.service.drops.Drops`.

Zenoh callbacks never call the zenoh API (the gesture callback queues, the liveliness callbacks
hand an event to the events thread).
"""

from __future__ import annotations

import logging
import secrets
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from server.realtime.collector import GcPauses, freeze_start_up
from server.rmw_zenoh.node import undeclare
from server.service import demonstrations, session_recording
from server.service.behaviours import Behaviours, new_id
from server.service.drops import Drops
from server.service.fleet import FleetMember
from server.service.meshcat_ports import MeshcatPorts
from server.service.ownership import review
from server.service.queries import QueryServer
from server.service.registry import SessionRegistry
from server.service.robot_directory import RobotDirectory
from server.service.robot_link import RobotChannel
from server.service.scheduler import Scheduler
from server.service.session import Session, engine_parameters, hash_token
from server.store import SessionRow
from server.store.location import parse as parse_store
from server.store.opening import open_store
from server.wire import keys
from server.wire.fabric import payload_bytes
from server.wire.protocol import ProtocolError, RobotInfo, SessionCreate

log = logging.getLogger(__name__)


def warm_up() -> None:
    """Compile the numba kernels and tune the GIL before anything is announced: the first
    session must not wait for numba."""
    from server.coaching.batch import compile_batch_kernels
    from server.coaching.limiter import compile_kernels as compile_limiter_kernels
    from server.coaching.session import compile_kernels

    # a finer GIL switch interval keeps the scheduler on time while another thread computes
    sys.setswitchinterval(0.0005)
    compile_kernels()
    compile_batch_kernels()
    compile_limiter_kernels()


@dataclass(frozen=True)
class SessionOptions:
    """How the host builds its sessions."""

    data_dir: Path  # the SQLite database and the session recordings
    control_period: float
    gesture_timeout: float
    record: bool  # record every session to MCAP in ``data_dir/recordings``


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
        from server.recording.kept import KeptRecordings
        from server.wire.fabric import open_session

        self.service_id = keys.check_id(service_id)
        self.options = SessionOptions(Path(data_dir), float(control_period), float(gesture_timeout), bool(record))
        self.meshcat = MeshcatPorts(meshcat, meshcat_host, meshcat_port)
        #: the recordings sessions left when they ended (``kept_recording.*`` RPCs)
        self.kept = KeptRecordings(self.options.data_dir / "recordings")
        self.store = open_store(parse_store(store, self.options.data_dir))
        self.behaviours = Behaviours(self.store, self.service_id)
        self.scheduler = Scheduler(self.options.control_period, clock=clock, realtime_priority=realtime_priority)
        self.gc_pauses = GcPauses()
        self._own_zsession = zsession is None
        self.zsession = (
            zsession if zsession is not None else open_session(connect, mode=mode, user=user, password=password)
        )
        self.registry = SessionRegistry()
        self.drops = Drops()
        #: held by a create, a delete and the ownership check's review (docs/fleet.md, item 8)
        self.lifecycle = threading.RLock()
        self._stop = threading.Event()
        self._declared: list = []  # the gesture subscriber and the service's tokens
        self._ownership: threading.Thread | None = None
        self.started_at = time.time()
        #: the other services of the fleet and this one's ownership of its sessions (docs/fleet.md)
        self.fleet = FleetMember(self)
        self.robots = RobotDirectory(
            self.zsession, self.drops, self.registry.lock, self.registry.by_robot.get, self._stop
        )
        self.queries = QueryServer(
            self.zsession,
            self.service_id,
            self,
            self.drops,
            robot_state=self.robot_session_state,
            on_stale_owner=self.fleet.wake,
            store_where=self.store.where,
            stop=self._stop,
        )

    # ------------------------------------------------------------------ what fleet.py and demonstrations.py read
    @property
    def clock(self):
        return self.scheduler.clock

    @property
    def sessions(self) -> dict[str, Session]:
        return self.registry.running

    @property
    def unrestored(self) -> dict[str, dict]:
        return self.registry.unrestored

    @property
    def alive(self) -> set[str]:
        return self.robots.alive

    @property
    def infos(self) -> dict[str, RobotInfo]:
        return self.robots.infos

    @property
    def robot_zids(self) -> dict[str, str]:
        return self.robots.zids

    def robot_info(self, rid: str, *, refresh: bool = False, timeout: float = 2.0) -> RobotInfo:
        return self.robots.info(rid, refresh=refresh, timeout=timeout)

    # ------------------------------------------------------------------ start / stop
    def start(self) -> None:
        warm_up()
        z = self.zsession
        self.fleet.look_up_peers()  # before any session is claimed: a live peer's sessions stay its own
        self._restore()
        self._declared.append(z.declare_subscriber(keys.ALL_GESTURES, self._gesture_callback()))
        # robots take commands and the API RPC answers only from the zenoh id named here: declared
        # before the first answer can leave (else the API drops it as "not a running instance")
        self._declared.append(z.liveliness().declare_token(keys.alive_service_instance(self.service_id, str(z.zid()))))
        self.queries.start()
        self.robots.start(on_service=self.fleet.service_seen)
        self._ownership = threading.Thread(target=self.fleet.run, args=(self._stop,), name="ownership", daemon=True)
        self._ownership.start()
        # start-up objects out of every later collection (a full one paused a tick for 60-100 ms)
        log.info("%d start-up objects frozen out of the garbage collector", freeze_start_up())
        self.gc_pauses.install()  # the collections of the running service, not of its start-up
        self.scheduler.start()
        self._declared.append(z.liveliness().declare_token(keys.alive_service(self.service_id)))
        log.info(
            "service %s up: %d session(s) restored, data in %s",
            self.service_id,
            len(self.sessions),
            self.options.data_dir,
        )

    def _gesture_callback(self):
        """The gesture subscriber's callback: each sample queued in its robot's session."""
        by_robot, drops = self.registry.by_robot, self.drops

        def on_gesture(sample) -> None:
            rid = keys.robot_id_of(str(sample.key_expr))
            s = by_robot.get(rid) if rid else None
            if s is None:
                drops.count("gesture_no_session")
                drops.log(f"dropped a gesture on {sample.key_expr}: no session for this robot")
                return
            try:
                s.runtime.on_zenoh_gesture(payload_bytes(sample))
            except ProtocolError as exc:
                drops.log(str(exc))
            except Exception as exc:  # never let a hostile payload escape into zenoh
                s.runtime.drops["zenoh_gesture_error"] += 1
                drops.log(f"session {s.id}: dropped a zenoh gesture ({type(exc).__name__}): {exc}")

        return on_gesture

    def close(self) -> None:
        self._stop.set()
        undeclare(*self._declared)
        self.scheduler.close()
        for s in list(self.sessions.values()):
            self._detach(s)
        self.robots.close()
        self.queries.close()
        self.fleet.wake()
        if self._ownership is not None:
            self._ownership.join(timeout=2.0)
        if self._own_zsession:
            try:
                self.zsession.close()
            except Exception:
                pass
        self.store.close()
        self.gc_pauses.uninstall()

    # ------------------------------------------------------------------ sessions on the fabric
    def _build(self, row: SessionRow, steps: list, undone: list = (), robot=None) -> Session:
        """The session of ``row`` on its robot's publishers and state subscriber (declared here,
        undeclared again when the session cannot be built)."""
        link = RobotChannel.declare(self.zsession, row.robot_id)
        try:
            return Session(
                row,
                steps,
                self.store,
                self.scheduler.lock,
                control_period=self.options.control_period,
                gesture_timeout=self.options.gesture_timeout,
                link=link,
                undone=undone,
                robot=robot,
            )
        except BaseException:
            link.close()
            raise

    def _attach(self, s: Session) -> None:
        """Open the session's RPC key, start recording and its viewer, and hand it to the
        scheduler (registered already: the robot directory tells it its robot's zenoh id)."""
        rt = s.runtime
        rt.robot_source(self.robots.zids.get(s.robot_id))
        self.queries.open_session(s.id)
        if self.options.record:
            session_recording.start(s, self.options.data_dir / "recordings")
        self.meshcat.open_viewer(s)  # before the session is stepped: loading meshes holds the GIL
        self.scheduler.add(rt)

    def _detach(self, s: Session) -> None:
        self.scheduler.remove(s.runtime)
        s.close()
        self.meshcat.release(s.meshcat_port)
        s.runtime.link.close()
        self.queries.close_session(s.id)
        session_recording.stop(s)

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

    def held_fences(self) -> dict[str, int]:
        """The sessions this service runs, each with its fence (``FleetMember``)."""
        return self.registry.fences()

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
            return None
        s.own(new_fence)
        s.runtime.robot_alive_at_start(robot_alive)
        self.registry.add(s)
        self._attach(s)
        return s

    def give_up(self, sid: str, stored) -> None:
        """Stop running a session another service holds now (nothing of it is deleted)."""
        s = self.registry.pop(sid)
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
        """Keep a stored session that cannot run: shown in health and by the API, its robot
        refused to new sessions until it is deleted (docs/store.md), its RPC key answered."""
        entry["error"] = str(entry["error"])[:300]
        log.error(
            "session %s (robot %s) could not be restored: %s", entry["session_id"], entry["robot_id"], entry["error"]
        )
        self.registry.unrestored[entry["session_id"]] = entry
        self.queries.open_session(entry["session_id"])

    def delete_unrestored(self, sid: str) -> None:
        with self.lifecycle:
            self.store.delete_session(sid)
            self.registry.unrestored.pop(sid, None)
        self.queries.close_session(sid)
        log.info("unrestorable session %s deleted", sid)

    def create_session(self, req: SessionCreate) -> dict:
        """A new session for the live robot ``req.robot_id``: its state and its coach token."""
        rid = req.robot_id
        with self.lifecycle:
            info, robot = self._robot_for_session(rid)
            row, token = self._new_row(req, info, robot)
            try:
                s = self._build(row, [], robot=robot)
            except ValueError as exc:  # e.g. a model whose limits the limiter cannot work with
                raise ProtocolError(f"robot {rid} ({info.model}) cannot be coached: {exc}", 422) from None
            except ProtocolError:
                raise
            except Exception as exc:  # e.g. Pinocchio refusing a narrowed model: never a 500
                raise ProtocolError(
                    f"robot {rid} ({info.model}) cannot be coached: {type(exc).__name__}: {exc}", 422
                ) from None
            row.coached_weights = s.steps.coached_weights.tolist()
            self.store.save_session(row)
            s.own(row.fence)
            s.runtime.robot_alive_at_start(rid in self.robots.alive)
            self.registry.add(s)
            self._attach(s)
        log.info("session %s created for robot %s (%s)", s.id, rid, info.model)
        return {"session": self.state(s), "coach_token": token}

    def _robot_for_session(self, rid: str):
        """The info and the model of robot ``rid``, refused when it cannot have a new session."""
        taken = self.registry.robot_taken(rid)
        if taken is not None:
            raise ProtocolError(taken, 409)
        if rid not in self.robots.alive:
            raise ProtocolError(f"robot {rid} is not on the fabric (no liveliness token)", 404)
        other = self.store.session_of_robot(rid)
        if other is not None:  # of another service of the fleet (docs/fleet.md)
            raise ProtocolError(f"robot {rid} already has a session ({other}) on another service", 409)
        info, robot = self.robots.model_of(rid)
        return info, robot

    def _new_row(self, req: SessionCreate, info: RobotInfo, robot) -> tuple[SessionRow, str]:
        """The stored row of a new session (what it learns, its weights) and its coach token."""
        rid = req.robot_id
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
            n_kernels = engine_parameters(info.model, params, self.options.control_period).dmp.n_kernels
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
        return row, token

    def delete_session(self, s: Session) -> None:
        # the store first (the ownership check takes over a stored session that does not run
        # here), fenced: a session another service has claimed is not this one's to delete
        with self.lifecycle:
            self.store.delete_session(s.id, fence=s.runtime.fence)
            if self.registry.pop(s.id) is not None:  # else given up meanwhile
                self._detach(s)
        log.info("session %s deleted", s.id)

    # ------------------------------------------------------------------ what the RPC handlers ask (rpc.Service)
    def find_session(self, sid) -> Session:
        """The running session ``sid``; refused (404, or 409 / 503 saying why it does not run here)."""
        return self.registry.find(sid, self.store.ownership)

    def unrestored_entry(self, sid) -> dict | None:
        return self.registry.unrestored.get(sid) if isinstance(sid, str) else None

    def live_session_ids(self) -> set[str]:
        return self.registry.live_ids()

    def token_hash_of(self, sid) -> str | None:
        return self.registry.token_hash_of(sid)

    def state(self, s: Session) -> dict:
        return s.state(self.scheduler.stats())

    def states(self) -> list[dict]:
        stats = self.scheduler.stats()
        return [s.state(stats) for s in list(self.registry.running.values())]

    def robot_session_state(self, rid: str) -> dict | None:
        """The state of robot ``rid``'s session (the session-state queryable), None without one."""
        s = self.registry.by_robot.get(rid)
        return self.state(s) if s is not None else None

    def behaviour_summaries(self) -> list[dict]:
        return [b.summary() for b in self.store.behaviours()]

    def robots_list(self) -> list[dict]:
        return self.robots.listing()

    def record_event(self, s: Session, kind: str, detail: dict) -> None:
        session_recording.event(s, kind, detail)

    def health(self) -> dict:
        return {
            "status": "degraded" if self.registry.unrestored else "ok",  # a stored session does not run
            "service_id": self.service_id,
            "sessions": len(self.registry.running),
            "fleet": self.fleet.health(),
            "unrestored_sessions": self.registry.unrestored_public(),
            "robots_alive": sorted(self.robots.alive),
            "demonstration_recordings": demonstrations.recording_now(),
            "meshcat": self.meshcat.health(),
            "control_period": self.options.control_period,
            "gesture_timeout": self.options.gesture_timeout,
            "drops": self.drops.counts(),
            "uptime_s": time.time() - self.started_at,
            "scheduler": self.scheduler.stats(),
            "gc": self.gc_pauses.stats(),
        }
