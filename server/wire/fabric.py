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

    With a ``dictionary_file`` of ``user:password`` lines the router requires usrpwd
    authentication from every session that connects; ``user``/``password`` are the router's
    own credentials when it connects out. (:func:`open_router` writes a dictionary for a
    single ``user``/``password`` pair itself.)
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
        return zenoh.open(router_config(listen, user=user, password=password, dictionary_file=dictionary_file))
    finally:
        if temporary is not None:
            try:
                os.unlink(temporary)
            except OSError:
                pass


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
    stop: threading.Event | None = None,
) -> None:
    """Run a router until SIGINT / SIGTERM (or ``stop`` is set)."""
    stop = stop_on_signal(stop)
    session = open_router(listen, user=user, password=password, dictionary_file=dictionary_file)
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
