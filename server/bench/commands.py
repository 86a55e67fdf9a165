"""``dmp-coach bench ...``: every benchmark's command (registered by ``server.cli``)."""

from __future__ import annotations

from typing import Annotated

import typer

from server.experiments.commands import LEARNERS, write_json
from server.process_setup import fail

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
    compare_open: Annotated[
        int,
        typer.Option(
            "--compare-open",
            min=0,
            max=20,
            help="also N pairs of runs, closed fabric then open (router --open), for the cost of authentication and access control",
        ),
    ] = 0,
    ros2: Annotated[
        bool,
        typer.Option(
            "--ros2",
            help="also the robot ROS 2-style (up --ros2: sim --ros2 + dmp-coach ros2): gesture -> command on the ROS 2 topic, what it adds over the native robot, the driver's CPU (docs/ros2.md)",
        ),
    ] = False,
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """Gesture on Zenoh -> first joint command reflecting it, p50/p99, beside zenoh's raw round trip,
    on the deployment of `up` with one robot (`bench scale --robots 1` with a gesture count)."""
    from server.bench.common import BenchError
    from server.bench.scale import GESTURE_PERIOD_S, compare_fabrics, scale_benchmark

    try:
        if ros2:
            from server.bench.ros2 import ros2_latency_benchmark

            write_json(ros2_latency_benchmark(gestures * GESTURE_PERIOD_S), json_out)
            return
        if compare_open:
            result = scale_benchmark(
                [], gestures * GESTURE_PERIOD_S, runs=[(1, o) for _ in range(compare_open) for o in (False, True)]
            )
            write_json({"benchmark": "latency", "compare_open": compare_fabrics(result["runs"]), **result}, json_out)
            return
        result = scale_benchmark([1], gestures * GESTURE_PERIOD_S)
    except BenchError as error:
        fail(str(error))
    write_json({"benchmark": "latency", **result["runs"][0]}, json_out)


@bench_app.command("scale")
def bench_scale(
    robots: Annotated[
        str, typer.Option(help="robot counts to measure, comma-separated (planar3 and talos_left_arm, about half each)")
    ] = "1,10,25",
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
        fail(str(error).splitlines()[0], 1)
    except KeyboardInterrupt:
        fail("interrupted (every process stopped)", 130)
    except Exception as error:  # e.g. the fabric: one line, the processes are stopped already
        fail(f"bench scale failed: {type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}", 1)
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


@bench_app.command("soak")
def bench_soak(
    minutes: Annotated[float, typer.Option(min=0.05, max=600.0, help="how long to coach, minutes")] = 10.0,
    watchers: Annotated[int, typer.Option(min=0, max=1000, help="WebSocket watchers, spread over the sessions")] = 20,
    rate: Annotated[float, typer.Option(min=1.0, max=200.0, help="REST gestures per second per session")] = 50.0,
    step_every: Annotated[float, typer.Option(min=1.0, max=3600.0, help="seconds between the ends of steps")] = 60.0,
    cap_mb: Annotated[
        float | None, typer.Option(min=0.07, max=1e5, help="recording cap per session, MB (default 64 MiB)")
    ] = None,
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """The stack of `up` (planar3, talos_left_arm) coached over REST with watchers: per minute latency,
    memory and descriptors per process, late ticks, stalls over 100 ms; commands per robot tick."""
    from server.bench.common import BenchError
    from server.bench.soak import soak_benchmark

    try:
        result = soak_benchmark(minutes, watchers, rate, step_every, cap_mb=cap_mb)
    except BenchError as error:
        fail(str(error))
    except KeyboardInterrupt:
        fail("interrupted (every process stopped)")
    write_json(result, json_out)


@bench_app.command("ros2-codec")
def bench_ros2_codec(
    joints: Annotated[int, typer.Option(min=1, max=1000, help="joints of the JointState and the command")] = 7,
    iterations: Annotated[int, typer.Option(min=10, max=1_000_000, help="calls per batch (rosbags: a tenth)")] = 2000,
    batches: Annotated[int, typer.Option(min=1, max=1000, help="batches; the median is printed")] = 15,
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """Median us of one ROS 2 driver tick's codec work, decode JointState + encode Float64MultiArray,
    ours (server/rmw_zenoh) against rosbags' in the same process."""
    from server.bench.ros2_codec import ros2_codec_benchmark

    try:
        result = ros2_codec_benchmark(joints, iterations, batches)
    except ValueError as error:
        fail(str(error))
    write_json(result, json_out)


@bench_app.command("ros2-driver")
def bench_ros2_driver(
    robot: Annotated[str, typer.Option(help="the robot model (its joints make the messages)")] = "talos_left_arm",
    rate: Annotated[float, typer.Option(min=10.0, max=2000.0, help="joint states per second (Hz)")] = 500.0,
    seconds: Annotated[float, typer.Option(min=1.0, max=600.0, help="measuring window of each child, s")] = 8.0,
    rounds: Annotated[int, typer.Option(min=1, max=50, help="driver/relay rounds; medians are printed")] = 3,
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """The ROS 2 driver's CPU (cores, us per state) on a ros2_control arm's rate, beside a bare
    zenoh-python relay of the same messages (the floor), alternating on the same peers."""
    from server.bench.ros2_driver import ros2_driver_benchmark
    from server.models.robots import RobotError

    try:
        result = ros2_driver_benchmark(robot, rate, seconds, rounds)
    except (RobotError, RuntimeError) as error:
        fail(str(error))
    write_json(result, json_out)


def register(app: typer.Typer) -> None:
    """Add ``bench`` to the ``dmp-coach`` application."""
    app.add_typer(bench_app, name="bench")


@bench_app.command("heal")
def bench_heal(
    kills: Annotated[
        int, typer.Option(min=1, max=1000, help="SIGKILLs of each child (rounds over service, sim, API, router)")
    ] = 20,
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """`up` heals: each child SIGKILLed KILLS times, restart and recovery times, steps kept."""
    from server.bench.common import BenchError
    from server.bench.heal import heal_benchmark

    try:
        result = heal_benchmark(kills)
    except BenchError as error:
        fail(str(error))
    write_json(result, json_out)


@bench_app.command("failover")
def bench_failover(
    kills: Annotated[int, typer.Option(min=0, max=1000, help="rounds that kill the owner's whole host")] = 20,
    cuts: Annotated[int, typer.Option(min=0, max=1000, help="rounds that cut the owner's host off the network")] = 5,
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """A fleet on three namespaced hosts (root): the session's service killed or cut off, time to
    the survivor's first command, steps lost, commands of two owners (docs/fleet.md)."""
    from server.bench.common import BenchError
    from server.bench.failover import failover_benchmark

    if kills + cuts == 0:
        fail("--kills and --cuts are both 0: nothing to measure")
    try:
        result = failover_benchmark(kills, cuts)
    except BenchError as error:
        fail(str(error))
    write_json(result, json_out)


@bench_app.command("fleet-load")
def bench_fleet_load(
    robots: Annotated[int, typer.Option(min=1, max=50, help="robots per service (planar3, 500 Hz)")] = 10,
    duration: Annotated[float, typer.Option(min=2.0, max=600.0, help="seconds of each measured window")] = 20.0,
    json_out: Annotated[str, typer.Option("--json", help="FILE, or - for stdout")] = "-",
) -> None:
    """Two services on two namespaced hosts (root), ROBOTS each: their late-tick share side by side
    against the first one alone (docs/fleet.md)."""
    from server.bench.common import BenchError
    from server.bench.failover import fleet_load_benchmark

    try:
        result = fleet_load_benchmark(robots, duration)
    except BenchError as error:
        fail(str(error))
    write_json(result, json_out)
