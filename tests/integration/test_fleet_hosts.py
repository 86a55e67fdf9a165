"""A fleet on three separate hosts (network namespaces: ``server.bench.hosts``, as root), its
session's service ended twice during coaching: once its whole host killed, once its host's link
cut (docs/fleet.md). Run through ``dmp-coach bench failover``'s own code with one round of each.

Each time the other service takes the session over: its first command comes (a higher fence),
and lies within two ticks of the robot's motion from a state the robot reported (no jump); every
acknowledged step is still there; no command of the old owner follows the new owner's first.
The namespaces and every process in them are removed at the end (``NamespaceHosts.close``).
"""

from __future__ import annotations

import os

import pytest

from server.bench.failover import failover_benchmark
from server.bench.hosts import namespaces_available
from server.bench.postgres import binaries

pytestmark = pytest.mark.integration

#: planar3's velocity limit (10 rad/s) over two 2 ms ticks
TWO_TICKS_RAD = 2 * 10.0 * 0.002


def test_the_session_survives_its_host_killed_and_its_host_cut_off(tmp_path):
    missing = namespaces_available() or (None if binaries() else "no PostgreSQL server binaries")
    if missing:
        if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
            pytest.fail(f"{missing} (CI=true: the fleet's host tests must run)", pytrace=False)
        pytest.skip(missing)
    figures = failover_benchmark(kills=1, cuts=1, run_dir=str(tmp_path))
    rounds = figures["rounds"]
    assert [r["kind"] for r in rounds] == ["kill", "cut"], figures
    assert rounds[0]["from"] != rounds[1]["from"], "the second round ends the service that took over"
    fences = [r["fence"] for r in rounds]
    assert fences[0] >= 2 and fences[1] > fences[0], figures
    for r in rounds:
        assert r["steps_lost"] == 0, r
        assert r["old_owner_commands_after"] == 0, r
        assert r["first_command_jump_rad"] is not None and r["first_command_jump_rad"] <= TWO_TICKS_RAD, r
    assert figures["steps_acknowledged"] == 2
    print(
        "\nfailover: kill "
        f"{rounds[0]['failover_s'] * 1000:.0f} ms, cut {rounds[1]['failover_s'] * 1000:.0f} ms (lease {figures['lease_ms']} ms)"
    )
