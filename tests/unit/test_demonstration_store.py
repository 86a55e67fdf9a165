"""Stored demonstrations (server/store/demonstrations.py) on both backends (a real SQLite file
and a real PostgreSQL server: the ``backend`` fixture), and the API's block averaging that
fits an upload into one RPC."""

from __future__ import annotations

import numpy as np

from server.api.routers.demonstrations import fit_for_rpc
from server.store.demonstrations import (
    DemonstrationRow,
    add_demonstration,
    delete_demonstration,
    demonstration,
    demonstrations,
)
from server.wire.protocol import MAX_DEMO_VALUES


def _row(did: str, robot_id: str = "panda", model: str = "urdf:/x/panda.urdf#hand", n: int = 9) -> DemonstrationRow:
    t = np.arange(1500) * 0.002
    q = np.column_stack([np.sin(2 * np.pi * 0.5 * t + j) for j in range(n)])
    meta = {
        "name": "taught",
        "joint_names": [f"j{j}" for j in range(n)],
        "joint_units": ["rad"] * (n - 2) + ["m"] * 2,
        "active_joints": [f"j{j}" for j in range(n - 2)],
        "frequency_hz": 0.5,
        "frequency_given": False,
        "periods": 1.5,
        "source": "recorded",
    }
    return DemonstrationRow(id=did, robot_id=robot_id, model=model, time=t, positions=q, created_at=1.0, meta=meta)


def test_a_demonstration_survives_a_reopen_exactly(backend):
    row = _row("d-1")
    store = backend.open()
    add_demonstration(store, row)
    store.close()
    store = backend.open()
    try:
        back = demonstration(store, "d-1")
        np.testing.assert_array_equal(back.time, row.time)
        np.testing.assert_array_equal(back.positions, row.positions)
        s = back.summary()
        assert s["demonstration_id"] == "d-1" and s["n_samples"] == 1500 and s["source"] == "recorded"
        assert s["joint_units"][-2:] == ["m", "m"] and s["active_joints"] == [f"j{j}" for j in range(7)]
        assert abs(s["duration_s"] - 1499 * 0.002) < 1e-12 and s["decimated"] == 1
        assert demonstration(store, "d-2") is None
    finally:
        store.close()


def test_listing_by_model_or_robot_and_delete(backend):
    store = backend.open()
    try:
        add_demonstration(store, _row("d-1"))
        add_demonstration(store, _row("d-2", robot_id="panda2"))  # same model, another robot
        add_demonstration(store, _row("d-3", robot_id="ur5", model="urdf:/x/ur5.urdf#tool0", n=6))
        ids = lambda rows: sorted(r.id for r in rows)  # noqa: E731
        assert ids(demonstrations(store, model="urdf:/x/panda.urdf#hand", robot_id="panda")) == ["d-1", "d-2"]
        assert ids(demonstrations(store, model=None, robot_id="ur5")) == ["d-3"]
        assert ids(demonstrations(store, model=None, robot_id="nobody")) == []
        assert delete_demonstration(store, "d-1") and not delete_demonstration(store, "d-1")
        assert ids(demonstrations(store, model="urdf:/x/panda.urdf#hand", robot_id="x")) == ["d-2"]
    finally:
        store.close()


def test_fit_for_rpc_averages_blocks_only_when_needed():
    t = np.arange(1000) * 0.002
    q = np.random.default_rng(1).normal(size=(1000, 7))
    t1, q1, k = fit_for_rpc(t, q)
    assert k == 1 and t1 is t and q1 is q
    t = np.arange(60_000) * 0.002  # 120 s at 500 Hz, 9 joints: 600 000 numbers
    q = np.column_stack([np.sin(t + j) for j in range(9)])
    t2, q2, k = fit_for_rpc(t, q)
    assert k == 8 and q2.size + t2.size <= MAX_DEMO_VALUES
    np.testing.assert_allclose(t2[:2], [np.mean(t[:8]), np.mean(t[8:16])])
    np.testing.assert_allclose(q2[0], q[:8].mean(axis=0))
    assert np.all(np.diff(t2) > 0)


def test_a_live_recording_interpolates_lost_states_and_refuses_a_stall():
    import pytest

    from server.service.demonstrations import LIVE_GAP_S, _regular
    from server.wire.protocol import ProtocolError

    t = np.arange(0.0, 4.0, 0.002)
    q = np.column_stack([np.sin(2 * np.pi * 0.5 * t), np.cos(2 * np.pi * 0.5 * t)])
    seq = np.arange(1, t.size + 1)
    lost = np.r_[0:1000, 1004 : t.size]  # 4 states lost in 10 ms: a loaded network, interpolated
    grid, qg = _regular(t[lost], q[lost], seq[lost])
    assert np.allclose(np.diff(grid), 0.002) and np.allclose(qg, q[: grid.size], atol=1e-3)
    stalled = np.r_[0:1000, 1000 + int(1.5 * LIVE_GAP_S / 0.002) : t.size]  # 150 ms without a state
    with pytest.raises(ProtocolError, match="has a gap at t = 1.998 s") as refused:
        _regular(t[stalled], q[stalled], seq[stalled])
    assert refused.value.status == 422
