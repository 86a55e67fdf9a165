"""``dmp-coach bench scale`` at a small size: the deployment of ``up`` (router, service, two sim
hosts as processes) runs, and every figure the benchmark reports is there and consistent (the
figures themselves are reported, never asserted)."""

from __future__ import annotations

import pytest

from server.bench.scale import run_count

pytestmark = pytest.mark.integration


def test_bench_scale_runs_the_deployment_and_reports_every_figure():
    r = run_count(3, 2.0)
    assert r["robots"] == 3 and r["sim_hosts"] == {"planar3 --id p": 2, "talos_left_arm --id t": 1}
    assert r["lost"] == 0 and r["session_ticks"] > 0
    assert 0.0 <= r["late_share"] <= 1.0 and r["max_lateness_ms"] >= 0.0
    assert set(r["cpu_cores"]) == {"router", "service", "sim p", "sim t", "total"}
    assert r["cpu_cores"]["total"] > 0
    tick = r["service_us_per_session_tick"]
    assert tick > 0 and 0 < r["service_cpu_us_per_session_tick"]
    stages = r["service_stage_us_per_session_tick"]
    assert set(stages) == {"prepare", "engine", "limit", "finish", "publish", "states", "record"}
    assert stages["states"] > 0  # the robots' states were taken after the puts
    loop = r["service_loop"]
    assert loop["ticks"] > 0 and all(
        isinstance(loop[k], int) and loop[k] >= 0 for k in ("late", "late_started", "overran")
    )
    gc = r["service_gc"]
    assert gc["frozen"] > 0 and len(gc["collections"]) == 3
    assert r["gesture_to_command"]["n"] > 0 and r["zenoh_round_trip"]["n"] > 0
