"""The robots a service sees on the fabric: their liveliness and their info.

A robot is *alive* while its liveliness token ``coach/alive/robot/<rid>`` is up. The zenoh
callbacks of the liveliness subscribers only queue (they never call the zenoh API); one events
thread tells each robot's session (:meth:`RobotDirectory.seen`) and hands the services' tokens
to the fleet, in the order they came. Its info (model, joints, limits) is asked for with a
query on ``coach/robot/<rid>/info`` on a small pool of its own (a hung robot can take seconds:
never on the events or RPC threads), one query per robot at a time, and cached until the robot
goes; the zenoh id that answered is the source its states must come from.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from typing import TYPE_CHECKING, Callable

from server.coaching.parameters import paper_coupling
from server.models.robots import Robot, RobotError, load_robot
from server.rmw_zenoh.node import undeclare
from server.service import demonstrations
from server.wire import keys
from server.wire.fabric import payload_bytes, replier_zid
from server.wire.protocol import ProtocolError, RobotInfo, decode

if TYPE_CHECKING:  # pragma: no cover
    from server.service.drops import Drops
    from server.service.session import Session

log = logging.getLogger(__name__)

#: Threads asking robots for their info.
INFO_WORKERS = 4


class RobotDirectory:
    """The live robots, their cached info and the zenoh ids their info came from.

    Parameters
    ----------
    zsession : the service's zenoh session
    drops : where invalid info replies are counted
    lock : the host's lock (it guards the sessions too: a robot's session learns of its robot
        under it)
    session_of : the running session of a robot id, or None
    stop : set when the service stops (no more info queries)
    """

    def __init__(
        self,
        zsession,
        drops: Drops,
        lock: threading.RLock,
        session_of: Callable[[str], Session | None],
        stop: threading.Event,
    ):
        self.alive: set[str] = set()
        self.infos: dict[str, RobotInfo] = {}
        #: robot id -> zenoh id of the session that answered its info query (its states' source)
        self.zids: dict[str, str] = {}
        self._zsession = zsession
        self._drops = drops
        self._lock = lock
        self._session_of = session_of
        self._stop = stop
        self._pool = ThreadPoolExecutor(max_workers=INFO_WORKERS, thread_name_prefix="info")
        self._pending: set[str] = set()
        self._events: queue.Queue = queue.Queue()
        self._subscribers: list = []
        self._thread: threading.Thread | None = None

    def start(self, on_service: Callable[[str | None, bool], None]) -> None:
        """Watch the robots' liveliness tokens, and the services' (``on_service(sid, alive)``)."""
        import zenoh

        def on_robot_token(sample) -> None:
            self._events.put(("robot", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        def on_service_token(sample) -> None:
            self._events.put(("service", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

        liveliness = self._zsession.liveliness()
        self._subscribers += [
            liveliness.declare_subscriber(keys.ALIVE_ROBOTS, on_robot_token, history=True),
            liveliness.declare_subscriber(keys.ALIVE_SERVICES, on_service_token, history=True),
        ]
        self._thread = threading.Thread(target=self._run, args=(on_service,), name="events", daemon=True)
        self._thread.start()

    def close(self) -> None:
        undeclare(*self._subscribers)
        self._events.put(None)
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._pool.shutdown(wait=False, cancel_futures=True)

    def _run(self, on_service: Callable[[str | None, bool], None]) -> None:
        while not self._stop.is_set():
            event = self._events.get()
            if event is None:
                return
            kind, key, alive = event
            if kind == "service":
                on_service(keys.service_id_of(key), alive)
                continue
            rid = keys.robot_id_of(key)
            if rid is not None:
                self.seen(rid, alive)

    def seen(self, rid: str, alive: bool) -> None:
        """Robot ``rid``'s token came (``alive``) or went: its session is told, its info asked for."""
        with self._lock:
            if alive:
                self.alive.add(rid)
            else:
                self.alive.discard(rid)
                self.infos.pop(rid, None)
                self.zids.pop(rid, None)
            s = self._session_of(rid)
        if s is not None and not alive:
            s.runtime.robot_source(None)
        if s is not None:
            s.runtime.robot_alive(alive)
        if alive:
            self.refresh(rid)

    def refresh(self, rid: str) -> None:
        """Query a robot's info on the info pool (one query per robot at a time)."""
        with self._lock:
            if rid in self._pending or self._stop.is_set():
                return
            self._pending.add(rid)

        def run() -> None:
            try:
                self.info(rid, refresh=True)
            except ProtocolError as exc:
                log.debug("%s", exc)
            finally:
                with self._lock:
                    self._pending.discard(rid)

        try:
            self._pool.submit(run)
        except RuntimeError:  # shut down
            with self._lock:
                self._pending.discard(rid)

    def info(self, rid: str, *, refresh: bool = False, timeout: float = 2.0) -> RobotInfo:
        """Robot ``rid``'s info, cached unless ``refresh``; 503 when it does not answer."""
        if not refresh and rid in self.infos:
            return self.infos[rid]
        info = zid = None
        for _ in range(3):
            info, zid = self._ask(rid, timeout)
            if info is not None:
                break
            time.sleep(0.1)
        if info is None:
            raise ProtocolError(f"robot {rid} does not answer its info query", 503)
        with self._lock:
            if rid in self.alive:  # not gone meanwhile
                self.infos[rid] = info
                if zid is not None:
                    self.zids[rid] = zid
                    s = self._session_of(rid)
                    if s is not None:
                        s.runtime.robot_source(zid)
        return info

    def model_of(self, rid: str) -> tuple[RobotInfo, Robot]:
        """Robot ``rid``'s info and its model, loaded here: 503 when it does not answer, 422 when
        the model cannot be loaded, 409 when the robot's joints are not the model's."""
        info = self.info(rid)
        try:
            robot = load_robot(info.model)
        except RobotError as exc:
            raise ProtocolError(f"robot model {info.model!r} cannot be loaded here: {exc}", 422) from None
        if robot.n_joints != info.n_joints:
            raise ProtocolError(
                f"robot {rid} reports {info.n_joints} joints, model {info.model} has {robot.n_joints}", 409
            )
        return info, robot

    def _ask(self, rid: str, timeout: float) -> tuple[RobotInfo | None, str | None]:
        """One info query: the first valid reply naming ``rid``, and the zenoh id it came from."""
        try:
            for reply in self._zsession.get(keys.robot_info(rid), timeout=timeout):
                if reply.ok is None:
                    continue
                try:
                    info = decode(RobotInfo, payload_bytes(reply.ok))
                except ProtocolError as exc:
                    self._drops.count("info_invalid")
                    self._drops.log(f"robot {rid}: invalid info: {exc}")
                    continue
                if info.robot_id != rid:
                    self._drops.count("info_invalid")
                    self._drops.log(f"robot {rid}: its info names robot {info.robot_id}")
                    continue
                return info, replier_zid(reply)
        except Exception as exc:
            log.debug("info query for %s failed: %s", rid, exc)
        return None, None

    def listing(self) -> list[dict]:
        """The live robots with their cached info (never waits for a robot: a robot whose info
        is not known yet is listed with what its session knows, and its info is asked for)."""
        with self._lock:
            alive = sorted(self.alive)
            infos = {rid: self.infos.get(rid) for rid in alive}
        return [self._entry(rid, infos[rid], self._session_of(rid)) for rid in alive]

    def _entry(self, rid: str, info: RobotInfo | None, s: Session | None) -> dict:
        entry = {"robot_id": rid, "alive": True, "session_id": s.id if s is not None else None}
        if info is None:
            self.refresh(rid)
            if s is not None:
                entry.update(
                    model=s.model,
                    n_joints=s.n_joints,
                    joint_names=list(s.robot.joint_names),
                    paper_coupling=asdict(paper_coupling(s.model)),
                )
            return entry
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
            self.refresh(rid)  # in the background: fresh figures for the next listing
        return entry
