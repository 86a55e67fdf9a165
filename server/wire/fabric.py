"""The Zenoh fabric: configurations with explicit endpoints, sessions, the in-process router.

Every process of dmp-coach opens its session through here, so all share one policy
(docs/security.md):

* explicit endpoints only (``connect`` for clients, ``listen`` for the router);
* multicast scouting off (nothing is discovered on the LAN by accident);
* usrpwd authentication (``user`` / ``password``; the router takes a dictionary) and the
  router's access control list (``server.wire.acl``), which ``dmp-coach up`` turns on;
* optional TLS with mutual authentication (``Tls``: a CA, this host's certificate and key);
* a process started before its router waits for it (``open_session(..., wait=True)``), but a
  router that is there and refuses the credentials is an error at once (``FabricAuthError``).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import tempfile
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import zenoh

log = logging.getLogger(__name__)

_log_initialised = False

#: Seconds between two attempts to reach a router that is not (yet) there.
RETRY_PERIOD_S = 0.5
#: Failed handshakes in a row with a router that accepts TCP connections before the
#: credentials are blamed (the first one may race with a router that is still starting).
AUTH_FAILURES = 3


def _init_logging() -> None:
    global _log_initialised
    if not _log_initialised:
        try:
            zenoh.try_init_log_from_env()
        except Exception:  # pragma: no cover - logging is optional
            pass
        _log_initialised = True


class FabricAuthError(RuntimeError):
    """The router answered but refused this session (wrong or missing credentials or certificate)."""


@dataclass(frozen=True)
class Tls:
    """TLS files of one host (PEM): the CA that signs every host's certificate, this host's
    certificate and its private key. Used for ``tls/`` endpoints; mutual authentication: the
    router requires a client certificate signed by ``root_ca`` (``enable_mtls``)."""

    root_ca: str
    certificate: str
    private_key: str

    @classmethod
    def from_settings(cls, settings) -> "Tls | None":
        files = (settings.zenoh_tls_root_ca, settings.zenoh_tls_certificate, settings.zenoh_tls_private_key)
        if not any(files):
            return None
        if not all(files):
            raise ValueError("TLS needs all three of DMP_COACH_ZENOH_TLS_ROOT_CA, _CERTIFICATE and _PRIVATE_KEY")
        for f in files:
            if not Path(f).expanduser().is_file():
                raise ValueError(f"TLS file {f} does not exist")
        return cls(*(str(Path(f).expanduser()) for f in files))


def split_endpoints(endpoints: Iterable[str] | str | None) -> list[str]:
    """``"tcp/a:1,tcp/b:2"`` or a list -> a list of non-empty endpoint strings."""
    if endpoints is None:
        return []
    if isinstance(endpoints, str):
        items = endpoints.split(",")
    else:
        items = []
        for e in endpoints:
            items.extend(str(e).split(","))
    return [e.strip() for e in items if e and e.strip()]


def _base_config(mode: str) -> zenoh.Config:
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"unknown zenoh mode {mode!r} (client, peer or router)")
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def _tls(config: zenoh.Config, tls: Tls | None, *, listening: bool) -> None:
    if tls is None:
        return
    config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(tls.root_ca))
    # both sides: the listener then requires a client certificate, the connector sends its own
    config.insert_json5("transport/link/tls/enable_mtls", "true")
    if listening:
        config.insert_json5("transport/link/tls/listen_certificate", json.dumps(tls.certificate))
        config.insert_json5("transport/link/tls/listen_private_key", json.dumps(tls.private_key))
    # a router connecting to another router is a TLS client as well
    config.insert_json5("transport/link/tls/connect_certificate", json.dumps(tls.certificate))
    config.insert_json5("transport/link/tls/connect_private_key", json.dumps(tls.private_key))


def client_config(
    connect: Iterable[str] | str,
    *,
    mode: str = "client",
    listen: Iterable[str] | str | None = None,
    user: str | None = None,
    password: str | None = None,
    tls: Tls | None = None,
) -> zenoh.Config:
    """Config of a client (or peer) connecting to explicit ``connect`` endpoints."""
    endpoints = split_endpoints(connect)
    if not endpoints:
        raise ValueError("at least one zenoh endpoint to connect to is required")
    config = _base_config(mode)
    config.insert_json5("connect/endpoints", json.dumps(endpoints))
    listen_eps = split_endpoints(listen)
    # clients never listen; a peer listens only where told
    config.insert_json5("listen/endpoints", json.dumps(listen_eps if mode != "client" else []))
    if mode == "peer":
        config.insert_json5("scouting/gossip/enabled", "false")
    _auth(config, user, password)
    _tls(config, tls, listening=mode == "peer" and bool(listen_eps))
    return config


def _auth(config: zenoh.Config, user: str | None, password: str | None) -> None:
    if (user is None) != (password is None):
        raise ValueError("zenoh user and password must be given together")
    if user is not None:
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))


def router_config(
    listen: Iterable[str] | str,
    *,
    connect: Iterable[str] | str | None = None,
    user: str | None = None,
    password: str | None = None,
    dictionary_file: str | os.PathLike | None = None,
    access_control: dict | None = None,
    tls: Tls | None = None,
    lease_ms: int | None = None,
) -> zenoh.Config:
    """Config of a router listening on explicit ``listen`` endpoints, linked to the routers
    at ``connect`` (router to router: a fleet's hosts, docs/fleet.md).

    With a ``dictionary_file`` of ``user:password`` lines the router requires usrpwd
    authentication from every session that connects; ``user``/``password`` are the router's
    own credentials when it connects out. ``access_control`` is zenoh's ACL config
    (``server.wire.acl.access_control``). (:func:`open_router` writes a dictionary for a
    single ``user``/``password`` pair itself.) ``lease_ms`` is the lease it announces to the
    sessions and routers linked to it (zenoh's default: 10 s): a shorter one lets the others
    notice sooner that this host is gone.
    """
    endpoints = split_endpoints(listen)
    if not endpoints:
        raise ValueError("at least one zenoh endpoint to listen on is required")
    config = _base_config("router")
    config.insert_json5("listen/endpoints", json.dumps(endpoints))
    config.insert_json5("connect/endpoints", json.dumps(split_endpoints(connect)))
    _auth(config, user, password)
    if dictionary_file is not None:
        config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(Path(dictionary_file))))
    if access_control is not None:
        config.insert_json5("access_control", json.dumps(access_control))
    if lease_ms is not None:
        if not 100 <= int(lease_ms) <= 600_000:
            raise ValueError(f"the zenoh lease must be within [100, 600000] ms, got {lease_ms}")
        config.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    _tls(config, tls, listening=True)
    return config


def _tcp_addresses(endpoints: list[str]) -> list[tuple[str, int]]:
    """``(host, port)`` of the TCP-based endpoints (tcp, tls, ws)."""
    out = []
    for ep in endpoints:
        proto, _, rest = ep.partition("/")
        if proto not in ("tcp", "tls", "ws"):
            continue
        address = rest.split("#", 1)[0].split("?", 1)[0]
        host, _, port = address.rpartition(":")
        host = host.strip("[]")
        try:
            out.append((host, int(port)))
        except ValueError:
            continue
    return out


def _router_listening(endpoints: list[str]) -> bool:
    """True when something accepts TCP connections on one of ``endpoints``."""
    for host, port in _tcp_addresses(endpoints):
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return True
        except OSError:
            continue
    return False


def refusal_message(endpoints: list[str], user: str | None, tls: Tls | None = None, source: str = "") -> str:
    where = ", ".join(endpoints)
    who = f"user {user!r}" if user is not None else "a session without credentials"
    if user is not None and source:
        who += f" (from {source})"
    hint = (
        "wrong zenoh user or password?"
        if user is not None
        else "give --zenoh-user and --zenoh-password (or --zenoh-password-file), or --data-dir of the stack"
    )
    if tls is not None:
        hint += " Or a certificate the router does not trust."
    return f"the zenoh router at {where} refused {who} ({hint})"


def open_session(
    connect: Iterable[str] | str,
    *,
    mode: str = "client",
    user: str | None = None,
    password: str | None = None,
    listen: Iterable[str] | str | None = None,
    tls: Tls | None = None,
    wait: bool = False,
    stop: threading.Event | None = None,
    source: str = "",
) -> zenoh.Session | None:
    """Open a zenoh session connected to ``connect`` (explicit endpoints, no multicast).

    With ``wait``, a router that is not there yet is waited for (logged once: "waiting for
    the zenoh router at <endpoint>"); the call returns None if ``stop`` is set meanwhile.
    A router that accepts the connection but refuses the session several times in a row
    raises ``FabricAuthError`` (with or without ``wait``).
    """
    _init_logging()
    config = client_config(connect, mode=mode, listen=listen, user=user, password=password, tls=tls)
    endpoints = split_endpoints(connect)
    refused = 0
    announced = False
    while True:
        try:
            return zenoh.open(config)
        except Exception as exc:
            listening = _router_listening(endpoints) if mode == "client" else False
            if listening:
                refused += 1
                if refused >= AUTH_FAILURES:
                    raise FabricAuthError(refusal_message(endpoints, user, tls, source)) from None
            else:
                refused = 0
                if not wait:
                    raise
                if not announced:
                    log.warning("waiting for the zenoh router at %s", ", ".join(endpoints))
                    print(f"waiting for the zenoh router at {', '.join(endpoints)}", flush=True)
                    announced = True
                else:
                    log.debug("zenoh router at %s not reachable yet: %s", ", ".join(endpoints), exc)
        if stop is not None:
            if stop.wait(RETRY_PERIOD_S):
                return None
        else:
            time.sleep(RETRY_PERIOD_S)


def wait_for_router(
    connect: Iterable[str] | str,
    *,
    user: str | None = None,
    password: str | None = None,
    tls: Tls | None = None,
    stop: threading.Event | None = None,
    source: str = "",
) -> bool:
    """Block until a session to ``connect`` opens with these credentials (then closed again).

    False if ``stop`` was set first; ``FabricAuthError`` if the router refuses them.
    """
    session = open_session(connect, user=user, password=password, tls=tls, wait=True, stop=stop, source=source)
    if session is None:
        return False
    session.close()
    return True


def open_router(
    listen: Iterable[str] | str,
    *,
    user: str | None = None,
    password: str | None = None,
    dictionary_file: str | os.PathLike | None = None,
    access_control: dict | None = None,
    tls: Tls | None = None,
    connect: Iterable[str] | str | None = None,
    lease_ms: int | None = None,
) -> zenoh.Session:
    """Open an in-process router session (the caller closes it).

    With ``user``/``password`` and no ``dictionary_file``, a temporary dictionary holding that
    one pair is written for zenoh to load while the router opens, then deleted.
    """
    _init_logging()
    if (user is None) != (password is None):
        raise ValueError("zenoh user and password must be given together")
    temporary = None
    if user is not None and dictionary_file is None:
        fd, temporary = tempfile.mkstemp(prefix="dmp-coach-zenoh-", suffix=".txt")
        with os.fdopen(fd, "w") as fh:
            fh.write(f"{user}:{password}\n")
        dictionary_file = temporary
    try:
        # zenoh reads the dictionary while it opens: the temporary file is not needed after
        return zenoh.open(
            router_config(
                listen,
                connect=connect,
                user=user,
                password=password,
                dictionary_file=dictionary_file,
                access_control=access_control,
                tls=tls,
                lease_ms=lease_ms,
            )
        )
    finally:
        if temporary is not None:
            try:
                os.unlink(temporary)
            except OSError:
                pass


def open_stack_router(listen: Iterable[str] | str, credentials, *, tls: Tls | None = None) -> zenoh.Session:
    """The router of a stack: the credentials' dictionary and the identities' access control list."""
    from server.wire.acl import access_control

    return open_router(
        listen,
        dictionary_file=credentials.dictionary_file,
        access_control=access_control(credentials.usernames()),
        tls=tls,
    )


def stop_on_signal(stop: threading.Event | None = None) -> threading.Event:
    """An event set by SIGINT / SIGTERM (handlers installed only on the main thread)."""
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    return stop


def run_router(
    listen: Iterable[str] | str,
    *,
    user: str | None = None,
    password: str | None = None,
    dictionary_file: str | os.PathLike | None = None,
    access_control: dict | None = None,
    tls: Tls | None = None,
    stop: threading.Event | None = None,
    connect: Iterable[str] | str | None = None,
    lease_ms: int | None = None,
) -> None:
    """Run a router until SIGINT / SIGTERM (or ``stop`` is set)."""
    stop = stop_on_signal(stop)
    session = open_router(
        listen,
        user=user,
        password=password,
        dictionary_file=dictionary_file,
        access_control=access_control,
        tls=tls,
        connect=connect,
        lease_ms=lease_ms,
    )
    where = ", ".join(split_endpoints(listen))
    if split_endpoints(connect):
        where += f", linked to {', '.join(split_endpoints(connect))}"
    guard = (
        "access control on"
        if access_control
        else "usrpwd authentication"
        if dictionary_file or user
        else "open: no authentication"
    )
    log.info("zenoh router %s listening on %s (%s)", session.zid(), where, guard)
    print(f"zenoh router listening on {where} ({guard})", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()


def payload_bytes(sample_or_query) -> bytes | None:
    """The payload of a zenoh ``Sample`` or ``Query`` as bytes (None when there is none)."""
    payload = sample_or_query.payload
    if payload is None:
        return None
    return payload.to_bytes()


# -- who sent it: zenoh ids of samples and replies, live service instances ------------------------


def source_zid(sample) -> str | None:
    """The zenoh id in a sample's (or query's) ``source_info``, None without one.

    The publisher sets it (``put(..., source_info=SourceInfo(publisher.id, sn))``); zenoh does
    not authenticate it. It binds a key to the session that is expected to publish there; the
    router's access control list decides who may publish at all (docs/security.md).
    """
    try:
        info = sample.source_info
        return None if info is None else str(info.source_id.zid)
    except Exception:
        return None


def replier_zid(reply) -> str | None:
    """The zenoh id of the session that sent a query ``reply`` (None if zenoh does not say)."""
    try:
        rid = reply.replier_id
        return None if rid is None else str(rid.zid)
    except Exception:
        return None


def source_info_of(publisher):
    """A ``zenoh.SourceInfo`` naming ``publisher`` (pass it to every ``put`` of that publisher)."""
    return zenoh.SourceInfo(publisher.id, 0)


class ServiceInstances:
    """The zenoh ids of the running instances of a service (``"*"``: of every service), from
    their ``coach/alive/service/<sid>/<zid>`` liveliness tokens, which only the service
    identity may declare; and so which services are up (``service_ids``). ``zid in instances``
    is safe in zenoh callbacks (no zenoh call)."""

    def __init__(self, session, service_id: str = "*"):
        from server.wire import keys

        self.session = session
        self.key = keys.alive_service_instance(service_id, "*")
        self._services: dict[str, str] = {}  # zid -> service id
        self._lock = threading.Lock()
        self._sub = session.liveliness().declare_subscriber(self.key, self._on_token, history=True)

    @staticmethod
    def _ids_of(key) -> tuple[str, str]:
        """(service id, zenoh id) of a ``coach/alive/service/<sid>/<zid>`` key."""
        sid, zid = str(key).rsplit("/", 2)[-2:]
        return sid, zid

    def _on_token(self, sample) -> None:  # zenoh thread
        sid, zid = self._ids_of(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._services[zid] = sid
            else:
                self._services.pop(zid, None)

    def __contains__(self, zid) -> bool:
        return zid is not None and zid in self._services

    @property
    def zids(self) -> frozenset[str]:
        return frozenset(self._services)

    @property
    def service_ids(self) -> list[str]:
        """The ids of the services with a running instance, sorted."""
        with self._lock:
            return sorted(set(self._services.values()))

    def refresh(self, timeout: float = 1.0) -> frozenset[str]:
        """Ask the fabric for the tokens now (not from a zenoh callback); returns the ids."""
        found = {}
        for reply in self.session.liveliness().get(self.key, timeout=timeout):
            if reply.ok is not None:
                sid, zid = self._ids_of(reply.ok.key_expr)
                found[zid] = sid
        with self._lock:
            self._services.update(found)
        return frozenset(found)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass
