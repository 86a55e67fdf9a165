"""REST gesture batches of one session that arrive in the same event-loop turn go to the
service as one RPC (``server.api.gateway.GestureCoalescer``), and each request still gets its
own answer: its own count, or its own refusal while the others go through.

The coalescer runs here against the real service of a ``Stack`` (as the API identity), so the
batches are known to arrive in one turn (``asyncio.gather``); the REST route uses the same
object in the API process.
"""

from __future__ import annotations

import asyncio

import pytest

from server.api.gateway import Gateway, GestureCoalescer
from server.api.hub import ApiCounters
from tests.support.stack import in_own_thread, wait_until

pytestmark = pytest.mark.integration


def point(seq: int) -> dict:
    return {"v": 1, "kind": "point", "o": [1.8, -0.6], "d": [0.0, 1.0], "seq": seq}


#: refused by the service (which validates every batch it is given, whoever sent it)
ZERO_DIRECTION = {"v": 1, "kind": "point", "o": [1.8, -0.6], "d": [0.0, 0.0]}


@pytest.fixture(scope="module")
def gateway(planar3_session):
    """The API's gateway to the service, on a zenoh session of its own with the API's identity."""
    gw = Gateway(planar3_session.stack.open_zenoh("api"))
    wait_until(lambda: gw.instances.refresh(), 10, message="the service instance token")
    return gw


def received(st, sid: str) -> int:
    return st.rpc("session.get", {"session_id": sid})["result"]["gestures_received"]


def run(gateway: Gateway, batches: list[tuple[str, str | None, list[dict]]], max_gestures: int = 1000):
    """Submit every batch in one event-loop turn; (replies, RPCs sent)."""
    counters = ApiCounters()
    coalescer = GestureCoalescer(gateway, counters, max_gestures)

    async def main():
        return await asyncio.gather(*(coalescer.submit(sid, token, gestures) for sid, token, gestures in batches))

    replies = in_own_thread(asyncio.run, main())
    return replies, counters.gesture_rpcs["rest"]


def test_batches_of_one_turn_go_as_one_rpc_and_each_gets_its_own_count(planar3_session, gateway):
    st, sid, token, _ = planar3_session
    before = received(st, sid)
    replies, rpcs = run(
        gateway,
        [(sid, token, [point(1)]), (sid, token, [point(2), point(3)]), (sid, token, [point(4), point(5), point(6)])],
    )
    assert [r.ok for r in replies] == [True, True, True], [r.error for r in replies]
    assert [r.result["accepted"] for r in replies] == [1, 2, 3]
    assert rpcs == 1
    assert received(st, sid) == before + 6


def test_a_refused_batch_gets_its_own_refusal_and_the_others_go_through(planar3_session, gateway):
    st, sid, token, _ = planar3_session
    before = received(st, sid)
    replies, rpcs = run(
        gateway, [(sid, token, [point(11)]), (sid, token, [ZERO_DIRECTION]), (sid, token, [point(12), point(13)])]
    )
    assert [r.ok for r in replies] == [True, False, True], [r.error for r in replies]
    assert replies[1].status == 422 and "zero vector" in replies[1].error
    assert [replies[0].result["accepted"], replies[2].result["accepted"]] == [1, 2]
    assert rpcs == 4  # the joined one (refused as a whole), then each batch on its own
    assert received(st, sid) == before + 3


def test_batches_with_another_token_or_session_are_not_joined(planar3_session, gateway):
    st, sid, token, _ = planar3_session
    before = received(st, sid)
    replies, rpcs = run(
        gateway,
        [
            (sid, token, [point(21)]),
            (sid, "not-the-token", [point(22)]),
            ("no-such-session", token, [point(23)]),
            (sid, "not-the-token", [point(24)]),
            (sid, token, [point(25)]),
        ],
    )
    assert [r.ok for r in replies] == [True, False, False, False, True], [r.error for r in replies]
    assert [r.status for r in replies] == [200, 403, 404, 403, 200]
    # one RPC per key: the right token's two, the wrong token's two (one refusal for both:
    # it concerns the token they share, so it is not sent again batch by batch), the unknown session
    assert rpcs == 3
    assert received(st, sid) == before + 2


def test_a_joined_batch_never_exceeds_the_gesture_limit(planar3_session, gateway):
    st, sid, token, _ = planar3_session
    before = received(st, sid)
    replies, rpcs = run(
        gateway,
        [(sid, token, [point(31), point(32)]), (sid, token, [point(33), point(34)]), (sid, token, [point(35)])],
        max_gestures=3,
    )
    assert [r.result["accepted"] for r in replies] == [2, 2, 1]
    assert rpcs == 2  # 2 + 2 > 3: the first leaves alone, the second and third join
    assert received(st, sid) == before + 5
