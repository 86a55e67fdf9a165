"""Zenoh sessions and routers: open a session (waiting for its router), run the in-process router.

A process started before its router waits for it (``open_session(..., wait=True)``), but a
router that is there and refuses the credentials is an error at once (``FabricAuthError``).
The configurations are ``server.wire.fabric_config``'s.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import tempfile
import threading
import time
from collections.abc import Iterable

import zenoh

from server.wire.fabric_config import Tls, client_config, router_config, split_endpoints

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


__all__ = [
    "RETRY_PERIOD_S",
    "AUTH_FAILURES",
    "FabricAuthError",
    "refusal_message",
    "open_session",
    "wait_for_router",
    "open_router",
    "open_stack_router",
    "stop_on_signal",
    "run_router",
    "payload_bytes",
]
