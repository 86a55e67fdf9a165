"""A ROS 2 node on rmw_zenoh's wire, in Python on a zenoh session: no ROS 2 installed.

A :class:`Ros2Node` declares its node token; each :meth:`Ros2Node.publisher` and
:meth:`Ros2Node.subscription` its endpoint token (``server.rmw_zenoh.graph``), so ``ros2 node
list`` / ``ros2 topic list`` on an rmw_zenoh machine show them, and rmw_zenoh's nodes exchange
samples with them on the exact data key (name, type and type hash must all match).

What rmw_zenoh does and this module copies (``rmw_publisher_data.cpp``,
``rmw_subscription_data.cpp``):

* every sample carries the 33-byte attachment (``server.rmw_zenoh.attachment``): the
  publisher's sequence number from 1, the source timestamp, its GID; a received sample
  without a valid one is counted and reported to the callback with an error, as rmw_zenoh
  drops it;
* congestion control DROP, except BLOCK for reliable keep-all; zenoh reliability follows QoS;
* **transient local**: the publisher is a zenoh-ext ``AdvancedPublisher`` with a cache of
  ``depth`` samples and publisher detection (plus sporadic heartbeats every 0.5 s for sample
  miss detection when reliable); the subscription is an ``AdvancedSubscriber`` that queries
  the history of every matching publisher, also of one that appears later
  (``detect_late_publishers``), with heartbeat recovery when reliable. Volatile endpoints are
  plain zenoh publishers and subscribers, which rmw_zenoh's advanced ones match.

**Timestamping.** zenoh-ext orders an AdvancedPublisher's cache by sequence numbers when it
has sample miss detection (reliable transient local, as rmw_zenoh sets it) and by timestamps
otherwise (best-effort transient local): that one needs zenoh timestamping on in the session's
config, which zenoh checks ("the 'timestamping' setting must be enabled"; a
:class:`Ros2NodeError` here). rmw_zenoh's default session config turns it on for every mode
(``timestamping: { enabled: { router: true, peer: true, client: true } }``), and so should a
session that publishes transient local: :func:`enable_timestamping` adds it to a
``zenoh.Config``. Subscribing, and volatile publishing, need nothing.

Ids: node and entity ids come from one counter per zenoh session from 0, as rmw_zenoh's
context counter (a node takes one id, each of its endpoints the next ones).

Threads: ``on_sample(payload, attachment, error)`` runs in zenoh's callback thread; it must
be quick and must not call zenoh (hand the sample to your own thread). An exception it raises
is logged and counted, never propagated into zenoh.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable

import zenoh
import zenoh.ext as zext

from server.rmw_zenoh.attachment import Attachment, AttachmentError, decode_attachment, encode_attachment
from server.rmw_zenoh.graph import (
    Qos,
    normalize_namespace,
    check_node_name,
    data_key,
    endpoint_token,
    gid_of,
    node_token,
    resolve_topic,
)
from server.rmw_zenoh.messages import MessageType

__all__ = [
    "Ros2Node",
    "Ros2Publisher",
    "Ros2Subscription",
    "Ros2NodeError",
    "enable_timestamping",
    "OnSample",
    "HEARTBEAT_PERIOD_S",
]

log = logging.getLogger(__name__)

#: rmw_zenoh's SAMPLE_MISS_DETECTION_HEARTBEAT_PERIOD (500 ms), reliable transient-local publishers.
HEARTBEAT_PERIOD_S = 0.5

OnSample = Callable[[bytes, "Attachment | None", "str | None"], None]

_counters: dict[str, itertools.count] = {}
_counters_lock = threading.Lock()


class Ros2NodeError(RuntimeError):
    """A node, publisher or subscription could not be declared (one-line reason)."""


def enable_timestamping(config: zenoh.Config) -> zenoh.Config:
    """Turn zenoh timestamping on in ``config`` (needed to publish transient local); returns it."""
    config.insert_json5("timestamping/enabled", "true")
    return config


def _next_id(zid: str) -> int:
    with _counters_lock:
        counter = _counters.setdefault(zid, itertools.count())
        return next(counter)


def undeclare(*entities) -> None:
    """Undeclare each zenoh entity (or close a ROS 2 endpoint), skipping None; errors only logged."""
    for entity in entities:
        if entity is None:
            continue
        try:
            (entity.undeclare if hasattr(entity, "undeclare") else entity.close)()
        except Exception as error:  # the session may be closed already: nothing left to undo
            log.debug("undeclare %r: %s", entity, error)


class Ros2Publisher:
    """One ROS 2 publisher: :meth:`put` a CDR payload with rmw_zenoh's attachment."""

    def __init__(self, session: zenoh.Session, key: str, token_key: str, qos: Qos):
        self.key = key
        self.token_key = token_key
        self.qos = qos
        self.gid = gid_of(token_key)
        self._lock = threading.Lock()
        self._sequence_number = 0
        self._closed = False
        reliability = zenoh.Reliability.RELIABLE if qos.reliable else zenoh.Reliability.BEST_EFFORT
        congestion = (
            zenoh.CongestionControl.BLOCK if qos.reliable and not qos.keep_last else zenoh.CongestionControl.DROP
        )
        try:
            if qos.transient_local:
                miss = (
                    zext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=HEARTBEAT_PERIOD_S)
                    if qos.reliable
                    else None
                )
                self._publisher = zext.declare_advanced_publisher(
                    session,
                    key,
                    reliability=reliability,
                    congestion_control=congestion,
                    cache=zext.CacheConfig(qos.depth),
                    publisher_detection=True,
                    sample_miss_detection=miss,
                )
            else:
                self._publisher = session.declare_publisher(key, reliability=reliability, congestion_control=congestion)
        except zenoh.ZError as error:
            if "timestamping" in str(error):
                raise Ros2NodeError(
                    f"transient-local publisher on {key} needs zenoh timestamping on in the "
                    "session's config (server.rmw_zenoh.node.enable_timestamping)"
                ) from None
            raise Ros2NodeError(f"cannot declare a publisher on {key}: {error}") from None
        try:
            self._token = session.liveliness().declare_token(token_key)
        except zenoh.ZError as error:
            undeclare(self._publisher)
            raise Ros2NodeError(f"cannot declare the liveliness token {token_key}: {error}") from None

    @property
    def matched(self) -> bool | None:
        """Whether some subscriber matches the data key now (None for transient local: zenoh-ext's
        AdvancedPublisher does not say)."""
        if self._closed or self.qos.transient_local:
            return None
        try:
            status = self._publisher.matching_status  # a MatchingStatus (the stub says bool)
            return bool(getattr(status, "matching", status))
        except Exception:  # the session went away
            return None

    @property
    def sequence_number(self) -> int:
        """The sequence number of the last sample put (0 before the first)."""
        return self._sequence_number

    def put(self, payload: bytes) -> int:
        """Publish one CDR payload (bytes-like); returns its sequence number (from 1), 0 once closed."""
        if type(payload) is not bytes:
            payload = bytes(payload)  # zenoh takes bytes, not a memoryview
        with self._lock:
            if self._closed:
                return 0
            self._sequence_number += 1
            seq = self._sequence_number
            attachment = encode_attachment(Attachment(seq, time.time_ns(), self.gid))
            self._publisher.put(payload, attachment=attachment)
        return seq

    def close(self) -> None:
        """Undeclare the token and the publisher (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        undeclare(self._token, self._publisher)


class Ros2Subscription:
    """One ROS 2 subscription: ``on_sample(payload, attachment, error)`` per sample.

    ``error`` is None for a sample with a valid attachment; otherwise ``attachment`` is None and
    ``error`` says why (no attachment, or a malformed one), and the sample is counted in
    ``dropped``: rmw_zenoh itself would drop it, the callback decides.

    With ``other_type_hashes`` (volatile only) the subscriber takes the topic's samples of every
    type and hash, and one of another type or hash comes to ``on_sample`` as ``(None, None,
    "type hash ...")``: a ROS 2 peer of another distribution or message definition is reported
    instead of unheard. One subscriber does it, so each sample is delivered once.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        token_key: str,
        qos: Qos,
        on_sample: OnSample,
        other_type_hashes: bool = False,
    ):
        if not callable(on_sample):
            raise ValueError(f"on_sample must be callable, got {on_sample!r}")
        self.key = key
        self.token_key = token_key
        self.qos = qos
        self.gid = gid_of(token_key)
        self.received = 0
        self.dropped = 0
        self.callback_errors = 0
        self._on_sample = on_sample
        self._closed = False
        if other_type_hashes and qos.transient_local:
            raise ValueError("other_type_hashes is for volatile subscriptions")
        self._any_type = other_type_hashes
        try:
            if other_type_hashes:  # <domain>/<topic>/<type>/<hash>: any type and hash of the topic
                self._subscriber = session.declare_subscriber(key.rsplit("/", 2)[0] + "/*/*", self._handle)
            elif qos.transient_local:
                recovery = zext.RecoveryConfig(periodic_queries=None, heartbeat=True) if qos.reliable else None
                history = zext.HistoryConfig(detect_late_publishers=True, max_samples=qos.depth)
                self._subscriber = zext.declare_advanced_subscriber(
                    session, key, self._handle, history=history, recovery=recovery, subscriber_detection=True
                )
            else:
                self._subscriber = session.declare_subscriber(key, self._handle)
            self._token = session.liveliness().declare_token(token_key)
        except zenoh.ZError as error:
            undeclare(getattr(self, "_subscriber", None))
            raise Ros2NodeError(f"cannot declare a subscription on {key}: {error}") from None

    def _handle(self, sample: zenoh.Sample) -> None:
        if self._closed or sample.kind != zenoh.SampleKind.PUT:
            return
        self.received += 1
        payload, attachment, error = self._checked(sample)
        if error is not None:
            self.dropped += 1
        try:
            self._on_sample(payload, attachment, error)
        except Exception:  # never into zenoh's thread; the first one is logged in full
            self.callback_errors += 1
            if self.callback_errors == 1:
                log.exception("on_sample of the subscription on %s raised (counted from now on)", self.key)

    def _checked(self, sample: zenoh.Sample) -> tuple[bytes | None, Attachment | None, str | None]:
        """``(payload, attachment, None)`` for a sample rmw_zenoh would take, else ``error`` says why."""
        if self._any_type and (key := str(sample.key_expr)) != self.key:
            topic = key.split("/", 1)[-1].rsplit("/", 2)[0]
            return (
                None,
                None,
                f"type hash {key.rsplit('/', 1)[-1][:80]} on /{topic[:80]}, expected "
                f"{self.key.rsplit('/', 1)[-1]} (another ROS 2 distribution or message definition?)",
            )
        payload, raw = sample.payload.to_bytes(), sample.attachment
        if raw is None:
            return payload, None, "sample without attachment (rmw_zenoh drops these)"
        try:
            return payload, decode_attachment(raw.to_bytes()), None
        except AttachmentError as exc:
            return payload, None, str(exc)

    def close(self) -> None:
        """Undeclare the token and the subscriber (idempotent)."""
        if self._closed:
            return
        self._closed = True
        undeclare(self._token, self._subscriber)


class Ros2Node:
    """A ROS 2 node on a zenoh session (the caller opens and closes the session).

    Parameters
    ----------
    session : zenoh.Session
        An open session; with timestamping on to publish transient local (:func:`enable_timestamping`).
    name : str
        The node's name (letters, digits, ``_``).
    namespace : str
        ``""`` or ``"/"`` for the root namespace, ``"/ur"`` (a missing leading ``/`` is added).
    domain : int
        ROS_DOMAIN_ID, 0 to 232.
    enclave : str
        The SROS enclave, ``""`` for the default ``/``.
    """

    def __init__(self, session: "zenoh.Session", name: str, namespace: str = "", domain: int = 0, enclave: str = ""):
        self.name = check_node_name(name)
        self.namespace = normalize_namespace(namespace)
        self.domain = domain
        self.enclave = enclave or "/"
        self.zid = str(session.zid())
        self.node_id = _next_id(self.zid)
        self.token_key = node_token(domain, self.zid, self.node_id, self.enclave, self.namespace, self.name)
        self._session = session
        self._lock = threading.Lock()
        self._entities: list[Ros2Publisher | Ros2Subscription] = []
        self._closed = False
        try:
            self._token = session.liveliness().declare_token(self.token_key)
        except zenoh.ZError as error:
            raise Ros2NodeError(f"cannot declare the node token {self.token_key}: {error}") from None

    def _endpoint(self, topic: str, msg_type: MessageType, qos: Qos, kind: str) -> tuple[str, str, str]:
        if self._closed:
            raise Ros2NodeError(f"node {self.name} is closed")
        if not isinstance(msg_type, MessageType) or not isinstance(qos, Qos):
            raise ValueError("msg_type must be a MessageType and qos a Qos")
        fqn = resolve_topic(topic, self.namespace, self.name)
        token = endpoint_token(
            self.domain,
            self.zid,
            self.node_id,
            _next_id(self.zid),
            kind,
            self.enclave,
            self.namespace,
            self.name,
            fqn,
            msg_type,
            qos,
        )
        return fqn, data_key(self.domain, fqn, msg_type), token

    def _keep(self, entity):
        with self._lock:
            if self._closed:
                entity.close()
                raise Ros2NodeError(f"node {self.name} was closed meanwhile")
            self._entities.append(entity)
        return entity

    def publisher(self, topic: str, msg_type: MessageType, qos: Qos) -> Ros2Publisher:
        """Declare a publisher of ``msg_type`` on ``topic`` (relative, absolute or ``~/``)."""
        _, key, token = self._endpoint(topic, msg_type, qos, "MP")
        return self._keep(Ros2Publisher(self._session, key, token, qos))

    def subscription(
        self, topic: str, msg_type: MessageType, qos: Qos, on_sample: OnSample, other_type_hashes: bool = False
    ) -> Ros2Subscription:
        """Declare a subscription; ``on_sample(payload, attachment, error)`` from zenoh's thread
        (``other_type_hashes``: see :class:`Ros2Subscription`)."""
        _, key, token = self._endpoint(topic, msg_type, qos, "MS")
        return self._keep(Ros2Subscription(self._session, key, token, qos, on_sample, other_type_hashes))

    def close(self) -> None:
        """Undeclare every endpoint, then the node token (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = self._entities, []
        for entity in reversed(entities):
            entity.close()
        undeclare(self._token)

    def __enter__(self) -> "Ros2Node":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
