"""``dmp-coach bench ...``: every benchmark's command (registered by ``server.cli``)."""

from __future__ import annotations

from typing import Annotated

import typer

from server.experiments.commands import LEARNERS, fail, write_json

bench_app = typer.Typer(help="Benchmarks; each prints JSON (medians).", no_args_is_help=True)


@bench_app.command("tick")
def bench_tick(
    robot: Annotated[str, typer.Option(help="robot model")] = "talos_left_arm",
    learner: Annotated[str, typer.Option(help="per_kernel or global")] = "per_kernel",
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """Median microseconds per coached and uncoached control tick."""
    from server.models.robots import RobotError
    from server.bench.tick import tick_benchmark

    if learner not in LEARNERS:
        fail(f"--learner must be one of {', '.join(LEARNERS)}, got {learner!r}")
    try:
        result = tick_benchmark(robot, learner)
    except (RobotError, ValueError) as error:
        fail(str(error))
    write_json(result, json_out)


@bench_app.command("latency")
def bench_latency(
    gestures: Annotated[int, typer.Option(min=100, max=100000, help="number of gestures (one every 10 ms)")] = 2000,
    compare_open: Annotated[int, typer.Option("--compare-open", min=0, max=20, help="also N pairs of runs, closed fabric then open (router --open), for the cost of authentication and access control")] = 0,
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """Gesture on Zenoh -> first joint command reflecting it, p50/p99, beside zenoh's raw round trip,
    on the deployment of `up` with one robot (`bench scale --robots 1` with a gesture count)."""
    from server.bench.common import BenchError
    from server.bench.scale import GESTURE_PERIOD_S, compare_fabrics, scale_benchmark

    try:
        if compare_open:
            result = scale_benchmark([], gestures * GESTURE_PERIOD_S, runs=[(1, o) for _ in range(compare_open)
                                                                             for o in (False, True)])
            write_json({"benchmark": "latency", "compare_open": compare_fabrics(result["runs"]), **result}, json_out)
            return
        result = scale_benchmark([1], gestures * GESTURE_PERIOD_S)
    except BenchError as error:
        fail(str(error))
    write_json({"benchmark": "latency", **result["runs"][0]}, json_out)


@bench_app.command("scale")
def bench_scale(
    robots: Annotated[str, typer.Option(help="robot counts to measure, comma-separated (planar3 and talos_left_arm, about half each)")] = "1,10,25",
    duration: Annotated[float, typer.Option(help="measured seconds per count")] = 20.0,
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """The deployment of `up` (router, service, sim hosts as processes) per robot count: late ticks, CPU, latency."""
    from server.bench.common import BenchError
    from server.bench.scale import check_duration, parse_robot_counts, scale_benchmark

    try:
        counts = parse_robot_counts(robots)
        check_duration(duration)
    except ValueError as error:
        fail(str(error))
    try:
        result = scale_benchmark(counts, duration)
    except BenchError as error:
        typer.echo(f"error: {str(error).splitlines()[0]}", err=True)
        raise typer.Exit(1)
    except KeyboardInterrupt:
        typer.echo("error: interrupted (every process stopped)", err=True)
        raise typer.Exit(130)
    except Exception as error:  # e.g. the fabric: one line, the processes are stopped already
        typer.echo(f"error: bench scale failed: {type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}",
                   err=True)
        raise typer.Exit(1)
    write_json(result, json_out)


@bench_app.command("api")
def bench_api(
    watchers: Annotated[int, typer.Option(min=0, max=1000, help="WebSocket watchers of the coached session")] = 50,
    rate: Annotated[float, typer.Option(min=1.0, max=500.0, help="coach's WebSocket gesture rate [Hz]")] = 50.0,
    duration: Annotated[float, typer.Option(min=1.0, max=600.0, help="seconds of WebSocket coaching")] = 10.0,
    rest_clients: Annotated[int, typer.Option(min=1, max=256, help="concurrent REST clients")] = 8,
    rest_count: Annotated[int, typer.Option(min=1, max=1_000_000, help="REST gestures in all")] = 4000,
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """API doors on the real processes: WS gesture-to-command with watchers, REST rate, API memory."""
    from server.bench.api import api_benchmark
    from server.bench.common import BenchError

    try:
        result = api_benchmark(watchers, rate, duration, rest_clients, rest_count)
    except BenchError as error:
        fail(str(error))
    write_json(result, json_out)


def register(app: typer.Typer) -> None:
    """Add ``bench`` to the ``dmp-coach`` application."""
    app.add_typer(bench_app, name="bench")
