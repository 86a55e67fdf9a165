"""The API's HTTP doors time out: slow-loris sockets against the real API process (uvicorn).

The API runs with 1 s deadlines for a request's headers and for its body
(``DMP_COACH_API_HEADER_TIMEOUT_S`` / ``..._BODY_TIMEOUT_S``). A few sockets trickle their
headers or body one byte at a time, or send nothing: each is answered 408 and closed while it
is still trickling (each trickle is bounded, so the test ends by itself). A client that goes away
before its answer is counted with status 499 in /metrics, never as a 500.
"""

from __future__ import annotations

import socket
import threading
import time

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from tests.support.stack import Stack, wait_until

pytestmark = pytest.mark.integration

#: Bytes a slow client trickles at most (one per TRICKLE_S): far more time than the 1 s deadline.
TRICKLE_BYTES = 200
TRICKLE_S = 0.05
CONNECTIONS = 4


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    st = Stack(tmp_path_factory.mktemp("timeouts"), api=False)
    st.env.update({"DMP_COACH_API_HEADER_TIMEOUT_S": "1", "DMP_COACH_API_BODY_TIMEOUT_S": "1"})
    with st:
        st.start_api()
        yield st


def _connect(st) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", st.api_port), timeout=30)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def _trickle(s: socket.socket, head: bytes, filler: bytes) -> tuple[bytes, int]:
    """Send ``head``, then ``filler`` one byte at a time until the server answers or closes;
    returns (what the server sent, filler bytes sent before it did)."""
    s.sendall(head)
    s.settimeout(TRICKLE_S)
    answer, sent = b"", 0
    for i in range(TRICKLE_BYTES):
        try:
            chunk = s.recv(65536)
        except socket.timeout:
            chunk = None
        if chunk is not None:  # an answer, or b"" once closed
            answer += chunk
            break
        try:
            s.send(filler[i % len(filler) : i % len(filler) + 1])
            sent += 1
        except OSError:  # closed under us
            break
    s.settimeout(10)
    try:
        while chunk := s.recv(65536):
            answer += chunk
    except OSError:
        pass
    return answer, sent


def _closed_with_408(answer: bytes, sent: int, what: str) -> None:
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert f"request {what} not received".encode() in answer
    assert sent < TRICKLE_BYTES, "the server waited for the whole trickle"


def _scrape(st) -> list:
    r = httpx.get(f"{st.api_url}/metrics", timeout=10)
    assert r.status_code == 200
    return [s for f in text_string_to_metric_families(r.text) for s in f.samples]


def _value(samples, name: str, **labels) -> float:
    return sum(s.value for s in samples if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()))


def test_slow_headers_are_answered_408_and_closed(api):
    before = _value(_scrape(api), "dmp_coach_api_read_timeouts_total", phase="headers")
    results: list = [None] * CONNECTIONS

    def one(i: int) -> None:
        with _connect(api) as s:
            results[i] = _trickle(s, b"POST /api/sessions HTTP/1.1\r\nHost: x\r\nX-Slow: ", b"abcdefgh")

    threads = [threading.Thread(target=one, args=(i,)) for i in range(CONNECTIONS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    for answer, sent in results:
        _closed_with_408(answer, sent, "headers")
    after = _value(_scrape(api), "dmp_coach_api_read_timeouts_total", phase="headers")
    assert after - before >= CONNECTIONS


def test_a_silent_connection_and_a_slow_second_request_are_closed(api):
    with _connect(api) as s:  # connects and sends nothing
        s.settimeout(30)
        answer = s.recv(65536)
        assert answer.startswith(b"HTTP/1.1 408"), answer
    with _connect(api) as s:  # one quick request, then the next one trickles on the kept-alive connection
        s.sendall(b"GET /openapi.json HTTP/1.1\r\nHost: x\r\n\r\n")
        s.settimeout(30)
        first = b""
        while b"\r\n\r\n" not in first:
            first += s.recv(65536)
        assert first.startswith(b"HTTP/1.1 200"), first[:200]
        time.sleep(0.2)  # let the rest of the first answer arrive before the trickle reads
        try:
            s.settimeout(0.5)
            s.recv(65536)
        except socket.timeout:
            pass
        answer, sent = _trickle(s, b"GET /openapi.json HTTP/1.1\r\n", b"X-Slow: abcdef\r\n")
        _closed_with_408(answer, sent, "headers")


def test_a_slow_body_is_answered_408_and_counted_on_its_route(api):
    with _connect(api) as s:
        answer, sent = _trickle(
            s,
            b"POST /api/sessions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: 1000\r\n\r\n{",
            b"      ",
        )
    _closed_with_408(answer, sent, "body")
    samples = _scrape(api)
    assert _value(samples, "dmp_coach_api_read_timeouts_total", phase="body") >= 1
    assert _value(samples, "dmp_coach_api_requests_total", route="/api/sessions", status="408") >= 1


def test_an_abandoned_request_is_counted_as_499_not_500(api):
    before = _value(_scrape(api), "dmp_coach_api_requests_total", route="/api/sessions", status="499")
    for _ in range(3):
        with _connect(api) as s:  # half a body, then the client goes away
            s.sendall(b'POST /api/sessions HTTP/1.1\r\nHost: x\r\nContent-Length: 100\r\n\r\n{"robot_id"')
    wait_until(
        lambda: _value(_scrape(api), "dmp_coach_api_requests_total", route="/api/sessions", status="499") >= before + 3,
        30,
        message="three requests counted as 499",
    )
    assert _value(_scrape(api), "dmp_coach_api_requests_total", status="500") == 0
    # the doors still answer normally
    assert httpx.get(f"{api.api_url}/api/config", timeout=10).status_code == 200


def test_openapi_declares_the_coach_token_on_the_routes_that_change_a_session(api):
    """/docs gets "Authorize": a bearer scheme, required by every route that takes the token."""
    doc = httpx.get(f"{api.api_url}/openapi.json", timeout=120).json()  # built at the first request
    assert doc["components"]["securitySchemes"]["coachToken"] == {
        **doc["components"]["securitySchemes"]["coachToken"],
        "type": "http",
        "scheme": "bearer",
    }
    secured = {(m, p) for p, ops in doc["paths"].items() for m, op in ops.items() if op.get("security")}
    for m, p in [
        ("post", "/api/sessions/{sid}/gestures"),
        ("post", "/api/sessions/{sid}/coaching/{action}"),
        ("post", "/api/sessions/{sid}/undo"),
        ("delete", "/api/sessions/{sid}"),
    ]:
        assert (m, p) in secured, (m, p)
    assert ("post", "/api/sessions") not in secured and ("get", "/api/sessions/{sid}") not in secured
