"""The API's doors under load: behaviour, not rates (rates: ``dmp-coach bench api``).

1. A burst of 2000 WebSocket gestures: every one is answered (acked as accepted or dropped,
   or refused with an error frame) and the service received exactly the accepted ones; a
   burst followed at once by a close loses nothing either (counted on ``/metrics``).
2. Watchers of one session share one zenoh subscriber and one state poll; it goes away with
   the last socket.
3. A watcher that stops reading drops its own oldest telemetry frames and is told so in its
   next state frame, while another watcher keeps receiving and the coach's gestures are acked.
4. No request waits behind another's round trip: with 50 RPCs held unanswered by a service
   (a real zenoh queryable of the test), another request is answered.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import threading
import time

import httpx
import pytest
from websockets.sync.client import connect as ws_connect

from server.wire import keys
from tests.support.stack import Stack, in_own_thread, wait_until

pytestmark = pytest.mark.integration

N_BURST = 2000


def _ws(st, sid, **kw):
    return ws_connect(
        f"ws://127.0.0.1:{st.api_port}/api/sessions/{sid}/ws", max_size=None, open_timeout=10, compression=None, **kw
    )


def _gesture(k: int) -> str:
    return json.dumps({"type": "gesture", "gesture": {"kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0], "seq": k}})


def _received(st, sid) -> int:
    return st.rpc("session.get", {"session_id": sid})["result"]["gestures_received"]


def metrics(st) -> dict[str, float]:
    """``/metrics`` as {'name{labels}': value}."""
    out = {}
    for line in httpx.get(f"{st.api_url}/metrics", timeout=10).text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = float(value)
    return out


def _ws_gestures(st) -> dict[str, float]:
    m = metrics(st)
    return {
        o: m[f'dmp_coach_api_gestures_total{{door="ws",outcome="{o}"}}'] for o in ("forwarded", "refused", "dropped")
    }


def _first(ws, kind: str, timeout: float = 10.0) -> dict:
    end = time.monotonic() + timeout
    while True:
        msg = json.loads(ws.recv(timeout=max(end - time.monotonic(), 0.01)))
        if msg["type"] == kind:
            return msg


def _released(st) -> float:
    """The API's releases for coach sockets that closed while their gesture held."""
    return metrics(st)['dmp_coach_api_gestures_total{door="ws",outcome="released_at_close"}']


def test_burst_of_gestures_is_answered_and_counted(planar3_session):
    st, sid, token, c = planar3_session
    before, released_before = _received(st, sid), _released(st)
    accepted = dropped = refused = 0
    with _ws(st, sid) as ws:
        ws.send(json.dumps({"token": token}))
        assert _first(ws, "state")["role"] == "coach"
        for k in range(N_BURST):
            ws.send(_gesture(k))
        last_seq = None
        while accepted + dropped + refused < N_BURST:
            msg = json.loads(ws.recv(timeout=30))
            if msg["type"] == "gestures":
                accepted += msg["accepted"]
                dropped += msg["dropped"]
                last_seq = msg["seq"]
            elif msg["type"] == "error":
                refused += msg.get("refused", 0)
                dropped += msg.get("dropped", 0)
    assert accepted + dropped + refused == N_BURST
    assert accepted > 0 and last_seq == N_BURST - 1  # the newest gesture always goes through
    # the socket closed holding a point gesture: the API's release follows it
    wait_until(lambda: _released(st) - released_before == 1, 20, message="the release for the closed socket")
    wait_until(
        lambda: _received(st, sid) - before == accepted + 1,
        20,
        message=f"the service to count the {accepted} accepted gestures and the release",
    )


def test_burst_then_close_loses_nothing(planar3_session):
    st, sid, token, c = planar3_session
    before, counted = _received(st, sid), _ws_gestures(st)
    released_before = _released(st)
    with _ws(st, sid) as ws:
        ws.send(json.dumps({"token": token}))
        assert _first(ws, "state")["role"] == "coach"
        for k in range(N_BURST):
            ws.send(_gesture(k))
    # the socket is closed: what it sent is still forwarded, and every gesture is counted

    def delta():
        now = _ws_gestures(st)
        return {k: now[k] - counted[k] for k in now}

    wait_until(lambda: sum(delta().values()) == N_BURST, 30, message="every gesture of the closed socket counted")
    d = delta()
    assert d["forwarded"] > 0
    # ... and the API's own release follows (the socket's last gesture held the field)
    wait_until(lambda: _released(st) - released_before == 1, 20, message="the release for the closed socket")
    wait_until(lambda: _received(st, sid) - before == d["forwarded"] + 1, 20, message="the service's count")


def _subscriptions(st) -> float:
    return metrics(st)["dmp_coach_api_telemetry_subscriptions"]


def test_watchers_share_one_subscription(planar3_session):
    st, sid, token, c = planar3_session
    wait_until(lambda: _subscriptions(st) == 0, 20, message="no socket open")
    sockets = [_ws(st, sid) for _ in range(4)]
    try:
        for i, ws in enumerate(sockets):
            ws.send(json.dumps({"token": token if i == 0 else None}))
            assert _first(ws, "state")["role"] == ("coach" if i == 0 else "watcher")
        ticks = [[_first(ws, "telemetry")["tick"] for _ in range(3)] for ws in sockets]
        assert all(t == sorted(t) and len(set(t)) == 3 for t in ticks), ticks
        m = metrics(st)
        assert m["dmp_coach_api_telemetry_subscriptions"] == 1
        assert m['dmp_coach_api_websockets{role="watcher"}'] == 3
        assert m['dmp_coach_api_websockets{role="coach"}'] == 1
    finally:
        for ws in sockets:
            ws.close()
    wait_until(lambda: _subscriptions(st) == 0, 20, message="the subscription closed with the last socket")


class RawWatcher:
    """A WebSocket watcher on a bare socket with a tiny receive buffer that reads nothing
    until told to: the slow client (a library client would keep reading in the background)."""

    def __init__(self, port: int, sid: str):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)
        self.sock.settimeout(30)
        self.sock.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET /api/sessions/{sid}/ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                f"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        assert head.startswith(b"HTTP/1.1 101"), head
        self.send(json.dumps({"token": None}))

    def send(self, text: str) -> None:
        data, mask = text.encode(), os.urandom(4)
        assert len(data) < 126
        self.sock.sendall(bytes([0x81, 0x80 | len(data)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def _exactly(self, n: int) -> bytes:
        out = b""
        while len(out) < n:
            chunk = self.sock.recv(n - len(out))
            if not chunk:
                raise ConnectionError("closed")
            out += chunk
        return out

    def recv(self) -> str:
        """The next text frame (server frames are not masked, not fragmented)."""
        while True:
            b0, b1 = self._exactly(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack("!H", self._exactly(2))[0]
            elif n == 127:
                n = struct.unpack("!Q", self._exactly(8))[0]
            payload = self._exactly(n)
            if b0 & 0x0F == 0x1:
                return payload.decode()
            if b0 & 0x0F == 0x8:
                raise ConnectionError(f"closed by the server: {payload!r}")

    def close(self) -> None:
        self.sock.close()


def test_slow_watcher_drops_only_its_own_frames(planar3_session):
    st, sid, token, c = planar3_session
    dropped0 = metrics(st)["dmp_coach_api_telemetry_frames_dropped_total"]
    slow = RawWatcher(st.api_port, sid)
    fast, coach = _ws(st, sid), _ws(st, sid)
    fast.send(json.dumps({"token": None}))
    coach.send(json.dumps({"token": token}))
    assert _first(coach, "state")["role"] == "coach"
    fast_ticks: list[int] = []
    fast_dropped: list[int] = []
    stop = threading.Event()

    def read_fast():
        while not stop.is_set():
            try:
                msg = json.loads(fast.recv(timeout=0.5))
            except TimeoutError:
                continue
            except Exception:
                return
            if msg["type"] == "telemetry":
                fast_ticks.append(msg["tick"])
            elif msg["type"] == "state":
                fast_dropped.append(msg["telemetry_dropped_total"])

    reader = threading.Thread(target=read_fast, daemon=True)
    reader.start()
    try:
        wait_until(
            lambda: metrics(st)["dmp_coach_api_telemetry_frames_dropped_total"] > dropped0,
            90,
            0.5,
            message="the slow watcher to drop telemetry",
        )
        # the others are not held up: the fast watcher receives new frames, the coach is acked
        n = len(fast_ticks)
        wait_until(lambda: len(fast_ticks) > n + 10, 20, message="the fast watcher to go on receiving")
        coach.send(_gesture(7))
        ack = _first(coach, "gestures")
        assert ack["accepted"] == 1 and ack["seq"] == 7
        # the slow watcher, reading again, is told how many of its frames it lost
        end = time.monotonic() + 60
        reported = None
        while reported is None and time.monotonic() < end:
            msg = json.loads(slow.recv())
            if msg["type"] == "state" and msg["telemetry_dropped"] > 0:
                reported = msg
        assert reported is not None, "no state frame told the slow watcher of its drops"
        assert reported["telemetry_dropped_total"] >= reported["telemetry_dropped"] > 0
    finally:
        stop.set()
        reader.join(timeout=5)
        slow.close()
        for ws in (fast, coach):
            ws.close()


class HeldService:
    """A stand-in coaching service on the fabric (a real zenoh queryable, with the service's
    instance token) that answers ``health`` at once and holds every ``session.create`` (the
    op with the longest timeout, 60 s) until released, then refuses it (409)."""

    def __init__(self, zsession, service_id: str):
        self.held: list = []
        self.lock = threading.Lock()
        self.token = zsession.liveliness().declare_token(keys.alive_service_instance(service_id, str(zsession.zid())))
        self.queryable = zsession.declare_queryable(keys.service_rpc(service_id), self._on_query)

    def _on_query(self, query) -> None:  # zenoh thread: hold, or answer at once
        req = json.loads(query.payload.to_bytes())
        if req["op"] == "session.create":
            with self.lock:
                self.held.append(query)
            return
        if req["op"] == "health":
            reply = {"v": 1, "ok": True, "status": 200, "result": {"status": "ok", "robots_alive": []}}
        else:
            reply = {"v": 1, "ok": False, "status": 404, "error": f"unknown session {req['args'].get('session_id')}"}
        with query:
            query.reply(query.key_expr, json.dumps(reply))

    def release(self):
        with self.lock:
            held, self.held = self.held, []
        for query in held:
            with query:
                query.reply(query.key_expr, json.dumps({"v": 1, "ok": False, "status": 409, "error": "released"}))

    def close(self):
        self.release()
        self.queryable.undeclare()
        self.token.undeclare()


def test_no_request_waits_behind_another(tmp_path):
    with Stack(tmp_path, service=False, api=False, service_id="held") as st:
        fake = HeldService(st.zenoh(), "held")
        try:
            st.start_api()
            n = 50  # more than a thread pool's 40 workers
            results: list = []

            def slow_request():
                results.append(
                    httpx.post(f"{st.api_url}/api/sessions", json={"robot_id": "held"}, timeout=120).status_code
                )

            threads = [threading.Thread(target=slow_request) for _ in range(n)]
            for t in threads:
                t.start()
            wait_until(lambda: len(fake.held) == n, 50, message=f"{n} RPCs held by the service")
            r = httpx.get(f"{st.api_url}/api/sessions/other/role", timeout=30)
            assert r.status_code == 404 and "unknown session" in r.json()["detail"], r.text
            assert results == []  # answered while all 50 were still waiting
            fake.release()
            for t in threads:
                t.join(timeout=30)
            assert results == [409] * n
        finally:
            fake.close()


def test_bench_api_runs_the_deployment_and_reports_each_door():
    """``dmp-coach bench api`` at a small size: every figure is there and consistent (the
    figures themselves are reported, never asserted)."""
    from server.bench.api import api_benchmark

    out = in_own_thread(api_benchmark, watchers=2, rate_hz=50.0, duration_s=1.0, rest_clients=4, rest_count=200)
    ws, rest = out["websocket"], out["rest"]
    assert ws["answers"]["accepted"] + ws["answers"]["dropped"] + ws["answers"]["refused"] == ws["gestures_sent"]
    assert ws["commands_matched"] > 0 and ws["gesture_to_command"]["n"] == ws["commands_matched"]
    assert rest["statuses"] == {"200": 200}
    # the API sent at most one RPC per request (fewer when concurrent requests were joined)
    assert 1 <= rest["rpcs"] <= 200 and rest["requests_per_rpc"] == round(200 / rest["rpcs"], 2)
    assert set(out["targets"]) == {
        "ws_gesture_to_command_p99_below_20ms",
        "rest_at_least_500_per_s",
        "rest_p99_below_50ms",
    }
    assert all(v is not None for v in out["api_rss_mib"].values())
