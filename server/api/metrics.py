"""``GET /metrics``: the service's per-session counters and the API's own, in Prometheus text.

Every scrape asks the service for ``session.list``, ``health`` and ``robots.list`` (three
concurrent RPCs; the last for the ROS 2 robots' links) and
renders them, with the API's ``ApiCounters``, through custom collectors into a registry made
for that scrape: no global registry state is shared between app instances or scrapes.
Fields the service does not (yet) report are left out, never invented.
"""

from __future__ import annotations

import asyncio
import math
import re

from fastapi import APIRouter, Request
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from server.api.hub import ApiCounters

router = APIRouter(tags=["service"])

SESSION_LABELS = ["session_id", "robot_id"]
#: State fields already exported under their own names (not repeated from ``counters``).
_STATE_COUNTERS = {
    "ticks": "Control ticks run",
    "late_ticks": "Control ticks that finished after the next deadline",
    "gestures_received": "Gestures received by the service (every door)",
}


def _name(text: str) -> str:
    return re.sub(r"[^a-zA-Z0-9_]", "_", str(text)).strip("_").lower() or "unnamed"


def _number(value) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


class ServiceCollector:
    """The sessions' and the service's counters from one ``session.list`` / ``health`` answer."""

    def __init__(self, sessions: list | None, health: dict | None):
        self.sessions = [s for s in (sessions or []) if isinstance(s, dict) and "session_id" in s]
        self.health = health if isinstance(health, dict) else None

    def collect(self):
        h = self.health
        up = GaugeMetricFamily("dmp_coach_service_up", "1 if the coaching service answered this scrape")
        up.add_metric([], 1.0 if h is not None else 0.0)
        yield up
        if h is not None:
            n = GaugeMetricFamily("dmp_coach_service_sessions", "Sessions of the service")
            n.add_metric([], float(_number(h.get("sessions")) or 0))
            yield n
            robots = GaugeMetricFamily("dmp_coach_service_robots_alive", "Robots whose liveliness token is up")
            robots.add_metric([], float(len(h.get("robots_alive") or [])))
            yield robots
            if _number(h.get("uptime_s")) is not None:
                uptime = GaugeMetricFamily("dmp_coach_service_uptime_seconds", "Seconds since the service started")
                uptime.add_metric([], _number(h["uptime_s"]))
                yield uptime
            drops = CounterMetricFamily(
                "dmp_coach_service_drops", "Inputs the service dropped, per reason", labels=["reason"]
            )
            for reason, value in sorted((h.get("drops") or {}).items()):
                if _number(value) is not None:
                    drops.add_metric([str(reason)], _number(value))
            yield drops
            yield from self._collector(h.get("gc"))
        yield from self._sessions()

    @staticmethod
    def _collector(gc):
        """The service's garbage collections since start-up and their longest pause, per generation."""
        if not isinstance(gc, dict):
            return
        runs = CounterMetricFamily(
            "dmp_coach_service_gc_collections",
            "Garbage collections in the service since its start-up, per generation",
            labels=["generation"],
        )
        longest = GaugeMetricFamily(
            "dmp_coach_service_gc_pause_max_seconds",
            "The longest garbage collection pause since start-up, per generation",
            labels=["generation"],
        )
        for g, (n, ms) in enumerate(zip(gc.get("collections") or [], gc.get("pause_ms_max") or [])):
            if _number(n) is not None and _number(ms) is not None:
                runs.add_metric([str(g)], _number(n))
                longest.add_metric([str(g)], _number(ms) / 1000.0)
        yield runs
        yield longest

    def _sessions(self):
        families: dict[str, CounterMetricFamily | GaugeMetricFamily] = {}

        def family(kind, name: str, doc: str, extra: tuple = ()):
            if name not in families:
                families[name] = kind(name, doc, labels=SESSION_LABELS + list(extra))
            return families[name]

        for s in self.sessions:
            labels = [str(s.get("session_id")), str(s.get("robot_id"))]
            info = family(GaugeMetricFamily, "dmp_coach_session_commanding", "1 while the session commands its robot")
            info.add_metric(labels, 1.0 if s.get("commanding") else 0.0)
            for field, doc in _STATE_COUNTERS.items():
                if _number(s.get(field)) is not None:
                    family(CounterMetricFamily, f"dmp_coach_session_{field}", doc).add_metric(labels, _number(s[field]))
            counters = s.get("counters") if isinstance(s.get("counters"), dict) else {}
            for name, value in sorted(counters.items()):
                metric = _name(name)
                if metric in _STATE_COUNTERS or _number(value) is None:
                    continue
                family(
                    CounterMetricFamily, f"dmp_coach_session_{metric}", f"Session counter {metric} of the service"
                ).add_metric(labels, _number(value))
            drops = family(
                CounterMetricFamily,
                "dmp_coach_session_drops",
                "Inputs of the session dropped or refused, per reason",
                ("reason",),
            )
            for reason, value in sorted((s.get("drops") or {}).items()):
                if _number(value) is not None:
                    drops.add_metric(labels + [str(reason)], _number(value))
            hits = s.get("limiter_hits")
            if isinstance(hits, dict):
                joints = s.get("joint_names") or []
                fam = family(
                    CounterMetricFamily,
                    "dmp_coach_session_limiter_hits",
                    "Commands the limiter changed, per joint and bound",
                    ("joint", "kind"),
                )
                for kind, per_joint in sorted(hits.items()):
                    if not isinstance(per_joint, list):
                        continue
                    for j, value in enumerate(per_joint):
                        if _number(value) is not None:
                            joint = str(joints[j]) if j < len(joints) else str(j)
                            fam.add_metric(labels + [joint, str(kind)], _number(value))
            for field, name, doc in (
                ("max_lateness_ms", "dmp_coach_session_lateness_max_seconds", "Worst tick lateness"),
                ("lateness_p99_ms", "dmp_coach_session_lateness_p99_seconds", "99th percentile of tick lateness"),
            ):
                if _number(s.get(field)) is not None:
                    family(GaugeMetricFamily, name, doc).add_metric(labels, _number(s[field]) / 1000.0)
            if _number(s.get("gesture_rate_hz")) is not None:
                family(
                    GaugeMetricFamily, "dmp_coach_session_gesture_rate_hz", "Rate of gestures received, per second"
                ).add_metric(labels, _number(s["gesture_rate_hz"]))
        yield from families.values()


class RobotLinkCollector:
    """The links of the driven (ROS 2) robots from one ``robots.list`` answer (docs/ros2.md)."""

    def __init__(self, robots: list | None):
        self.links = [
            (str(r.get("robot_id")), r["link"])
            for r in (robots or [])
            if isinstance(r, dict) and isinstance(r.get("link"), dict)
        ]

    def collect(self):
        labels = ["robot_id", "kind", "namespace"]
        rate = GaugeMetricFamily(
            "dmp_coach_robot_link_state_rate_hz", "Joint states per second the driver receives", labels=labels
        )
        age = GaugeMetricFamily(
            "dmp_coach_robot_link_state_age_seconds", "Seconds since the last valid joint state", labels=labels
        )
        states = CounterMetricFamily("dmp_coach_robot_link_states", "Valid joint states received", labels=labels)
        sent = CounterMetricFamily(
            "dmp_coach_robot_link_commands_sent", "Commands published to the robot", labels=labels
        )
        dropped = CounterMetricFamily(
            "dmp_coach_robot_link_dropped", "Messages the driver dropped, per cause", labels=labels + ["cause"]
        )
        for rid, link in self.links:
            lab = [rid, str(link.get("kind")), str(link.get("namespace") or "/")]
            for fam, field in (
                (rate, "state_rate_hz"),
                (age, "state_age_s"),
                (states, "states"),
                (sent, "commands_sent"),
            ):
                if _number(link.get(field)) is not None:
                    fam.add_metric(lab, _number(link[field]))
            for cause, value in sorted((link.get("dropped") or {}).items()):
                if _number(value) is not None:
                    dropped.add_metric(lab + [str(cause)], _number(value))
        yield from (rate, age, states, sent, dropped)


class ApiCollector:
    """The API's own counters."""

    def __init__(self, counters: ApiCounters, channels: int, read_timeouts: dict | None = None):
        self.c = counters
        self.channels = channels
        self.read_timeouts = read_timeouts or {}

    def collect(self):
        """The metric families of the API's own counters (prometheus_client's collector protocol)."""
        yield from self._requests()
        yield from self._websockets()
        yield from self._telemetry()
        yield from self._gestures()

    def _requests(self):
        """HTTP requests answered, per method, route and status; those closed for a slow read (408)."""
        req = CounterMetricFamily(
            "dmp_coach_api_requests",
            "HTTP requests answered (status 499: the client went away before the answer)",
            labels=["method", "route", "status"],
        )
        for (method, route, status), n in sorted(self.c.requests.items()):
            req.add_metric([method, route, str(status)], n)
        yield req
        slow = CounterMetricFamily(
            "dmp_coach_api_read_timeouts",
            "Requests answered 408 and closed because their headers or body did not arrive in time",
            labels=["phase"],
        )
        for phase in ("headers", "body"):
            slow.add_metric([phase], self.read_timeouts.get(phase, 0))
        yield slow

    def _websockets(self):
        """WebSockets open and accepted, per role."""
        c = self.c
        open_ = GaugeMetricFamily("dmp_coach_api_websockets", "WebSockets open, per role", labels=["role"])
        opened = CounterMetricFamily(
            "dmp_coach_api_websockets_opened", "WebSockets accepted, per role", labels=["role"]
        )
        for role in ("coach", "watcher"):
            open_.add_metric([role], c.sockets_open[role])
            opened.add_metric([role], c.sockets_opened[role])
        yield open_
        yield opened

    def _telemetry(self):
        """The telemetry subscriptions, the frames sent to WebSockets and those dropped."""
        c = self.c
        subs = GaugeMetricFamily(
            "dmp_coach_api_telemetry_subscriptions",
            "Sessions with WebSockets, each one zenoh subscriber and one state poll",
        )
        subs.add_metric([], self.channels)
        yield subs
        sent = CounterMetricFamily("dmp_coach_api_telemetry_frames_sent", "Telemetry frames sent to WebSockets")
        sent.add_metric([], c.telemetry_sent)
        yield sent
        dropped = CounterMetricFamily(
            "dmp_coach_api_telemetry_frames_dropped", "Telemetry frames a slow WebSocket dropped (its own oldest)"
        )
        dropped.add_metric([], c.telemetry_dropped)
        yield dropped

    def _gestures(self):
        """Gestures per door and outcome; gesture RPCs per door."""
        c = self.c
        g = CounterMetricFamily(
            "dmp_coach_api_gestures",
            "Gestures per door and outcome: forwarded (accepted by the service), refused "
            "(answered with an error), dropped (superseded in a full batch, answered); "
            "released_at_close: the API's release for a coach socket that closed while "
            "its gesture held",
            labels=["door", "outcome"],
        )
        for door, outcomes in (
            ("rest", ("forwarded", "refused", "dropped")),
            ("ws", ("forwarded", "refused", "dropped", "released_at_close")),
        ):
            for outcome in outcomes:
                g.add_metric([door, outcome], c.gestures[door, outcome])
        yield g
        rpcs = CounterMetricFamily(
            "dmp_coach_api_gesture_rpcs",
            "Gesture RPCs sent per door: one per batch of a WebSocket, one per REST "
            "batches of a session joined in one event-loop turn",
            labels=["door"],
        )
        for door in ("rest", "ws"):
            rpcs.add_metric([door], c.gesture_rpcs[door])
        yield rpcs


@router.get(
    "/metrics",
    include_in_schema=True,
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST: {}}, "description": "Prometheus text format"}},
)
async def metrics(request: Request) -> Response:
    """Every counter of the service, per session, and the API's own, in Prometheus text format."""
    app = request.app
    gw = app.state.gateway
    sessions, health, robots = await asyncio.gather(
        gw.call("session.list", timeout=2.0), gw.call("health", timeout=2.0), gw.call("robots.list", timeout=2.0)
    )
    registry = CollectorRegistry(auto_describe=False)
    registry.register(ServiceCollector(sessions.result if sessions.ok else None, health.result if health.ok else None))
    registry.register(RobotLinkCollector(robots.result if robots.ok else None))
    registry.register(
        ApiCollector(app.state.counters, len(app.state.hub.channels), getattr(app.state, "read_timeouts", None))
    )
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
