"""``GET /metrics``: the service's per-session counters and the API's own, in Prometheus text.

Against the real processes: a session's tick counter grows between two scrapes, every metric
family named in the docs is there with its labels, and the text parses as Prometheus
exposition format. With the service stopped, the API still answers, with ``service_up 0``.
"""

from __future__ import annotations

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from tests.support.stack import Stack, wait_until

pytestmark = pytest.mark.integration


def scrape(st) -> dict[str, list]:
    """Family name -> its samples (name, labels, value)."""
    r = httpx.get(f"{st.api_url}/metrics", timeout=10)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/plain")
    return {f.name: f.samples for f in text_string_to_metric_families(r.text)}


def _session_value(families, name, sid, **labels) -> float | None:
    for sample in families.get(name, []):
        if sample.labels.get("session_id") == sid and all(sample.labels.get(k) == v for k, v in labels.items()):
            return sample.value
    return None


def test_tick_counter_grows_between_scrapes(planar3_session):
    st, sid, _, c = planar3_session
    first = _session_value(scrape(st), "dmp_coach_session_ticks", sid)
    assert first is not None and first > 0
    wait_until(
        lambda: _session_value(scrape(st), "dmp_coach_session_ticks", sid) > first,
        30,
        0.2,
        message="the tick counter to grow",
    )


def test_families_and_labels(planar3_session):
    st, sid, _, c = planar3_session
    assert (
        c.post(
            f"/api/sessions/{sid}/gestures", json={"gestures": [{"kind": "point", "o": [1.8, -0.6], "d": [0, 1]}]}
        ).status_code
        == 200
    )
    # the state before the scrape: a counter appears when it first counts and never goes, so every
    # counter of this state is in the scrape after it (in the other order one may appear between)
    state = c.get(f"/api/sessions/{sid}").json()
    f = scrape(st)
    for name in (
        "dmp_coach_session_ticks",
        "dmp_coach_session_late_ticks",
        "dmp_coach_session_gestures_received",
        "dmp_coach_session_lateness_max_seconds",
        "dmp_coach_session_commanding",
    ):
        samples = [s for s in f.get(name, []) if s.labels.get("session_id") == sid]
        assert samples, f"{name} missing"
        assert samples[0].labels["robot_id"] == "r1"
    # every counter the session's state has is on /metrics, under its own name
    for name in state.get("counters") or {}:
        assert _session_value(f, f"dmp_coach_session_{name}", sid) is not None, name
    for kind, per_joint in (state.get("limiter_hits") or {}).items():
        for joint in state["joint_names"][: len(per_joint)]:
            assert _session_value(f, "dmp_coach_session_limiter_hits", sid, joint=joint, kind=kind) is not None
    if "lateness_p99_ms" in state:
        assert _session_value(f, "dmp_coach_session_lateness_p99_seconds", sid) is not None
    assert _session_value(f, "dmp_coach_session_gestures_received", sid) >= 1
    assert f["dmp_coach_service_up"][0].value == 1
    # the service's garbage collections since start-up and their longest pause, per generation
    for name in ("dmp_coach_service_gc_collections", "dmp_coach_service_gc_pause_max_seconds"):
        assert sorted(s.labels["generation"] for s in f[name] if not s.name.endswith("_created")) == ["0", "1", "2"]
    # the API's own
    api = {s.name: s for fam in ("dmp_coach_api_requests", "dmp_coach_api_gestures") for s in f[fam]}
    assert any(
        s.labels == {"method": "POST", "route": "/api/sessions/{sid}/gestures", "status": "200"}
        for s in f["dmp_coach_api_requests"]
    )
    assert any(
        s.labels == {"door": "rest", "outcome": "forwarded"} and s.value >= 1 for s in f["dmp_coach_api_gestures"]
    )
    assert any(s.labels == {"door": "rest"} and s.value >= 1 for s in f["dmp_coach_api_gesture_rpcs"])
    assert api
    for name in (
        "dmp_coach_api_websockets",
        "dmp_coach_api_telemetry_frames_dropped",
        "dmp_coach_api_telemetry_subscriptions",
    ):
        assert name in f, name


def test_refusals_are_counted_by_route_and_status(planar3_session):
    st, sid, _, c = planar3_session
    r = c.post(f"/api/sessions/{sid}/gestures", content=b'{"gestures": [')
    assert r.status_code == 400
    assert any(
        s.labels == {"method": "POST", "route": "/api/sessions/{sid}/gestures", "status": "400"}
        for s in scrape(st)["dmp_coach_api_requests"]
    )


def test_metrics_without_the_service(tmp_path):
    with Stack(tmp_path, service=False) as st:
        f = scrape(st)
        assert f["dmp_coach_service_up"][0].value == 0
        assert "dmp_coach_api_requests" in f
