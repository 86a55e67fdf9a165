"""The zenoh entities of a sim process's robots, and the info each robot announces.

Per robot id: the publisher of ``coach/robot/<rid>/state`` (with its ``source_info``), the
subscriber of ``coach/robot/<rid>/command`` (a ``RingChannel(COMMAND_RING)``, read by
``robot_sim.intake.CommandIntake``), the queryable ``coach/robot/<rid>/info`` (``RobotInfo``,
polled about every ``INFO_POLL_S``, the robots' polls spread over the ticks) and the liveliness
token ``coach/alive/robot/<rid>``; for the process, the live coaching services' zenoh ids
(``ServiceInstances``: commands from any other session are dropped).
"""

from __future__ import annotations

import logging

import numpy as np

from robot_sim.intake import COMMAND_RING
from robot_sim.tracking import TrackingModel
from server.rmw_zenoh.node import undeclare
from server.wire import keys
from server.wire.fabric import ServiceInstances, source_info_of
from server.wire.protocol import RobotInfo, encode

log = logging.getLogger(__name__)

#: How often each robot's info queryable is polled (the simulation thread answers it).
INFO_POLL_S = 0.05


def robot_infos(robot, robot_ids: list[str], model: TrackingModel, active_joints) -> list[RobotInfo]:
    """The ``RobotInfo`` of each robot: ``robot``'s joints with ``model``'s limits (``model``
    is the robot's canonical name, so ``load_robot(info.model)`` rebuilds it)."""
    return [
        RobotInfo(
            robot_id=rid,
            model=robot.name,
            n_joints=robot.n_joints,
            joint_names=list(robot.joint_names),
            lower=[float(v) for v in np.clip(model.lower, -1e6, 1e6)],
            upper=[float(v) for v in np.clip(model.upper, -1e6, 1e6)],
            velocity_limit=[float(v) for v in model.vmax],
            active_joints=active_joints,
        )
        for rid in robot_ids
    ]


class FabricEntities:
    """What the robots of one process declare on the fabric (see the module docstring).

    Parameters
    ----------
    infos : list of RobotInfo
        One per robot, in the order of the state arrays (``robot_infos``).
    rate : float
        The simulation rate, Hz: the info queryables are polled every ``rate * INFO_POLL_S`` ticks.
    """

    def __init__(self, infos: list[RobotInfo], rate: float):
        self.infos = infos
        self.info_bytes = [encode(info) for info in infos]
        self.info_every = max(1, int(round(rate * INFO_POLL_S)))
        self.publishers: list = []
        self.sources: list = []  # zenoh.SourceInfo per state publisher: the service binds us by it
        self.subscribers: list = []
        self.queryables: list = []
        self.tokens: list = []
        self.services = None
        self.publish_errors = 0
        self.declared = False

    def declare(self, session) -> None:
        """Declare, per robot, publisher, subscriber, queryable and liveliness token."""
        import zenoh

        self.services = ServiceInstances(session)
        for info in self.infos:
            rid = info.robot_id
            # Not express: the states of one tick leave in one batch (one write instead of one
            # per robot; express puts cost 4x as much CPU with 24 robots).
            publisher = session.declare_publisher(
                keys.robot_state(rid), express=False, congestion_control=zenoh.CongestionControl.DROP
            )
            self.publishers.append(publisher)
            self.sources.append(source_info_of(publisher))
            self.subscribers.append(
                session.declare_subscriber(keys.robot_command(rid), zenoh.handlers.RingChannel(COMMAND_RING))
            )
            self.queryables.append(session.declare_queryable(keys.robot_info(rid), zenoh.handlers.FifoChannel(64)))
            self.tokens.append(session.liveliness().declare_token(keys.alive_robot(rid)))
        self.declared = True

    def publish(self, states: list[bytes]) -> None:
        """Put each robot's state payload (a failed put is counted, logged now and then)."""
        for pub, source, payload in zip(self.publishers, self.sources, states):
            try:
                pub.put(payload, source_info=source)
            except Exception as exc:  # a closed session during shutdown
                self.publish_errors += 1
                if self.publish_errors == 1 or self.publish_errors % 5000 == 0:
                    log.warning("publishing states failed (%d times): %s", self.publish_errors, exc)

    def answer_queries(self, k: int, budget: int = 64) -> None:
        """Poll the info queryables of the robots whose turn it is at tick ``k``."""
        every = self.info_every
        for i in range(k % every, len(self.queryables), every):
            queryable = self.queryables[i]
            for _ in range(budget):
                try:
                    query = queryable.try_recv()
                except Exception:
                    break
                if query is None:
                    break
                try:
                    with query:  # leaving the block finalises the query (the querier stops waiting)
                        query.reply(keys.robot_info(self.infos[i].robot_id), self.info_bytes[i])
                except Exception as exc:
                    log.debug("info reply failed: %s", exc)

    def close(self) -> None:
        """Undeclare everything (the session itself belongs to the caller)."""
        self.declared = False
        undeclare(*self.tokens, *self.queryables, *self.subscribers, *self.publishers)
        self.tokens, self.queryables, self.subscribers, self.publishers, self.sources = [], [], [], [], []
        if self.services is not None:
            self.services.close()
