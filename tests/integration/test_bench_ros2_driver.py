"""``bench ros2-driver``: the driver and the bare relay serve the same peers (figures printed, never asserted)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

DMP_COACH = str(Path(sys.executable).with_name("dmp-coach"))


def test_bench_ros2_driver_runs_the_driver_and_the_relay_on_the_same_peers():
    args = ["bench", "ros2-driver", "--robot", "planar3", "--seconds", "2", "--rounds", "1", "--json", "-"]
    result = subprocess.run([DMP_COACH, *args], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout)
    assert (figures["benchmark"], figures["n_joints"], figures["rate_hz"]) == ("ros2-driver", 3, 500.0)
    for mode in ("driver", "relay"):
        (run,) = figures[mode]["runs"]
        # each child served the peers: states came in and commands went out on the ROS 2 topic
        assert run["states_per_s"] > 0 and run["commands_per_s"] > 0 and run["cpu_cores"] > 0
        assert figures[mode]["cpu_cores"] == run["cpu_cores"]
    driver = figures["driver"]["runs"][0]
    assert not any(driver["dropped"].values()), driver["dropped"]  # the peers speak the wire right
    assert figures["driver_over_relay_cores"] == pytest.approx(
        figures["driver"]["cpu_cores"] - figures["relay"]["cpu_cores"], abs=1e-3
    )
    assert figures["work_us_per_tick"] > 0
    bad = subprocess.run([DMP_COACH, "bench", "ros2-driver", "--robot", "nope"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown robot" in bad.stderr and "Traceback" not in bad.stderr
