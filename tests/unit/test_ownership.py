"""The ownership decision of a fleet of services (server/service/ownership.py, docs/fleet.md)."""

from __future__ import annotations

from collections import Counter

from hypothesis import given, settings
from hypothesis import strategies as st

from server.service.ownership import TAKEOVER_GRACE_S, chosen_service, review

NOW = 100.0


def test_a_held_session_is_kept_while_the_store_names_this_service_with_its_fence():
    r = review("a", {"s-1": 3}, {"s-1": ("a", 3)}, {"b"}, {}, NOW)
    assert r.give_up == [] and r.claim == []


def test_a_held_session_another_service_claimed_is_given_up():
    for stored in (("b", 4), ("a", 4)):  # a newer fence, even under this service's own name
        assert review("a", {"s-1": 3}, {"s-1": stored}, {"b"}, {}, NOW).give_up == ["s-1"]
    assert review("a", {"s-1": 3}, {}, {"b"}, {}, NOW).give_up == ["s-1"]  # deleted


def test_sessions_of_a_live_peer_are_left_alone():
    assert review("a", {}, {"s-1": ("b", 2)}, {"b"}, {}, NOW).claim == []


def test_unowned_and_own_former_sessions_are_claimed_at_once_with_the_fence_seen():
    r = review("a", {}, {"s-1": (None, 0), "s-2": ("a", 5)}, {"b"}, {}, NOW)
    assert r.claim == [("s-1", 0), ("s-2", 5)]


def test_an_orphan_goes_to_the_chosen_survivor_at_once_and_to_any_after_the_grace():
    sessions = {f"s-{i}": ("dead", 1) for i in range(40)}
    alive = {"a", "b", "c"}
    just_gone = {"dead": NOW}
    claimed = Counter()
    for me in sorted(alive):
        r = review(me, {}, sessions, alive - {me}, just_gone, NOW)
        for sid, fence in r.claim:
            assert fence == 1 and chosen_service(sid, alive) == me
            claimed[sid] += 1
    assert set(claimed) == set(sessions) and set(claimed.values()) == {1}  # each by exactly one
    late = review("a", {}, sessions, {"b", "c"}, just_gone, NOW + TAKEOVER_GRACE_S)
    assert {sid for sid, _ in late.claim} == set(sessions)  # the chosen one may be gone too


def test_the_rendezvous_rule_spreads_orphans_over_the_survivors():
    picks = Counter(chosen_service(f"s-{i}", ["a", "b"]) for i in range(200))
    assert min(picks.values()) > 60, picks


def test_stored_sessions_that_cannot_be_restored_are_skipped():
    assert review("a", {}, {"s-1": (None, 0)}, set(), {}, NOW, skip={"s-1"}).claim == []


@settings(max_examples=200, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from([f"s-{i}" for i in range(6)]),
        st.tuples(st.sampled_from([None, "a", "b", "c"]), st.integers(0, 5)),
    ),
    st.sets(st.sampled_from(["a", "b", "c"])),
)
def test_live_services_never_both_claim_a_session_at_once_before_the_grace(ownerships, alive):
    """With everybody seeing the same tokens, a session owned by a gone service is claimed by
    exactly one live service before the grace ends (the store's compare-and-set decides the
    others: unowned ones, which every service may try)."""
    gone = {"a", "b", "c"} - alive
    for sid, (owner, _) in ownerships.items():
        if owner not in gone:
            continue
        claimers = [
            me
            for me in alive
            if (sid, ownerships[sid][1])
            in review(me, {}, ownerships, alive - {me}, dict.fromkeys(gone, NOW), NOW).claim
        ]
        assert len(claimers) == (1 if alive else 0), (sid, claimers)
