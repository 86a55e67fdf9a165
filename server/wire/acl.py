"""The router's access control list: what each identity may do on the fabric (docs/security.md).

``access_control(usernames)`` is the value of zenoh's ``access_control`` configuration
(``default_permission: "deny"``; ``rules``, ``subjects`` and ``policies`` as in zenoh's
DEFAULT_CONFIG.json5) for the identities of ``server.wire.credentials``. The router applies it
to every message crossing it: *ingress* is what a session sends to the router, *egress* what
the router forwards to a session. Whatever no rule allows is dropped by the router.

========== ===========================================================================
identity   may
========== ===========================================================================
service    everything under ``coach/**``: put commands and telemetry, answer the RPC and
           session queryables, query robot infos, declare its liveliness tokens
api        query ``coach/service/*/rpc`` and ``coach/session/*/rpc`` (and receive the replies), subscribe to
           telemetry, watch the services' liveliness tokens
robot      put ``coach/robot/*/state``, subscribe to ``coach/robot/*/command``, answer
           ``coach/robot/*/info``, declare ``coach/alive/robot/*``, watch the services'
           liveliness tokens
coach      put ``coach/robot/*/gesture``; subscribe to states, commands and telemetry
observer   subscribe to states, commands and telemetry (read only)
========== ===========================================================================

Nobody but the service may put on command keys or declare a queryable on the RPC or session
keys, so an RPC query (which carries a coach token) reaches only the service.
"""

from __future__ import annotations

from server.wire.keys import PREFIX

_ROBOT = f"{PREFIX}/robot/*"
STATES = f"{_ROBOT}/state"
COMMANDS = f"{_ROBOT}/command"
GESTURES = f"{_ROBOT}/gesture"
TELEMETRY = f"{_ROBOT}/telemetry"
INFOS = f"{_ROBOT}/info"
RPCS = f"{PREFIX}/service/*/rpc"
SESSION_RPCS = f"{PREFIX}/session/*/rpc"
ALIVE_ROBOTS = f"{PREFIX}/alive/robot/*"
ALIVE_SERVICES = f"{PREFIX}/alive/service/**"
EVERYTHING = f"{PREFIX}/**"

ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]
IN, OUT, BOTH = ["ingress"], ["egress"], ["ingress", "egress"]


def _rule(rule_id: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}


def _publish(rule_id: str, keys: list[str]) -> list[dict]:
    """Put on ``keys``: the samples go in; the subscribers' declarations come out, because a
    publisher sends only what someone subscribes to."""
    return [_rule(rule_id, ["put"], IN, keys), _rule(f"{rule_id}_subscribers", ["declare_subscriber"], OUT, keys)]


def _watch(prefix: str, keys: list[str]) -> list[dict]:
    """Subscribe to ``keys``: the declaration goes in, the samples come out."""
    return [
        _rule(f"{prefix}_subscribe", ["declare_subscriber"], IN, keys),
        _rule(f"{prefix}_receive", ["put", "delete"], OUT, keys),
    ]


def _watch_services(prefix: str) -> list[dict]:
    """Follow the services' liveliness tokens (which service instances are up)."""
    return [
        _rule(f"{prefix}_alive_services", ["declare_liveliness_subscriber", "liveliness_query"], IN, [ALIVE_SERVICES]),
        _rule(f"{prefix}_alive_services_seen", ["liveliness_token", "reply"], OUT, [ALIVE_SERVICES]),
    ]


RULES: dict[str, list[dict]] = {
    "service": [_rule("service_all", ALL_MESSAGES, BOTH, [EVERYTHING])],
    "api": [
        _rule("api_query_rpc", ["query"], IN, [RPCS, SESSION_RPCS]),
        _rule("api_rpc_replies", ["reply"], OUT, [RPCS, SESSION_RPCS]),
        *_watch("api", [TELEMETRY]),
        *_watch_services("api"),
    ],
    "robot": [
        *_publish("robot_put_state", [STATES]),
        *_watch("robot_commands", [COMMANDS]),
        _rule("robot_info_queryable", ["declare_queryable", "reply"], IN, [INFOS]),
        _rule("robot_info_queries", ["query"], OUT, [INFOS]),
        _rule("robot_alive", ["liveliness_token"], IN, [ALIVE_ROBOTS]),
        _rule("robot_alive_check", ["liveliness_query"], IN, [ALIVE_ROBOTS]),
        _rule("robot_alive_seen", ["reply"], OUT, [ALIVE_ROBOTS]),
        *_watch_services("robot"),
    ],
    "coach": [
        *_publish("coach_put_gesture", [GESTURES]),
        *_watch("coach", [STATES, COMMANDS, TELEMETRY]),
    ],
    "observer": _watch("observer", [STATES, COMMANDS, TELEMETRY]),
}


def access_control(usernames: dict[str, str]) -> dict:
    """zenoh's ``access_control`` config for ``usernames`` (identity -> zenoh user name).

    Identities without a user name get no policy (and so no rights); unknown identities are an
    error.
    """
    unknown = set(usernames) - set(RULES)
    if unknown:
        raise ValueError(f"no access rules for identities {sorted(unknown)}")
    rules, subjects, policies = [], [], []
    for identity, identity_rules in RULES.items():
        user = usernames.get(identity)
        if not user:
            continue
        rules += identity_rules
        subjects.append({"id": identity, "usernames": [user]})
        policies.append({"id": identity, "rules": [r["id"] for r in identity_rules], "subjects": [identity]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
