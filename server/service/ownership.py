"""Which service owns which session, in a fleet of services sharing one store (docs/fleet.md).

Each stored session names its owner and a fencing number (``SessionRow.owner``, ``.fence``).
A service takes a session with the store's compare-and-set (``claim_session``: the number goes
up by one), and every command and store write it makes for the session carries that number: a
robot drops commands of a number below the highest it has taken
(:class:`~server.wire.robot_io.CommandFence`), the store refuses writes of an old one
(``StaleOwner``). So a stale service (back after a partition, or paused) can neither move a
robot nor change a session that another service holds.

This module is the decision, without I/O: :func:`review` compares what a service holds with
what the store says and with which services are up (their liveliness tokens), and says what to
give up and what to claim. The sessions host runs it every
``LEASE_CHECK_S`` and at once when a service's token goes.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

#: How often a service compares its sessions with the store's owners (seconds).
LEASE_CHECK_S = 0.5
#: A survivor that the rendezvous rule did not pick claims an orphan after this long (the one
#: it picked may be gone as well).
TAKEOVER_GRACE_S = 1.5


def chosen_service(session_id: str, services) -> str:
    """The service that takes an orphaned session over: the highest rendezvous hash of
    (session, service) among ``services``, so orphans spread over the survivors and each
    survivor finds the same answer without asking the others."""

    def score(service_id: str) -> bytes:
        return hashlib.sha256(f"{session_id}/{service_id}".encode()).digest()

    return max(sorted(services), key=score)


@dataclass
class Review:
    """What a service does after comparing its sessions with the store (see :func:`review`)."""

    #: sessions it holds that another service has claimed since (or that are gone)
    give_up: list[str] = field(default_factory=list)
    #: orphaned sessions it claims now: (session id, the fence it saw)
    claim: list[tuple[str, int]] = field(default_factory=list)


def review(
    me: str,
    held: dict[str, int],
    ownerships: dict[str, tuple[str | None, int]],
    alive: set[str],
    gone_since: dict[str, float],
    now: float,
    skip: set[str] = frozenset(),
) -> Review:
    """Compare the sessions ``me`` holds (id -> its fence) with the store's ``ownerships``
    (id -> (owner, fence)), given the services whose tokens are up (``alive``) and since when
    each gone one has been seen gone (``gone_since``, service id -> time; one never seen is
    gone since the start).

    A held session whose stored (owner, fence) is no longer (``me``, its fence) is given up.
    A session nobody alive holds (no owner, an owner that is not ``alive``, or ``me`` without
    holding it: a former run of this service) is claimed when the rendezvous rule picks ``me``
    among the live services, or when its owner has been gone for ``TAKEOVER_GRACE_S``.
    Sessions in ``skip`` (stored but not restorable here) are left alone.
    """
    out = Review()
    for sid, fence in held.items():
        if ownerships.get(sid) != (me, fence):
            out.give_up.append(sid)
    candidates = set(alive) | {me}
    for sid, (owner, fence) in sorted(ownerships.items()):
        if sid in held or sid in skip:
            continue
        if owner is not None and owner != me and owner in alive:
            continue  # held by a live service
        waited = owner is None or owner == me or now - gone_since.get(owner, float("-inf")) >= TAKEOVER_GRACE_S
        if waited or chosen_service(sid, candidates) == me:
            out.claim.append((sid, fence))
    return out
