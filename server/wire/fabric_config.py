"""Zenoh configurations with explicit endpoints: a client's (or peer's) and a router's.

The fabric's policy (docs/security.md), in every configuration made here:

* explicit endpoints only (``connect`` for clients, ``listen`` for the router);
* multicast scouting off (nothing is discovered on the LAN by accident);
* usrpwd authentication (``user`` / ``password``; the router takes a dictionary) and the
  router's access control list (``server.wire.acl``), which ``dmp-coach up`` turns on;
* optional TLS with mutual authentication (``Tls``: a CA, this host's certificate and key).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import zenoh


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


__all__ = ["Tls", "split_endpoints", "client_config", "router_config"]
