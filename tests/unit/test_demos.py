"""Demonstrations: reference circles (real Pinocchio FK) and recorded files."""

from __future__ import annotations

import numpy as np
import pytest

from server.models.demos import (
    MIN_SAMPLES,
    Demonstration,
    DemonstrationError,
    default_demonstration,
    demonstration_from_samples,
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
    smin = min(np.linalg.svd(planar.kinematics(q)[1], compute_uv=False)[-1] for q in planar_demo.positions[::10])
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
    with pytest.raises(DemonstrationError, match="no default movement .*reach 0"):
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
    rows_still = [[r[0], 0.5, 0.25] for r in GOOD]
    (tmp_path / "garbage.npz").write_bytes(b"not a zip file")
    np.savez(tmp_path / "keys.npz", a=np.zeros(3))
    np.savez(tmp_path / "wrongjoints.npz", time=np.arange(20.0), positions=np.zeros((20, 5)))
    np.savez(
        tmp_path / "nan.npz", time=np.arange(20.0), positions=np.where(np.arange(40).reshape(20, 2) == 25, np.nan, 0.0)
    )
    (tmp_path / "binary.csv").write_bytes(b"\xff\xfe\x00\x01\x80\x81")
    good = np.array(GOOD, dtype=float)
    np.savez(tmp_path / "complex.npz", time=good[:, 0] + 1j, positions=good[:, 1:])  # + 1j was dropped silently
    return {
        "missing": (tmp_path / "nope.csv", "not found"),
        "extension": (tmp_path / "demo.json", "unknown demonstration file type '.json'"),
        "empty": (_csv(tmp_path / "empty.csv", [], header=""), "empty"),
        "header only": (_csv(tmp_path / "header.csv", []), "no data rows"),
        "text in data": (
            _csv(tmp_path / "text.csv", GOOD[:5] + [["0.5", "abc", "1"]] + GOOD[6:]),
            "line 7: not a number",
        ),
        "joint count": (
            _csv(tmp_path / "joints.csv", [r + [0.0] for r in GOOD], header=None),
            "expected 2 joints .*got 3",
        ),
        "header count": (_csv(tmp_path / "hdr.csv", GOOD, header="time,a,b,c"), "expected 2 joints.*header has 3"),
        "ragged": (_csv(tmp_path / "ragged.csv", GOOD[:3] + [GOOD[3][:2]] + GOOD[4:]), "line 5: expected 2 joints"),
        "non-finite": (_csv(tmp_path / "nan.csv", rows_nan), "line 6: non-finite"),
        "too few": (_csv(tmp_path / "few.csv", GOOD[: MIN_SAMPLES - 1]), f"need at least {MIN_SAMPLES}"),
        "not increasing": (_csv(tmp_path / "back.csv", rows_back), "not strictly increasing at sample 7"),
        "gap": (_csv(tmp_path / "gap.csv", rows_gap), r"gap of 0\.06 s at t = 0\.11 s \(sample 12\)"),
        "frozen robot": (
            _csv(tmp_path / "still.csv", rows_still),
            r"the robot never moves \(no active joint changes: joint 1, joint 2\)",
        ),
        "binary": (tmp_path / "binary.csv", "unreadable CSV"),
        "garbage npz": (tmp_path / "garbage.npz", "unreadable NPZ"),
        "npz keys": (tmp_path / "keys.npz", "needs arrays 'time' and 'positions'"),
        "npz joints": (tmp_path / "wrongjoints.npz", r"shape \(20, 2\), got \(20, 5\)|expected 2 joints, got 5"),
        "npz nan": (tmp_path / "nan.npz", "non-finite positions at sample 12"),
        "npz complex": (tmp_path / "complex.npz", "arrays of real numbers"),
    }


CASES = [
    "missing",
    "extension",
    "empty",
    "header only",
    "text in data",
    "joint count",
    "header count",
    "ragged",
    "non-finite",
    "too few",
    "not increasing",
    "gap",
    "frozen robot",
    "binary",
    "garbage npz",
    "npz keys",
    "npz joints",
    "npz nan",
    "npz complex",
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


# ------------------------------------------------------------ the common check, joint names

WAVE_T = np.arange(400) * 0.01  # 4 s at 100 Hz


def _wave(n_joints=3, still=()):
    q = np.column_stack([np.sin(2 * np.pi * 0.5 * WAVE_T + j) for j in range(n_joints)])
    for j in still:
        q[:, j] = 0.02
    return q


def test_samples_become_a_recording():
    demo = demonstration_from_samples(WAVE_T + 3.0, _wave(), frequency_hz=0.5, name="rec")
    np.testing.assert_allclose(demo.time, WAVE_T, atol=1e-12)
    assert demo.frequency_hz == 0.5 and not demo.periodic and demo.name == "rec"


def test_still_joints_outside_the_active_ones_and_single_still_joints_are_taken():
    q = _wave(3, still=(2,))
    assert demonstration_from_samples(WAVE_T, q, active=[0, 1]).n_joints == 3
    assert demonstration_from_samples(WAVE_T, q).n_joints == 3  # a wrist that does not move the hand


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            dict(positions=_wave(3, still=(0, 1, 2))),
            r"the robot never moves \(no active joint changes: joint 1 \(a\), joint 2 \(b\)",
        ),
        (dict(positions=_wave(3, still=(1,)), active=[1]), r"the robot never moves .*joint 2 \(b\)"),
        (dict(active=[0, 3]), r"active joints must be distinct indices in 0\.\.2, got \[0, 3\]"),
        (dict(active=[1, 1]), "distinct indices"),
        (dict(active=[]), "distinct indices"),
        (dict(active="ab"), "must be joint indices"),
        (dict(time=np.r_[WAVE_T[:200], WAVE_T[200:] + 0.5]), r"gap of 0\.51 s at t = 1\.99 s \(sample 200\)"),
        (
            dict(positions=np.where(np.arange(1200).reshape(400, 3) == 700, np.inf, _wave())),
            "non-finite positions at sample 233",
        ),
        (dict(positions=_wave()[:, :2]), "3 joint names"),
        (dict(positions=_wave()[:300]), r"need time \(T,\) and positions \(T, n_joints\)"),
        (dict(positions=[["a"] * 3] * 400), "arrays of real numbers"),
        (dict(frequency_hz=0.2), r"0\.80 periods of 0\.2 Hz; record at least 2"),
        (dict(frequency_hz=-1.0), "positive number of Hz"),
    ],
)
def test_bad_samples_are_refused_with_what_to_do(kwargs, message):
    args = dict(time=WAVE_T, positions=_wave(), joint_names=["a", "b", "c"]) | kwargs
    time, positions = args.pop("time"), args.pop("positions")
    with pytest.raises(DemonstrationError, match=message) as info:
        demonstration_from_samples(time, positions, **args)
    assert "\n" not in str(info.value)


def test_a_file_naming_the_robots_joints_in_another_order_is_reordered(tmp_path):
    demo = demonstration_from_samples(WAVE_T, _wave(), frequency_hz=0.5)
    path = tmp_path / "named.csv"
    save_demonstration(path, demo, joint_names=["c", "a", "b"])
    assert path.read_text().splitlines()[0] == "time,c,a,b"
    loaded = load_demonstration(path, 3, joint_names=["a", "b", "c"])
    np.testing.assert_array_equal(loaded.positions, demo.positions[:, [1, 2, 0]])
    # without the robot's names the columns are taken as they are
    np.testing.assert_array_equal(load_demonstration(path, 3).positions, demo.positions)


@pytest.mark.parametrize("ext", [".csv", ".npz"])
def test_a_file_for_another_robot_is_refused_naming_the_mismatch(tmp_path, ext):
    demo = demonstration_from_samples(WAVE_T, _wave(), frequency_hz=0.5)
    path = tmp_path / f"ur5{ext}"
    save_demonstration(path, demo, joint_names=["shoulder_pan_joint", "b", "c"])
    with pytest.raises(
        DemonstrationError,
        match=r"for other joints .*names shoulder_pan_joint, lacks a; "
        r"this robot's joints are a, b, c",
    ):
        load_demonstration(path, 3, joint_names=["a", "b", "c"])
    with pytest.raises(DemonstrationError, match="expected 2 joints"):
        load_demonstration(path, 2, joint_names=["a", "b"])


def test_npz_joint_names_round_trip_and_active_joints(tmp_path):
    q = _wave(3, still=(2,))
    demo = demonstration_from_samples(WAVE_T, q, active=[0, 1])
    path = tmp_path / "fingers.npz"
    save_demonstration(path, demo, joint_names=["a", "b", "finger"])
    loaded = load_demonstration(path, 3, joint_names=["a", "b", "finger"], active=[0, 1])
    np.testing.assert_array_equal(loaded.positions, q)
    with pytest.raises(DemonstrationError, match="2 joint names for 3 joints"):
        save_demonstration(tmp_path / "x.csv", demo, joint_names=["a", "b"])


def test_numbered_headers_are_not_joint_names(tmp_path):
    rows = np.column_stack([WAVE_T, _wave()])
    for header in ("time,q1,q2,q3", "t,j_1,j_2,j_3", "time,joint1,joint2,joint3"):
        path = tmp_path / "numbered.csv"
        path.write_text(header + "\n" + "\n".join(",".join(repr(float(v)) for v in row) for row in rows) + "\n")
        np.testing.assert_array_equal(load_demonstration(path, 3, joint_names=["x", "y", "z"]).positions, _wave())


def test_numpy_frequencies_are_numbers_and_complex_samples_are_refused():
    assert demonstration_from_samples(WAVE_T, _wave(), frequency_hz=np.float32(0.5)).frequency_hz == 0.5
    with pytest.raises(DemonstrationError, match="arrays of real numbers"):
        demonstration_from_samples(WAVE_T, _wave() + 1j)
    with pytest.raises(DemonstrationError, match="positive number of Hz"):
        demonstration_from_samples(WAVE_T, _wave(), frequency_hz=True)
