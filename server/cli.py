"""The ``dmp-coach`` command line.

Each subsystem registers its own commands (``register(app)`` in its ``commands.py``), so the
options of a command live beside the code they configure.
"""

from __future__ import annotations

import typer

from robot_sim import commands as robot_sim_commands
from server.api import commands as api_commands
from server.bench import commands as bench_commands
from server.experiments import commands as experiment_commands
from server.recording import commands as recording_commands
from server.ros2 import commands as ros2_commands
from server.service import commands as service_commands
from server.stack import commands as stack_commands
from server.store import commands as store_commands

app = typer.Typer(
    name="dmp-coach",
    help="Coach a robot's rhythmic movement online by pointing (periodic DMPs + RLS).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

for module in (
    experiment_commands,
    robot_sim_commands,
    service_commands,
    api_commands,
    stack_commands,
    recording_commands,
    bench_commands,
    store_commands,
    ros2_commands,
):
    module.register(app)


def main() -> None:  # pragma: no cover - console entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
