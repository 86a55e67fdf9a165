"""The ROS graph as rmw_zenoh writes it: topic names, data keys, liveliness tokens, QoS, GIDs.

From rmw_zenoh's ``liveliness_utils.cpp`` and ``docs/design.md`` (Jazzy, Kilted, Rolling):

* data key: ``<domain>/<topic without its leading and trailing '/'>/<dds type>/<type hash>``,
  e.g. ``0/ur/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13e...``;
* node token: ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>``;
* endpoint token: ``@ros2_lv/<domain>/<zid>/<nid>/<eid>/MP|MS/<enclave>/<namespace>/<node>/
  <topic>/<dds type>/<type hash>/<qos>``;

where every ``/`` inside a part is written ``%`` (the root namespace ``/`` and the default
enclave ``/`` become ``%``), ``zid`` is the zenoh session id as zenoh prints it and ``nid``,
``eid`` are decimal ids from one counter per session. An entity's GID is the XXH3-128 of its
token key, its low 64 bits then its high 64 bits, each little-endian. (Rolling adds an optional
``/<buffer backends>`` part to the tokens of ``rosidl::Buffer`` endpoints only; we write none.)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import xxhash

from server.rmw_zenoh.messages import MessageType

__all__ = [
    "Qos",
    "SENSOR_QOS",
    "COMMAND_QOS",
    "LATCHED_QOS",
    "DEFAULT_DEPTH",
    "resolve_topic",
    "data_key",
    "node_token",
    "endpoint_token",
    "gid_of",
    "mangle",
    "demangle",
    "Token",
    "parse_token",
    "ADMIN_SPACE",
    "normalize_namespace",
    "check_node_name",
]

ADMIN_SPACE = "@ros2_lv"
#: rmw_zenoh's default history depth (``qos.cpp``); a depth of 0 asks for it.
DEFAULT_DEPTH = 42
# rmw/types.h enum values, written where a policy differs from rmw_zenoh's default
_BEST_EFFORT, _TRANSIENT_LOCAL, _KEEP_ALL = "2", "1", "2"


@dataclass(frozen=True)
class Qos:
    """The QoS of one endpoint, the policies that matter to rmw_zenoh.

    Deadline, lifespan and liveliness are rmw_zenoh's defaults (infinite, automatic).

    Parameters
    ----------
    reliable : bool
        RELIABLE (zenoh reliable transport) or BEST_EFFORT.
    transient_local : bool
        TRANSIENT_LOCAL (late subscribers get the last ``depth`` samples) or VOLATILE.
    keep_last : bool
        KEEP_LAST ``depth`` or KEEP_ALL.
    depth : int
        History depth; 0 means rmw_zenoh's default, 42.
    """

    reliable: bool = True
    transient_local: bool = False
    keep_last: bool = True
    depth: int = 10

    def __post_init__(self) -> None:
        if not isinstance(self.depth, int) or isinstance(self.depth, bool) or not 0 <= self.depth <= 2**31 - 1:
            raise ValueError(f"QoS depth must be an integer from 0 to 2**31-1, got {self.depth!r}")
        if self.depth == 0:
            object.__setattr__(self, "depth", DEFAULT_DEPTH)

    def token_text(self) -> str:
        """rmw_zenoh's QoS part of a liveliness token (``qos_to_keyexpr``).

        ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:
        <liveliness>,<lease s>,<ns>``, each field empty where it is rmw_zenoh's default
        (reliable, volatile, keep last, depth 42, infinite, automatic): depth 10 is
        ``::,10:,:,:,,``; transient local depth 1 is ``:1:,1:,:,:,,``.
        """
        reliability = "" if self.reliable else _BEST_EFFORT
        durability = _TRANSIENT_LOCAL if self.transient_local else ""
        history = "" if self.keep_last else _KEEP_ALL
        depth = "" if self.depth == DEFAULT_DEPTH else str(self.depth)
        return f"{reliability}:{durability}:{history},{depth}:,:,:,,"


#: ``/joint_states`` as a subscriber: rclcpp's SensorDataQoS (best effort, volatile, keep last
#: 5). A late or lost state is replaced by the next one 2 ms later; zenoh matches it with a
#: reliable publisher (joint_state_broadcaster's default) all the same.
SENSOR_QOS = Qos(reliable=False, transient_local=False, keep_last=True, depth=5)
#: ``~/commands`` to forward_command_controller: rclcpp's default QoS(10), reliable and volatile
#: (zenoh drops rather than blocks on congestion, as rmw_zenoh does for keep last).
COMMAND_QOS = Qos(reliable=True, transient_local=False, keep_last=True, depth=10)
#: ``robot_description``: robot_state_publisher's QoS(1).transient_local(), reliable.
LATCHED_QOS = Qos(reliable=True, transient_local=True, keep_last=True, depth=1)

_TOKEN_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _check_tokens(name: str, what: str) -> None:
    for token in name.strip("/").split("/"):
        if not _TOKEN_RE.fullmatch(token):
            raise ValueError(
                f"{what} {name!r} is not a valid ROS name (tokens of letters, digits and "
                f"'_', not starting with a digit, separated by single '/')"
            )


def normalize_namespace(namespace: str) -> str:
    """``""`` or ``"/"`` -> ``"/"``; ``"ur"`` or ``"/ur/"`` -> ``"/ur"``; invalid -> ValueError."""
    if not isinstance(namespace, str):
        raise ValueError(f"namespace must be a str, got {namespace!r}")
    ns = "/" + namespace.strip("/")
    if ns != "/":
        _check_tokens(ns, "namespace")
    return ns


def check_node_name(node_name: str) -> str:
    """A valid node name, or ValueError."""
    if not isinstance(node_name, str) or not _TOKEN_RE.fullmatch(node_name):
        raise ValueError(f"node name {node_name!r} must be letters, digits and '_', not starting with a digit")
    return node_name


def resolve_topic(topic: str, namespace: str, node_name: str) -> str:
    """The fully qualified name of ``topic`` for a node, as rcl expands it.

    ``"joint_states"`` in ``"/ur"`` -> ``"/ur/joint_states"``; ``"/joint_states"`` stays;
    ``"~/commands"`` for node ``fwd`` in ``"/ns"`` -> ``"/ns/fwd/commands"``. ValueError for a
    name that is not a valid ROS name (substitutions ``{...}`` are not supported).
    """
    if not isinstance(topic, str) or not topic:
        raise ValueError(f"topic must be a non-empty str, got {topic!r}")
    ns = normalize_namespace(namespace)
    check_node_name(node_name)
    if topic == "~" or topic.startswith("~/"):
        base = ns.rstrip("/") + "/" + node_name
        name = base + topic[1:]
    elif topic.startswith("/"):
        name = topic
    else:
        name = ns.rstrip("/") + "/" + topic
    if name.endswith("/") or "//" in name:
        raise ValueError(f"topic {topic!r} is not a valid ROS name (empty token or trailing '/')")
    _check_tokens(name, "topic")
    return name


def mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` as ``%`` (``"/"`` -> ``"%"``, ``""`` -> ``"%"``)."""
    return name.replace("/", "%") if name else "%"


def demangle(chunk: str) -> str:
    """The inverse of :func:`mangle`."""
    return chunk.replace("%", "/")


def _domain(domain: int) -> str:
    if not isinstance(domain, int) or isinstance(domain, bool) or not 0 <= domain <= 232:
        raise ValueError(f"ROS domain id must be an integer from 0 to 232, got {domain!r}")
    return str(domain)


def data_key(domain: int, topic: str, msg_type: MessageType) -> str:
    """The zenoh key of a topic's samples; ``topic`` fully qualified (:func:`resolve_topic`)."""
    name = topic[1:] if topic.startswith("/") else topic
    name = name[:-1] if name.endswith("/") else name
    if not name:
        raise ValueError(f"topic {topic!r} is empty")
    return f"{_domain(domain)}/{name}/{msg_type.dds_name}/{msg_type.type_hash}"


def _enclave(enclave: str) -> str:
    return mangle(enclave if enclave else "/")


def node_token(domain: int, zid: str, node_id: int, enclave: str, namespace: str, node_name: str) -> str:
    """The liveliness key of a node (its id repeated as the entity id)."""
    return (
        f"{ADMIN_SPACE}/{_domain(domain)}/{zid}/{int(node_id)}/{int(node_id)}/NN/{_enclave(enclave)}/"
        f"{mangle(normalize_namespace(namespace))}/{check_node_name(node_name)}"
    )


def endpoint_token(
    domain: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: str,
    enclave: str,
    namespace: str,
    node_name: str,
    topic: str,
    msg_type: MessageType,
    qos: Qos,
) -> str:
    """The liveliness key of a publisher (``kind="MP"``) or subscription (``"MS"``)."""
    if kind not in ("MP", "MS"):
        raise ValueError(f"endpoint kind must be 'MP' or 'MS', got {kind!r}")
    return (
        f"{ADMIN_SPACE}/{_domain(domain)}/{zid}/{int(node_id)}/{int(entity_id)}/{kind}/{_enclave(enclave)}/"
        f"{mangle(normalize_namespace(namespace))}/{check_node_name(node_name)}/{mangle(topic)}/"
        f"{mangle(msg_type.dds_name)}/{mangle(msg_type.type_hash)}/{qos.token_text()}"
    )


def gid_of(token_key: str) -> bytes:
    """The 16-byte GID rmw_zenoh gives the entity of a liveliness key.

    XXH3-128 (seed 0) of the key's bytes, stored as ``low64`` then ``high64`` in the host's
    (little-endian) order: the canonical big-endian digest reversed.
    """
    return xxhash.xxh3_128_digest(token_key.encode("utf-8"))[::-1]


@dataclass(frozen=True)
class Token:
    """A parsed liveliness token (another node's, to find robots and their topics)."""

    domain: int
    zid: str
    node_id: str
    entity_id: str
    kind: str  # NN, MP, MS, SS, SC
    enclave: str
    namespace: str
    node_name: str
    topic: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos_text: str | None = None


def parse_token(key: str) -> Token:
    """A liveliness key of rmw_zenoh's form as a :class:`Token`; ValueError otherwise."""
    parts = str(key).split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or any(not p for p in parts):
        raise ValueError(f"not an rmw_zenoh liveliness token: {key!r}")
    kind = parts[5]
    if kind not in ("NN", "MP", "MS", "SS", "SC"):
        raise ValueError(f"unknown entity kind {kind!r} in token {key!r}")
    try:
        domain = int(parts[1])
    except ValueError:
        raise ValueError(f"domain {parts[1]!r} in token {key!r} is not a number") from None
    common = dict(
        domain=domain,
        zid=parts[2],
        node_id=parts[3],
        entity_id=parts[4],
        kind=kind,
        enclave=demangle(parts[6]),
        namespace=demangle(parts[7]),
        node_name=demangle(parts[8]),
    )
    if kind == "NN":
        return Token(**common)
    if len(parts) < 13:
        raise ValueError(f"endpoint token without topic, type, hash and QoS: {key!r}")
    # parts[13:] (Rolling's buffer backends) are not needed here
    return Token(**common, topic=demangle(parts[9]), dds_type=parts[10], type_hash=parts[11], qos_text=parts[12])
