"""Command-line commands of this subsystem (registered by ``server.cli``):
``dmp-coach gestures replay``."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import typer

from server.process_setup import fail

#: Accepted ``--speed`` (slower than 1/1000 a gesture's wait overflows the clock for a long
#: recording; faster than 1000 every gesture is due at once).
MIN_SPEED, MAX_SPEED = 1e-3, 1e3

gestures_app = typer.Typer(
    name="gestures", help="Gestures from files: replay a recording into a session.", no_args_is_help=True
)


@gestures_app.command("replay")
def replay_command(
    file: Path = typer.Argument(
        ...,
        help="MCAP file: a session recording (/coach/gesture) or a plain "
        "skeleton recording (/coach/skeleton, docs/protocol.md)",
    ),
    session: str = typer.Option(..., "--session", help="session id to coach"),
    token: str = typer.Option(..., "--token", help="the session's coach token"),
    api: Optional[str] = typer.Option(
        None,
        "--api",
        help="API base URL (default: http://127.0.0.1:8000, from DMP_COACH_API_HOST / DMP_COACH_API_PORT)",
    ),
    speed: float = typer.Option(
        1.0, "--speed", help=f"time scale: 2 replays twice as fast ({MIN_SPEED:g}-{MAX_SPEED:g})"
    ),
    quiet: bool = typer.Option(False, "--quiet", help="print nothing on success"),
) -> None:
    """Stream the gestures of a recording to a session at their recorded times (REST).

    The whole file is validated first: a malformed file sends nothing. Gestures go to POST /api/sessions/{sid}/gestures, timed relative to the first one and divided by --speed; each carries seq = its position in the replay, and a release follows the last.
    """
    from server.recording.replay import ReplayError, RestSender, read_gestures, replay

    if not (math.isfinite(speed) and MIN_SPEED <= speed <= MAX_SPEED):
        fail(f"--speed must be within [{MIN_SPEED:g}, {MAX_SPEED:g}], got {speed}", 2)
    if api is None:
        from server.settings import get_settings

        settings = get_settings()
        api = f"http://{settings.api_host}:{settings.api_port}"
    sender = None
    try:
        gestures = read_gestures(file)
        sender = RestSender(api, session, token)
        sender.check_session()
        span = (gestures[-1].log_time - gestures[0].log_time) / 1e9
        if not quiet:
            typer.echo(
                f"replaying {len(gestures)} gestures ({span:.1f} s recorded, {span / speed:.1f} s at "
                f"speed {speed:g}) into session {session}"
            )
        try:
            n = replay(gestures, sender, speed=speed)
        except KeyboardInterrupt:
            try:
                sender([{"kind": "release"}])
            except ReplayError:
                pass
            fail("interrupted (released the field)", 130)
    except ReplayError as exc:
        fail(f"{exc}", 1)
    finally:
        if sender is not None:
            sender.close()
    if not quiet:
        typer.echo(f"sent {n} gestures")


def register(app: typer.Typer) -> None:
    """Add this subsystem's commands to the ``dmp-coach`` application."""
    app.add_typer(gestures_app, name="gestures")
