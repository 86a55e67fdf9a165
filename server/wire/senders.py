"""Who sent it: the zenoh ids of samples and replies, the live instances of the services.

A publisher names itself in each sample's ``source_info`` (``source_info_of``); a receiver binds
a key to the session expected to publish there (``source_zid``, ``replier_zid``), and knows
which sessions are running service instances (``ServiceInstances``). The router's access control
list decides who may publish at all (docs/security.md).
"""

from __future__ import annotations

import threading

import zenoh

from server.wire import keys


def source_zid(sample) -> str | None:
    """The zenoh id in a sample's (or query's) ``source_info``, None without one.

    The publisher sets it (``put(..., source_info=SourceInfo(publisher.id, sn))``); zenoh does
    not authenticate it. It binds a key to the session that is expected to publish there; the
    router's access control list decides who may publish at all (docs/security.md).
    """
    try:
        info = sample.source_info
        return None if info is None else str(info.source_id.zid)
    except Exception:
        return None


def replier_zid(reply) -> str | None:
    """The zenoh id of the session that sent a query ``reply`` (None if zenoh does not say)."""
    try:
        rid = reply.replier_id
        return None if rid is None else str(rid.zid)
    except Exception:
        return None


def source_info_of(publisher):
    """A ``zenoh.SourceInfo`` naming ``publisher`` (pass it to every ``put`` of that publisher)."""
    return zenoh.SourceInfo(publisher.id, 0)


class ServiceInstances:
    """The zenoh ids of the running instances of a service (``"*"``: of every service), from
    their ``coach/alive/service/<sid>/<zid>`` liveliness tokens, which only the service
    identity may declare; and so which services are up (``service_ids``). ``zid in instances``
    is safe in zenoh callbacks (no zenoh call)."""

    def __init__(self, session, service_id: str = "*"):
        self.session = session
        self.key = keys.alive_service_instance(service_id, "*")
        self._services: dict[str, str] = {}  # zid -> service id
        self._lock = threading.Lock()
        self._sub = session.liveliness().declare_subscriber(self.key, self._on_token, history=True)

    @staticmethod
    def _ids_of(key) -> tuple[str, str]:
        """(service id, zenoh id) of a ``coach/alive/service/<sid>/<zid>`` key."""
        sid, zid = str(key).rsplit("/", 2)[-2:]
        return sid, zid

    def _on_token(self, sample) -> None:  # zenoh thread
        sid, zid = self._ids_of(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._services[zid] = sid
            else:
                self._services.pop(zid, None)

    def __contains__(self, zid) -> bool:
        return zid is not None and zid in self._services

    @property
    def zids(self) -> frozenset[str]:
        return frozenset(self._services)

    @property
    def service_ids(self) -> list[str]:
        """The ids of the services with a running instance, sorted."""
        with self._lock:
            return sorted(set(self._services.values()))

    def refresh(self, timeout: float = 1.0) -> frozenset[str]:
        """Ask the fabric for the tokens now (not from a zenoh callback); returns the ids."""
        found = {}
        for reply in self.session.liveliness().get(self.key, timeout=timeout):
            if reply.ok is not None:
                sid, zid = self._ids_of(reply.ok.key_expr)
                found[zid] = sid
        with self._lock:
            self._services.update(found)
        return frozenset(found)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


__all__ = ["source_zid", "replier_zid", "source_info_of", "ServiceInstances"]
