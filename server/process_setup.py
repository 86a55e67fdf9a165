"""What every dmp-coach process command shares: logging, the options they have in common,
fabric login.

Below both the service's commands and the simulator's (docs/architecture.md, "Layers"), so a
process command of any layer takes its set-up from here.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Annotated, NoReturn, Optional

import typer

#: The values of ``--log-level`` (uvicorn knows these too).
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def fail(message: str, code: int = 2) -> NoReturn:
    """The CLI's refusal: ``error: <message>`` on stderr, exit ``code`` (2: bad arguments, 1: the
    environment; every dmp-coach command words its errors so)."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def setup_logging(level: str) -> None:
    """Log to stderr at ``level`` (every dmp-coach process command shares this format); another
    level is a one-line error, exit code 2."""
    if level.upper() not in LOG_LEVELS:
        fail(f"--log-level must be one of {', '.join(LOG_LEVELS)}, got {level!r}", 2)
    logging.basicConfig(
        level=getattr(logging, level.upper()),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


PORT = dict(min=1, max=65535)


def zenoh_options(identity: str):
    """Help texts of the credential flags every fabric command shares."""
    return {
        "user": f"zenoh usrpwd user [DMP_COACH_ZENOH_USER; default: the {identity!r} user of --data-dir, if it has credentials]",
        "password": "zenoh usrpwd password [DMP_COACH_ZENOH_PASSWORD]",
        "password_file": "file whose first line is the zenoh password [DMP_COACH_ZENOH_PASSWORD_FILE]",
    }


def zenoh_credential_options(identity: str):
    """The ``Annotated`` types of ``--zenoh-user``, ``--zenoh-password`` and
    ``--zenoh-password-file`` for a command that logs in as ``identity`` (help: ``zenoh_options``)."""
    text = zenoh_options(identity)
    return (
        Annotated[Optional[str], typer.Option("--zenoh-user", help=text["user"])],
        Annotated[Optional[str], typer.Option("--zenoh-password", help=text["password"])],
        Annotated[Optional[Path], typer.Option("--zenoh-password-file", help=text["password_file"])],
    )


def data_dir_option(help: str):
    """The ``Annotated`` type of ``--data-dir``; ``help`` says what the command takes from it."""
    return Annotated[Optional[Path], typer.Option("--data-dir", help=help)]


def connect_option(help: str):
    """The ``Annotated`` type of ``--connect`` (zenoh endpoints); ``help`` says which router."""
    return Annotated[Optional[str], typer.Option("--connect", help=help)]


#: ``--log-level`` of the robot-side commands (``sim``, ``ros2``); ``setup_logging`` checks it.
LogLevelOption = Annotated[str, typer.Option("--log-level", help="DEBUG, INFO, WARNING, ERROR")]

#: ``--joints`` of a robot (``sim``, ``ros2``), parsed by ``server.wire.robot_io.parse_joint_names``.
JointsOption = Annotated[
    Optional[str],
    typer.Option(
        "--joints",
        help="the joints coaching moves, comma-separated names (announced in the robot's info; a session holds the others where they are, e.g. a gripper's fingers); default: all",
    ),
]


def fabric_login(settings, identity: str):
    """``(Credential | None, Tls | None)`` for a command, or one error line and exit 2."""
    from server.wire.credentials import CredentialsError, login

    try:
        return login(settings, identity)
    except CredentialsError as exc:
        fail(f"{exc}", 2)


def join_fabric(settings, cred, tls, stop) -> bool:
    """Wait for the router at ``settings.zenoh_connect`` and check the credentials: True when
    the fabric takes them, False when ``stop`` was set first; one error line and exit 1 when
    the router refuses them."""
    from server.wire.fabric import FabricAuthError, wait_for_router

    try:
        return wait_for_router(
            settings.zenoh_connect,
            user=cred.user if cred else None,
            password=cred.password if cred else None,
            tls=tls,
            stop=stop,
            source=cred.source if cred else "",
        )
    except FabricAuthError as exc:
        fail(f"{exc}", 1)
    except Exception as exc:
        fail(f"cannot reach the zenoh router at {settings.zenoh_connect}: {str(exc).splitlines()[0]}", 1)


#: The zenoh client config `dmp-coach up` writes in its data dir (the observer's; its endpoints
#: are the router's, whatever port `up` was given).
CLIENT_CONFIG = "fabric-client.json5"


def endpoints_of_data_dir(data_dir) -> str | None:
    """The router endpoints (comma-separated) named in ``DATA_DIR/fabric-client.json5``, or None
    when there is no such file or it names none. A command started with ``--data-dir`` and no
    ``--connect`` (nor ``DMP_COACH_ZENOH_CONNECT``) connects there, not to the default port."""
    import json
    from pathlib import Path

    if data_dir is None:
        return None
    try:
        text = (Path(data_dir).expanduser() / CLIENT_CONFIG).read_text()
        # the file is JSON after its `//` comment lines (written by server.wire.credentials)
        config = json.loads("\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("//")))
        endpoints = [str(e) for e in config["connect"]["endpoints"] if str(e).strip()]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return ",".join(endpoints) or None


#: Longest wait for a zenoh session to close when a process stops (zenoh's own limit is 10 s).
CLOSE_TIMEOUT_S = 2.0


def close_session_bounded(session, timeout: float = CLOSE_TIMEOUT_S, code: int = 0) -> None:
    """Close a zenoh ``session`` within ``timeout`` seconds, else end the process (exit ``code``).

    ``Session.close()`` waits for zenoh's tasks, up to 10 s, and blocks the calling thread in
    native code meanwhile, where no Python signal handler runs: a robot stopped while the
    fabric was delivering the undeclarations of a killed service (its liveliness tokens) ignored
    SIGINT and SIGTERM until the supervisor killed it (docs/simulator.md, "Stopping"). Closed
    in a helper thread, the main thread waits in Python (signals are handled) and gives up after
    ``timeout``; everything of ours is already undeclared by then, and the router drops the rest
    with the connection when the process exits.
    """
    import logging
    import os
    import threading

    done = threading.Event()

    def close() -> None:
        try:
            session.close()
        except Exception:
            pass
        finally:
            done.set()

    threading.Thread(target=close, name="zenoh-close", daemon=True).start()
    if not done.wait(timeout):
        logging.getLogger(__name__).warning(
            "the zenoh session did not close within %.1f s: exiting without it", timeout
        )
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
