"""Zenoh credentials of a dmp-coach stack, kept in its data directory (docs/security.md).

``ensure_credentials(data_dir)`` creates them once (the first ``dmp-coach up``) and reads them
afterwards: one zenoh usrpwd user per *identity*, each with a random password::

    DATA_DIR/                     mode 0700
      fabric/                     mode 0700
        credentials.json          mode 0600  {"version": 1, "users": {identity: {user, password}}}
        usrpwd.txt                mode 0600  the router's dictionary, one user:password a line
      fabric-client.json5         mode 0600  a zenoh client config with the observer's credentials

Identities (what each may do on the fabric is in ``server.wire.acl``):

``service``   the coaching service: commands, telemetry, the RPC and session queryables
``api``       the REST / WebSocket gateway: queries the service, watches telemetry
``robot``     every robot (sim) of the stack: its state, liveliness token, info queryable
``coach``     a zenoh gesture client (e.g. a skeleton tracker): gestures, watches the robots
``observer``  tools and operators: read-only (states, commands, telemetry)

One ``robot`` identity serves every robot, because the router's dictionary and access
control list are fixed when it starts, while robots join at any time with ids chosen then
(``dmp-coach sim --id p --count 24``). The service binds each robot id to the zenoh session
that answered its info query and drops states from any other session.
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from dataclasses import dataclass
from pathlib import Path

#: Every identity of a stack, in the order the files list them.
IDENTITIES = ("service", "api", "robot", "coach", "observer")
#: The identity each ``dmp-coach`` command uses when it takes its credentials from a data dir.
COMMAND_IDENTITY = {"service": "service", "api": "api", "sim": "robot", "bench": "service"}

FABRIC_DIR = "fabric"
CREDENTIALS_FILE = "credentials.json"
DICTIONARY_FILE = "usrpwd.txt"
CLIENT_CONFIG_FILE = "fabric-client.json5"
VERSION = 1


class CredentialsError(RuntimeError):
    """Credentials that cannot be read, written or used (the message says which file and why)."""


@dataclass(frozen=True)
class Credential:
    """One zenoh usrpwd user."""

    user: str
    password: str
    #: where it was read from (for error messages): a file, or "" for flags / environment
    source: str = ""


@dataclass(frozen=True)
class Credentials:
    """The credentials of one stack, and where they are."""

    data_dir: Path
    users: dict[str, Credential]

    @property
    def fabric_dir(self) -> Path:
        return self.data_dir / FABRIC_DIR

    @property
    def dictionary_file(self) -> Path:
        """The router's ``usrpwd`` dictionary (``transport/auth/usrpwd/dictionary_file``)."""
        return self.fabric_dir / DICTIONARY_FILE

    @property
    def client_config_file(self) -> Path:
        """The read-only observer's zenoh client config."""
        return self.data_dir / CLIENT_CONFIG_FILE

    def of(self, identity: str) -> Credential:
        try:
            return self.users[identity]
        except KeyError:
            raise CredentialsError(f"{self.fabric_dir / CREDENTIALS_FILE} has no {identity!r} user") from None

    def usernames(self) -> dict[str, str]:
        """identity -> zenoh user name."""
        return {identity: c.user for identity, c in self.users.items()}


def _private_dir(path: Path) -> None:
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, stat.S_IRWXU)


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable by the owner only (created 0600, replaced atomically)."""
    write_atomically(path, text, stat.S_IRUSR | stat.S_IWUSR)


def write_atomically(path: Path, text: str, mode: int) -> None:
    """Write ``text`` to ``path`` through a temporary file created with ``mode``, then replace
    ``path`` with it: a reader sees the old file or the new one, never a part."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _new_password() -> str:
    return secrets.token_urlsafe(24)  # [A-Za-z0-9_-]: never the dictionary's ':' separator


def credentials_path(data_dir: str | os.PathLike) -> Path:
    return Path(data_dir).expanduser() / FABRIC_DIR / CREDENTIALS_FILE


def load_credentials(data_dir: str | os.PathLike) -> Credentials | None:
    """The credentials in ``data_dir``, or None when it has none (``CredentialsError`` if unreadable)."""
    path = credentials_path(data_dir)
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise CredentialsError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        doc = json.loads(text)
        if doc.get("version") != VERSION:
            raise ValueError(f"version {doc.get('version')!r}, expected {VERSION}")
        users = {
            identity: Credential(str(u["user"]), str(u["password"]), str(path)) for identity, u in doc["users"].items()
        }
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CredentialsError(f"{path} is not a dmp-coach credentials file: {exc}") from None
    for identity, c in users.items():
        if not c.user or not c.password or ":" in c.user:
            raise CredentialsError(f"{path}: invalid user or password for {identity!r}")
    return Credentials(Path(data_dir).expanduser(), users)


def ensure_credentials(data_dir: str | os.PathLike) -> Credentials:
    """The stack's credentials: read from ``data_dir``, created there first if missing.

    Missing identities are added (an older file keeps its passwords); the dictionary and the
    observer's client config are rewritten from ``credentials.json`` every time, and every
    file and directory is (re)set to owner-only permissions.
    """
    data = Path(data_dir).expanduser()
    _private_dir(data)
    _private_dir(data / FABRIC_DIR)
    creds = load_credentials(data)
    users = dict(creds.users) if creds else {}
    changed = creds is None
    for identity in IDENTITIES:
        if identity not in users:
            users[identity] = Credential(identity, _new_password(), str(credentials_path(data)))
            changed = True
    if changed:
        return write_credentials(data, users)
    os.chmod(credentials_path(data), stat.S_IRUSR | stat.S_IWUSR)
    creds = Credentials(data, users)
    _write_private(creds.dictionary_file, "".join(f"{c.user}:{c.password}\n" for c in users.values()))
    return creds


def write_credentials(data_dir: str | os.PathLike, users: dict[str, Credential]) -> Credentials:
    """Store ``users`` (identity -> credential) as the stack's credentials in ``data_dir``, e.g.
    the docker compose ones, so that ``--data-dir`` hands them to every command."""
    data = Path(data_dir).expanduser()
    _private_dir(data)
    _private_dir(data / FABRIC_DIR)
    doc = {"version": VERSION, "users": {i: {"user": c.user, "password": c.password} for i, c in users.items()}}
    _write_private(credentials_path(data), json.dumps(doc, indent=2) + "\n")
    path = str(credentials_path(data))
    creds = Credentials(data, {i: Credential(c.user, c.password, path) for i, c in users.items()})
    _write_private(creds.dictionary_file, "".join(f"{c.user}:{c.password}\n" for c in users.values()))
    return creds


def write_client_config(
    creds: Credentials, connect: list[str], identity: str = "observer", path: Path | None = None
) -> Path:
    """Write a zenoh client config (JSON5) with ``identity``'s credentials; returns its path.

    Load it with ``zenoh.Config.from_file(path)`` (zenoh-python) or ``-c path`` (zenoh tools).
    """
    c = creds.of(identity)
    config = {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": c.user, "password": c.password}}},
    }
    header = (
        f"// zenoh client config of the dmp-coach {identity!r} identity (written by dmp-coach up).\n"
        "// Read-only: it may subscribe to coach/robot/*/state, command and telemetry.\n"
        if identity == "observer"
        else f"// zenoh client config of the dmp-coach {identity!r} identity (written by dmp-coach up).\n"
    )
    path = path or creds.client_config_file
    _write_private(path, header + json.dumps(config, indent=2) + "\n")
    return path


def read_password_file(path: str | os.PathLike) -> str:
    """The password in ``path``: its first line, without the line break (``CredentialsError``)."""
    p = Path(path).expanduser()
    try:
        text = p.read_text()
    except OSError as exc:
        raise CredentialsError(f"cannot read the zenoh password file {p}: {exc.strerror or exc}") from None
    password = text.splitlines()[0].strip() if text.strip() else ""
    if not password:
        raise CredentialsError(f"the zenoh password file {p} is empty")
    return password


def credential_for(
    identity: str,
    *,
    user: str | None = None,
    password: str | None = None,
    password_file: str | os.PathLike | None = None,
    data_dir: str | os.PathLike | None = None,
) -> Credential | None:
    """The zenoh credentials a command runs with (None: none, for an open router).

    Explicit ones first (``--zenoh-user`` with ``--zenoh-password`` or ``--zenoh-password-file``,
    or their ``DMP_COACH_ZENOH_*`` variables), else ``identity``'s in the stack's ``data_dir``
    (written by ``dmp-coach up``) when it has credentials. ``CredentialsError`` when a user has
    no password or the other way round.
    """
    if password is None and password_file is not None:
        password = read_password_file(password_file)
    if user is not None or password is not None:
        if not user or password is None:
            raise CredentialsError("--zenoh-user and --zenoh-password (or --zenoh-password-file) go together")
        return Credential(user, password)
    if data_dir is not None:
        creds = load_credentials(data_dir)
        if creds is not None:
            return creds.of(identity)
    return None


def login(settings, identity: str):
    """``(Credential | None, Tls | None)`` of a command from its settings (``CredentialsError``)."""
    from server.wire.fabric_config import Tls

    cred = credential_for(
        identity,
        user=settings.zenoh_user,
        password=settings.zenoh_password,
        password_file=settings.zenoh_password_file,
        data_dir=settings.data_dir,
    )
    try:
        tls = Tls.from_settings(settings)
    except ValueError as exc:
        raise CredentialsError(str(exc)) from None
    return cred, tls
