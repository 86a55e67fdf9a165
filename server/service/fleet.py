"""This service as a member of a fleet (docs/fleet.md): the other services' tokens, and the
ownership check that gives up taken sessions and takes over orphaned ones.

``FleetMember`` runs the decision of :mod:`server.service.ownership` every ``LEASE_CHECK_S``
(and at once when a peer's token goes) on its own thread. It needs little of the sessions
host (``SessionsHost``): its id, zenoh session, store, clock and the robots it sees; the fences
of the sessions it runs (``held_fences``); ``take`` (claim a stored session and run it) and
``give_up`` (stop running one). Zenoh callbacks never call it: the host's events thread hands
it the peers' tokens (``service_seen``).
"""

from __future__ import annotations

import logging
import threading
import time

from server.service.ownership import LEASE_CHECK_S, TAKEOVER_GRACE_S, review
from server.wire import keys

log = logging.getLogger(__name__)

#: Takeovers kept for health (the latest).
TAKEOVERS_KEPT = 100


class FleetMember:
    """The fleet as one service sees it, and its ownership check (see the module docstring)."""

    def __init__(self, host):
        self.host = host
        #: the other services whose tokens are up, and since when each gone one is gone
        self.services_alive: set[str] = set()
        self.service_gone_at: dict[str, float] = {}
        #: whether the last check could read the store, and when one last did
        self.store_reachable = True
        self.store_confirmed_at = host.clock()
        #: the sessions this service took over from another, oldest first
        self.takeovers: list[dict] = []
        self._wake = threading.Event()
        self._linked_since: float | None = host.clock() - TAKEOVER_GRACE_S  # linked at start (else no session)

    # ------------------------------------------------------------------ the peers
    def look_up_peers(self) -> None:
        """The services up now, asked of the fabric (before the first session is claimed)."""
        for reply in self.host.zsession.liveliness().get(keys.ALIVE_SERVICES, timeout=1.0):
            sid = keys.service_id_of(reply.ok.key_expr) if reply.ok is not None else None
            if sid is not None and sid != self.host.service_id:
                self.services_alive.add(sid)

    def service_seen(self, sid: str | None, alive: bool) -> None:
        """Another service's token came or went; its going starts the takeover of its sessions."""
        if sid is None or sid == self.host.service_id:
            return
        if alive:
            if sid not in self.services_alive:
                log.info("service %s is up", sid)
            self.services_alive.add(sid)
            self.service_gone_at.pop(sid, None)
        else:
            self.services_alive.discard(sid)
            self.service_gone_at[sid] = self.host.clock()
            log.warning("service %s is gone: its sessions are taken over", sid)
            self._wake.set()

    def wake(self) -> None:
        """Run the check now (a peer went, a write was refused as stale, or shutting down)."""
        self._wake.set()

    def health(self) -> dict:
        return {
            "services_alive": sorted(self.services_alive),
            "store_reachable": self.store_reachable,
            "takeovers": list(self.takeovers[-10:]),
        }

    # ------------------------------------------------------------------ the ownership check
    def run(self, stop: threading.Event) -> None:
        """The check every ``LEASE_CHECK_S`` (or when woken) until ``stop`` is set."""
        while not stop.is_set():
            self._wake.wait(LEASE_CHECK_S)
            self._wake.clear()
            if stop.is_set():
                return
            try:
                self.check()
            except Exception:  # never let the check die: the next one runs anyway
                log.exception("the ownership check failed")

    def check(self) -> None:
        """Confirm this service's sessions in the store, give up those another service claimed,
        take over the orphans (``ownership.review``). While the store cannot be read nothing
        changes: the sessions go on with their last behaviour (the robots' fences keep a stale
        owner off them).

        The whole review holds the host's ``lifecycle`` lock: a session being created or
        deleted is in the store but not running yet, or running but no longer stored, and the
        review would take the one over as a former run's or give the other up."""
        with self.host.lifecycle:
            self._review()

    def _review(self) -> None:
        host = self.host
        now = host.clock()
        try:
            ownerships = host.store.ownerships()
        except Exception as exc:
            if self.store_reachable:
                log.error("the store cannot be read (%s): the sessions go on, new steps fail until it is back", exc)
            self.store_reachable = False
            return
        if not self.store_reachable:
            log.info("the store answers again")
        self.store_reachable = True
        self.store_confirmed_at = now
        decision = review(
            host.service_id,
            host.held_fences(),
            ownerships,
            set(self.services_alive),
            dict(self.service_gone_at),
            now,
            skip=set(host.unrestored),
        )
        for sid in decision.give_up:
            host.give_up(sid, ownerships.get(sid))
        if not decision.claim or not self._fabric_settled(now):
            return  # nothing to take; or cut off, or just back: the peers' tokens may not all be known
        rows = {r.id: r for r in host.store.readable_sessions()[0]}
        owners_up = {
            owner: self._service_up(owner)
            for owner in {rows[sid].owner for sid, _ in decision.claim if sid in rows}
            if owner not in (None, host.service_id)
        }
        for sid, fence in decision.claim:
            row = rows.get(sid)
            if row is None or (row.owner, row.fence) != ownerships[sid]:
                continue  # changed meanwhile: the next check sees it
            alive = row.robot_id in host.alive
            if row.owner not in (None, host.service_id) and (not alive or owners_up.get(row.owner)):
                # only a service that sees the robot takes over (one cut off from the fabric sees
                # every peer gone), and only from an owner the fabric confirms gone (a service
                # that reconnects may be told of a peer's going late, after it came back)
                continue
            s = host.take(row, fence, robot_alive=alive)
            if s is not None:
                self.takeovers.append(
                    {"session_id": sid, "from": row.owner, "fence": s.runtime.fence, "at": time.time()}
                )
                del self.takeovers[:-TAKEOVERS_KEPT]
                log.warning(
                    "session %s (robot %s) taken over from service %s (fence %d)",
                    sid,
                    row.robot_id,
                    row.owner,
                    s.runtime.fence,
                )

    def _fabric_settled(self, now: float) -> bool:
        """Whether this service has been linked to the fabric (a router or a peer) for at least
        ``TAKEOVER_GRACE_S``: a service cut off sees every peer gone, and one just back learns
        the tokens of the others one by one, so neither takes over sessions."""
        try:
            info = self.host.zsession.info
            linked = bool(list(info.routers_zid()) or list(info.peers_zid()))
        except Exception:
            linked = False
        if not linked:
            self._linked_since = None
            return False
        if self._linked_since is None:
            self._linked_since = now
        return now - self._linked_since >= TAKEOVER_GRACE_S

    def _service_up(self, sid: str) -> bool:
        """Whether the fabric has service ``sid``'s token now (asked, not from the events)."""
        try:
            for reply in self.host.zsession.liveliness().get(keys.alive_service(sid), timeout=1.0):
                if reply.ok is not None:
                    self.service_seen(sid, True)
                    return True
        except Exception as exc:
            log.debug("liveliness query for service %s failed: %s", sid, exc)
            return True  # not known to be gone: leave its sessions
        return False
