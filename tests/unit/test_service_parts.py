"""The sessions host's parts (server/service/): the session registry, the Meshcat ports, the
drop log, and the RPC dispatch against a fake service (what ``rpc.Service`` names, no more)."""

from __future__ import annotations

import inspect
import logging
import re
from types import SimpleNamespace

import pytest

from server.service import rpc
from server.service.drops import Drops
from server.service.host import SessionsHost
from server.service.meshcat_ports import MESHCAT_PORTS, MeshcatPorts
from server.service.registry import SessionRegistry
from server.service.session import hash_token
from server.wire.protocol import ProtocolError


def _session(sid="s-1", rid="r1", token="t0k", fence=3):
    """What the registry reads of a session: its ids, token hash and fence."""
    return SimpleNamespace(id=sid, robot_id=rid, token_hash=hash_token(token), runtime=SimpleNamespace(fence=fence))


def _lost(sid="s-9", rid="r9", token="old"):
    return {"session_id": sid, "robot_id": rid, "model": "planar3", "token_hash": hash_token(token), "error": "bad"}


def _refusal(call) -> ProtocolError:
    with pytest.raises(ProtocolError) as refused:
        call()
    return refused.value


# ----------------------------------------------------------------------- registry
def test_the_registry_finds_a_running_session_or_says_why_not():
    reg, s = SessionRegistry(), _session()
    reg.add(s)
    reg.unrestored["s-9"] = _lost()
    held = {"s-7": ("other", 4)}
    assert reg.find("s-1", held.get) is s and reg.by_robot["r1"] is s
    assert _refusal(lambda: reg.find(["s-1"], held.get)).status == 404
    assert _refusal(lambda: reg.find("../etc", held.get)).status == 404
    assert _refusal(lambda: reg.find("s-9", held.get)).status == 409  # stored, could not be restored
    busy = _refusal(lambda: reg.find("s-7", held.get))
    assert busy.status == 503 and "service other" in str(busy)
    assert _refusal(lambda: reg.find("s-5", held.get)).status == 404


def test_the_registry_keeps_a_robot_to_its_session_and_its_tokens():
    reg, s = SessionRegistry(), _session()
    reg.add(s)
    reg.unrestored["s-9"] = _lost()
    assert "already has a session (s-1)" in reg.robot_taken("r1")
    assert "could not be restored" in reg.robot_taken("r9")
    assert reg.robot_taken("r2") is None
    assert reg.fences() == {"s-1": 3}
    assert reg.live_ids() == {"s-1", "s-9"}
    assert reg.token_hash_of("s-1") == hash_token("t0k") and reg.token_hash_of("s-9") == hash_token("old")
    assert reg.token_hash_of("s-5") is None
    assert [set(e) for e in reg.unrestored_public()] == [{"session_id", "robot_id", "model", "error"}]
    other = _session("s-2", "r1")  # the robot's session now is another one: popping s-1 keeps it
    reg.by_robot["r1"] = other
    assert reg.pop("s-1") is s and reg.by_robot["r1"] is other
    assert reg.pop("s-1") is None


# ----------------------------------------------------------------------- meshcat ports, drops
def test_meshcat_ports_are_claimed_lowest_first_and_given_back():
    ports = MeshcatPorts(True, "127.0.0.1", 7100)
    claimed = [ports.claim() for _ in range(MESHCAT_PORTS)]
    assert claimed == list(range(7100, 7100 + MESHCAT_PORTS))
    assert ports.claim() is None  # all taken: the viewer picks a free port
    ports.release(7103)
    ports.release(None)
    assert ports.claim() == 7103
    assert MeshcatPorts(True, "127.0.0.1", None).claim() is None
    assert ports.health() == {"enabled": True, "host": "127.0.0.1", "port": 7100}


def test_drops_are_counted_and_logged_at_most_every_two_seconds(caplog):
    now = [100.0]
    drops = Drops(clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="server.service.drops"):
        for _ in range(3):
            drops.count("rpc_invalid")
            drops.log("dropped an RPC request")
        now[0] += 2.0
        drops.log("dropped a gesture")
    assert drops.counts() == {"rpc_invalid": 3}
    assert [r.getMessage() for r in caplog.records] == [
        "dropped an RPC request",
        "dropped a gesture (+2 more dropped since)",
    ]


# ----------------------------------------------------------------------- the RPC's view of the host
class FakeService:
    """An ``rpc.Service`` on a real registry: no zenoh, no store, no scheduler."""

    def __init__(self):
        self.registry = SessionRegistry()
        self.behaviours = None
        self.kept = SimpleNamespace(has=lambda sid: sid == "s-8")
        self.deleted: list[str] = []

    def health(self):
        return {"status": "ok"}

    def robots_list(self):
        return []

    def create_session(self, req):
        raise ProtocolError(f"robot {req.robot_id} is not on the fabric (no liveliness token)", 404)

    def delete_session(self, s):
        self.registry.pop(s.id)

    def find_session(self, sid):
        return self.registry.find(sid, lambda sid: None)

    def unrestored_entry(self, sid):
        return self.registry.unrestored.get(sid) if isinstance(sid, str) else None

    def delete_unrestored(self, sid):
        self.deleted.append(self.registry.unrestored.pop(sid)["session_id"])

    def live_session_ids(self):
        return self.registry.live_ids()

    def token_hash_of(self, sid):
        return self.registry.token_hash_of(sid)

    def state(self, s):
        return {"session_id": s.id}

    def states(self):
        return [self.state(s) for s in self.registry.running.values()]

    def behaviour_summaries(self):
        return []

    def record_event(self, s, kind, detail):
        pass


def test_the_fake_and_the_host_are_services():
    """Every member of ``rpc.Service`` is the host's (a method, or set in its ``__init__``)."""
    members = {n for n in vars(rpc.Service) if not n.startswith("_")}
    assigned = set(re.findall(r"self\.(\w+) =", inspect.getsource(SessionsHost.__init__)))
    assert members and not [n for n in members if not (hasattr(SessionsHost, n) or n in assigned)]
    fake = FakeService()
    assert not [n for n in members if not hasattr(fake, n)]


def test_dispatch_answers_from_one_status():
    service = FakeService()
    assert rpc.dispatch(service, "health", {}, None) == (200, {"status": "ok"})
    assert _refusal(lambda: rpc.dispatch(service, "session.drop_tables", {}, None)).status == 400
    assert _refusal(lambda: rpc.dispatch(service, "session.create", {"body": []}, None)).status == 422
    body = {"robot_id": "r1"}
    assert _refusal(lambda: rpc.dispatch(service, "session.create", {"body": body}, None)).status == 404
    assert _refusal(lambda: rpc.dispatch(service, "session.get", {"session_id": "s-5"}, None)).status == 404
    ended = _refusal(lambda: rpc.dispatch(service, "recording.get", {"session_id": "s-8"}, None))
    assert ended.status == 404 and "/api/recordings/s-8/recording.mcap" in str(ended)


def test_a_session_that_could_not_be_restored_is_deleted_with_its_stored_token():
    service = FakeService()
    service.registry.unrestored["s-9"] = _lost(token="old")
    args = {"session_id": "s-9"}
    assert _refusal(lambda: rpc.dispatch(service, "session.delete", args, None)).status == 401
    assert _refusal(lambda: rpc.dispatch(service, "session.delete", args, "new")).status == 403
    assert _refusal(lambda: rpc.dispatch(service, "session.get", args, "old")).status == 409
    assert rpc.dispatch(service, "session.delete", args, "old") == (200, {"deleted": "s-9"})
    assert service.deleted == ["s-9"]
