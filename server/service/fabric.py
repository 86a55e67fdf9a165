"""The Zenoh fabric: configurations with explicit endpoints, sessions, the in-process router.

Every process of dmp-coach opens its session through here, so all share one policy:

* explicit endpoints only (``connect`` for clients, ``listen`` for the router);
* multicast scouting off (nothing is discovered on the LAN by accident);
* optional usrpwd authentication (``user`` / ``password``; the router takes a dictionary).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import tempfile
import threading
from collections.abc import Iterable
from pathlib import Path

import zenoh

log = logging.getLogger(__name__)

_log_initialised = False


def _init_logging() -> None:
    global _log_initialised
    if not _log_initialised:
        try:
            zenoh.try_init_log_from_env()
        except Exception:  # pragma: no cover - logging is optional
            pass
        _log_initialised = True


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


def client_config(
    connect: Iterable[str] | str,
    *,
    mode: str = "client",
    listen: Iterable[str] | str | None = None,
    user: str | None = None,
    password: str | None = None,
) -> zenoh.Config:
    """Config of a client (or peer) connecting to explicit ``connect`` endpoints."""
    endpoints = split_endpoints(connect)
    if not endpoints:
        raise ValueError("at least one zenoh endpoint to connect to is required")
    config = _base_config(mode)
    config.insert_json5("connect/endpoints", json.dumps(endpoints))
    listen_eps = split_endpoints(listen)
    if mode == "client" or not listen_eps:
        # clients never listen; a peer listens only where told
        config.insert_json5("listen/endpoints", json.dumps(listen_eps if mode != "client" else []))
    else:
        config.insert_json5("listen/endpoints", json.dumps(listen_eps))
    if mode == "peer":
        config.insert_json5("scouting/gossip/enabled", "false")
    _auth(config, user, password)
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
) -> zenoh.Config:
    """Config of a router listening on explicit ``listen`` endpoints.

    With ``user``/``password`` (or a ``dictionary_file`` of ``user:password`` lines) the
    router requires usrpwd authentication from every session that connects.
    """
    endpoints = split_endpoints(listen)
    if not endpoints:
        raise ValueError("at least one zenoh endpoint to listen on is required")
    config = _base_config("router")
    config.insert_json5("listen/endpoints", json.dumps(endpoints))
    config.insert_json5("connect/endpoints", json.dumps(split_endpoints(connect)))
    if user is not None or password is not None:
        if user is None or password is None:
            raise ValueError("zenoh user and password must be given together")
        if dictionary_file is None:
            fd, path = tempfile.mkstemp(prefix="dmp-coach-zenoh-", suffix=".txt")
            with os.fdopen(fd, "w") as fh:
                fh.write(f"{user}:{password}\n")
            dictionary_file = path
        # the router authenticates itself with the same credentials when it connects out
        config.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if dictionary_file is not None:
        config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(Path(dictionary_file))))
    return config


def open_session(
    connect: Iterable[str] | str,
    *,
    mode: str = "client",
    user: str | None = None,
    password: str | None = None,
    listen: Iterable[str] | str | None = None,
) -> zenoh.Session:
    """Open a zenoh session connected to ``connect`` (explicit endpoints, no multicast)."""
    _init_logging()
    config = client_config(connect, mode=mode, listen=listen, user=user, password=password)
    return zenoh.open(config)


def open_router(
    listen: Iterable[str] | str,
    *,
    user: str | None = None,
    password: str | None = None,
    dictionary_file: str | os.PathLike | None = None,
) -> zenoh.Session:
    """Open an in-process router session (the caller closes it)."""
    _init_logging()
    return zenoh.open(router_config(listen, user=user, password=password, dictionary_file=dictionary_file))


def run_router(
    listen: Iterable[str] | str,
    *,
    user: str | None = None,
    password: str | None = None,
    dictionary_file: str | os.PathLike | None = None,
    stop: threading.Event | None = None,
) -> None:
    """Run a router until SIGINT / SIGTERM (or ``stop`` is set)."""
    stop = stop or threading.Event()
    session = open_router(listen, user=user, password=password, dictionary_file=dictionary_file)
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    log.info("zenoh router %s listening on %s", session.zid(), ", ".join(split_endpoints(listen)))
    print(f"zenoh router listening on {', '.join(split_endpoints(listen))}", flush=True)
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
