"""Demonstrations: reference circles (real Pinocchio FK) and recorded files."""

from __future__ import annotations

import numpy as np
import pytest

from server.models.demos import (
    MIN_SAMPLES,
    Demonstration,
    DemonstrationError,
    default_demonstration,
    load_demonstration,
    planar_circle,
    save_demonstration,
    talos_circle,
)
from server.models.robots import load_robot

Q_TALOS = np.array([-0.3, 0.5, 0.3, -1.5, 0.3, 0.0, 0.0])


@pytest.fixture(scope="module")
def planar():
    return load_robot("planar3")


@pytest.fixture(scope="module")
def talos():
    return load_robot("talos_left_arm")


@pytest.fixture(scope="module")
def planar_demo(planar):
    return planar_circle(planar)


@pytest.fixture(scope="module")
def talos_demo(talos):
    return talos_circle(talos)


def assert_periodic_and_smooth(demo: Demonstration, tol: float):
    """Wrapping from the last sample to the first is one ordinary step (C2 across)."""
    Q = demo.positions
    wrapped = np.vstack([Q[-2:], Q, Q[:2]])
    d1 = np.diff(wrapped, axis=0)
    d2 = np.diff(wrapped, n=2, axis=0)
    steps = np.abs(d1).max(axis=1)
    assert np.abs(Q[0] - Q[-1]).max() <= 1.5 * steps[2:-2].max()
    # The second difference across the seam is no larger than elsewhere.
    assert np.abs(d2[[0, 1, -2, -1]]).max() <= np.abs(d2[2:-2]).max() + tol


# ------------------------------------------------------------------------------ planar


def test_planar_circle_samples(planar_demo):
    demo = planar_demo
    assert demo.periodic and demo.frequency_hz == 0.5
    assert demo.n_samples == 1000 and demo.positions.shape == (1000, 3)
    np.testing.assert_allclose(demo.time, np.arange(1000) * 0.002)
    assert demo.n_samples * demo.dt == pytest.approx(2.0)


def test_planar_circle_on_the_circle(planar, planar_demo):
    P = planar.ee_path(planar_demo.positions)
    np.testing.assert_allclose(np.linalg.norm(P[:, :2] - [1.8, 0.1], axis=1), 0.6, atol=1e-9)
    np.testing.assert_allclose(P[0, :2], [2.4, 0.1], atol=1e-9)
    # Equal angular steps: the circle at constant speed, 0.5 Hz.
    angle = np.unwrap(np.arctan2(P[:, 1] - 0.1, P[:, 0] - 1.8))
    np.testing.assert_allclose(np.diff(angle), 2 * np.pi / 1000, atol=1e-9)


def test_planar_circle_periodic_inside_limits(planar, planar_demo):
    assert_periodic_and_smooth(planar_demo, tol=1e-12)
    assert all(planar.within_limits(q) for q in planar_demo.positions)
    # Well inside, and far from the stretched singularity.
    assert np.abs(planar_demo.positions).max() < np.pi - 0.5
    smin = min(np.linalg.svd(planar.kinematics(q)[1], compute_uv=False)[-1]
               for q in planar_demo.positions[::10])
    assert smin > 0.4


def test_planar_circle_out_of_reach(planar):
    with pytest.raises(DemonstrationError, match="out of reach"):
        planar_circle(planar, center=(3.0, 0.0))


def test_planar_circle_wrong_robot(talos):
    with pytest.raises(DemonstrationError, match="planar3"):
        planar_circle(talos)


# ------------------------------------------------------------------------------- talos


def test_talos_circle_on_the_circle(talos, talos_demo):
    demo = talos_demo
    assert demo.periodic and demo.frequency_hz == 0.5
    assert demo.positions.shape == (1000, 7)
    center = talos.ee_position(Q_TALOS)
    P = talos.ee_path(demo.positions)
    np.testing.assert_allclose(P[:, 0], center[0], atol=1e-4)  # y-z plane
    np.testing.assert_allclose(np.linalg.norm(P[:, 1:] - center[1:], axis=1), 0.1, atol=1e-4)
    np.testing.assert_allclose(P[0], center + [0, 0.1, 0], atol=1e-4)


def test_talos_circle_periodic_inside_limits(talos, talos_demo):
    assert_periodic_and_smooth(talos_demo, tol=1e-9)
    assert all(talos.within_limits(q) for q in talos_demo.positions)
    # The posture task keeps the arm near q_ref.
    assert np.abs(talos_demo.positions - Q_TALOS).max() < 0.6


def test_talos_circle_cached_and_private(talos, talos_demo):
    again = talos_circle(talos)
    np.testing.assert_array_equal(again.positions, talos_demo.positions)
    assert not np.shares_memory(again.positions, talos_demo.positions)


def test_default_demonstrations(planar, talos, planar_demo, talos_demo, tmp_path):
    np.testing.assert_array_equal(default_demonstration(planar).positions, planar_demo.positions)
    np.testing.assert_array_equal(default_demonstration(talos).positions, talos_demo.positions)
    urdf = tmp_path / "one.urdf"
    urdf.write_text(
        '<robot name="one"><link name="a"/><link name="b"/>'
        '<joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
        '<axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1" effort="1"/></joint></robot>'
    )
    with pytest.raises(DemonstrationError, match="no default demonstration"):
        default_demonstration(load_robot(f"urdf:{urdf}#b"))


# ------------------------------------------------------------------------------- files


@pytest.mark.parametrize("ext", [".csv", ".npz"])
def test_round_trip(tmp_path, planar_demo, ext):
    path = tmp_path / f"demo{ext}"
    save_demonstration(path, planar_demo)
    loaded = load_demonstration(path, 3)
    np.testing.assert_array_equal(loaded.time, planar_demo.time)
    np.testing.assert_array_equal(loaded.positions, planar_demo.positions)
    assert loaded.frequency_hz is None and loaded.periodic is False
    assert loaded.name == "demo"


def test_csv_without_header_and_other_separators(tmp_path):
    t = np.arange(20) * 0.01
    q = np.c_[np.sin(t), np.cos(t)]
    for sep, name in ((",", "a.csv"), (";", "b.csv"), (" ", "c.txt")):
        path = tmp_path / name
        path.write_text("\n".join(sep.join(repr(float(v)) for v in row) for row in np.c_[t, q]) + "\n")
        demo = load_demonstration(path, 2)
        np.testing.assert_array_equal(demo.positions, q)


def test_npz_t_q_keys_and_time_shift(tmp_path):
    t = 5.0 + np.arange(30) * 0.5
    q = np.c_[t, -t]
    path = tmp_path / "rec.npz"
    np.savez(path, t=t, q=q)
    demo = load_demonstration(path, 2)
    np.testing.assert_allclose(demo.time, np.arange(30) * 0.5)
    np.testing.assert_array_equal(demo.positions, q)


def test_non_uniform_sampling_is_resampled(tmp_path):
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.008, 0.012, 200))
    q = np.c_[2 * t, 3 * t + 1]  # linear: interpolation is exact
    path = tmp_path / "jitter.npz"
    np.savez(path, time=t, positions=q)
    demo = load_demonstration(path, 2)
    steps = np.diff(demo.time)
    np.testing.assert_allclose(steps, steps[0], rtol=1e-9)
    assert demo.time[-1] <= t[-1] - t[0] + 1e-12
    np.testing.assert_allclose(demo.positions, np.c_[2 * (demo.time + t[0]), 3 * (demo.time + t[0]) + 1])


def _csv(path, rows, header="time,q1,q2"):
    lines = ([header] if header else []) + [",".join(str(v) for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


GOOD = [[0.01 * k, 0.1 * k, -0.1 * k] for k in range(20)]


def _bad_cases(tmp_path):
    rows_nan = [list(r) for r in GOOD]
    rows_nan[4][2] = float("nan")
    rows_back = [list(r) for r in GOOD]
    rows_back[7][0] = rows_back[6][0]
    rows_gap = [[r[0] + (0.05 if k >= 12 else 0.0)] + r[1:] for k, r in enumerate(GOOD)]
    rows_still = [[r[0], r[1], 0.25] for r in GOOD]
    (tmp_path / "garbage.npz").write_bytes(b"not a zip file")
    np.savez(tmp_path / "keys.npz", a=np.zeros(3))
    np.savez(tmp_path / "wrongjoints.npz", time=np.arange(20.0), positions=np.zeros((20, 5)))
    np.savez(tmp_path / "nan.npz", time=np.arange(20.0), positions=np.where(np.arange(40).reshape(20, 2) == 25, np.nan, 0.0))
    (tmp_path / "binary.csv").write_bytes(b"\xff\xfe\x00\x01\x80\x81")
    good = np.array(GOOD, dtype=float)
    np.savez(tmp_path / "complex.npz", time=good[:, 0] + 1j, positions=good[:, 1:])  # + 1j was dropped silently
    return {
        "missing": (tmp_path / "nope.csv", "not found"),
        "extension": (tmp_path / "demo.json", "unknown demonstration file type '.json'"),
        "empty": (_csv(tmp_path / "empty.csv", [], header=""), "empty"),
        "header only": (_csv(tmp_path / "header.csv", []), "no data rows"),
        "text in data": (_csv(tmp_path / "text.csv", GOOD[:5] + [["0.5", "abc", "1"]] + GOOD[6:]), "line 7: not a number"),
        "joint count": (_csv(tmp_path / "joints.csv", [r + [0.0] for r in GOOD], header=None), "expected 2 joints .*got 3"),
        "header count": (_csv(tmp_path / "hdr.csv", GOOD, header="time,a,b,c"), "expected 2 joints.*header has 3"),
        "ragged": (_csv(tmp_path / "ragged.csv", GOOD[:3] + [GOOD[3][:2]] + GOOD[4:]), "line 5: expected 2 joints"),
        "non-finite": (_csv(tmp_path / "nan.csv", rows_nan), "line 6: non-finite"),
        "too few": (_csv(tmp_path / "few.csv", GOOD[: MIN_SAMPLES - 1]), f"need at least {MIN_SAMPLES}"),
        "not increasing": (_csv(tmp_path / "back.csv", rows_back), "not strictly increasing at sample 7"),
        "gap": (_csv(tmp_path / "gap.csv", rows_gap), r"gap of 0\.06 s at t = 0\.11 s \(sample 12\)"),
        "still joint": (_csv(tmp_path / "still.csv", rows_still), r"joint 2 never moves \(constant 0\.25\)"),
        "binary": (tmp_path / "binary.csv", "unreadable CSV"),
        "garbage npz": (tmp_path / "garbage.npz", "unreadable NPZ"),
        "npz keys": (tmp_path / "keys.npz", "needs arrays 'time' and 'positions'"),
        "npz joints": (tmp_path / "wrongjoints.npz", r"shape \(20, 2\), got \(20, 5\)|expected 2 joints, got 5"),
        "npz nan": (tmp_path / "nan.npz", "non-finite positions at sample 12"),
        "npz complex": (tmp_path / "complex.npz", "arrays of real numbers"),
    }


CASES = [
    "missing", "extension", "empty", "header only", "text in data", "joint count", "header count",
    "ragged", "non-finite", "too few", "not increasing", "gap", "still joint", "binary", "garbage npz", "npz keys",
    "npz joints", "npz nan", "npz complex",
]


@pytest.mark.parametrize("case", CASES)
def test_bad_files(tmp_path, case):
    path, message = _bad_cases(tmp_path)[case]
    with pytest.raises(DemonstrationError, match=message) as info:
        load_demonstration(path, 2)
    assert "\n" not in str(info.value)
    # A DemonstrationError is a ValueError (callers may catch either).
    assert isinstance(info.value, ValueError)


def test_good_csv_loads(tmp_path):
    demo = load_demonstration(_csv(tmp_path / "good.csv", GOOD), 2)
    assert demo.n_samples == 20 and demo.n_joints == 2


def test_a_known_frequency_needs_two_periods(tmp_path):
    path = _csv(tmp_path / "good.csv", GOOD)  # 20 samples of 10 ms: 0.2 s
    with pytest.raises(DemonstrationError, match=r"1\.40 periods of 7 Hz; record at least 2 \(0\.286 s"):
        load_demonstration(path, 2, frequency_hz=7.0)
    demo = load_demonstration(path, 2, frequency_hz=10.0)
    assert demo.frequency_hz == 10.0 and not demo.periodic


def test_a_few_dropped_samples_are_not_a_gap(tmp_path):
    rows = [r for k, r in enumerate(GOOD) if k not in (5, 11, 12)]  # 3 steps of 2-3 samples
    demo = load_demonstration(_csv(tmp_path / "dropped.csv", rows), 2)
    np.testing.assert_allclose(np.diff(demo.time), 0.01)
    np.testing.assert_allclose(demo.positions[:, 0], 0.1 * np.arange(20) * 1.0, atol=1e-12)


def test_save_unknown_extension(tmp_path, planar_demo):
    with pytest.raises(DemonstrationError, match="unknown demonstration file type"):
        save_demonstration(tmp_path / "demo.json", planar_demo)


def test_demonstration_validates():
    with pytest.raises(DemonstrationError):
        Demonstration(np.arange(5.0), np.zeros((4, 2)), None, False)
    with pytest.raises(DemonstrationError, match="strictly increasing"):
        Demonstration(np.array([0.0, 1.0, 1.0]), np.zeros((3, 2)), None, False)
