"""Recorded demonstrations in files: CSV and NPZ, read and written.

Reading ends in :func:`~server.models.demonstration.demonstration_from_samples`, the check
every recording passes (uploads and live recordings too). A file may name its joints (a CSV
header, an NPZ array ``joint_names``): they are then checked against the robot's.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Sequence

import numpy as np

from server.models.demonstration import Demonstration, DemonstrationError, demonstration_from_samples

__all__ = ["load_demonstration", "save_demonstration"]

# Header cells that only number the columns (q1, j_2, joint3, ...): no joint names to check.
_NUMBERED = re.compile(r"^(q|j|joint|theta)[ _]?\d+$", re.IGNORECASE)


def load_demonstration(
    path,
    n_joints: int,
    frequency_hz: float | None = None,
    *,
    joint_names: Sequence[str] | None = None,
    active: Sequence[int] | None = None,
) -> Demonstration:
    """Read a recorded demonstration from a CSV or NPZ file.

    CSV: one row per sample, columns ``time, q_1, ..., q_n`` separated by commas,
    semicolons or whitespace; an optional header line; blank lines and lines starting
    with ``#`` are skipped. NPZ: arrays ``time`` and ``positions`` (or ``t`` and ``q``),
    positions of shape (T, n_joints), optionally ``joint_names``. Then checked and made
    uniform by :func:`~server.models.demonstration.demonstration_from_samples`.

    Parameters
    ----------
    path : str or os.PathLike
        ``.csv`` (or ``.txt``) or ``.npz`` file.
    n_joints : int
        Number of joints (columns) the robot has.
    frequency_hz : float, optional
        The recording's frequency, if known (at least two periods of it).
    joint_names : sequence of str, optional
        The robot's joint names. A file that names its joints (header cells other than
        ``q1`` .. ``qn``) must name exactly these: in another order its columns are put in
        this one; other names are a demonstration for another robot and refused.
    active : sequence of int, optional
        Indices of the joints that take part; the others may stay still in the recording.

    Returns
    -------
    Demonstration
        ``frequency_hz`` as given (None: the imitation extracts it), ``periodic=False``,
        named after the file's stem.

    Raises
    ------
    DemonstrationError
        Missing file, unknown extension, unreadable or malformed content, wrong joint
        count or names, non-finite values, too few samples, time not strictly increasing,
        a gap, a robot that never moves, fewer than two periods of ``frequency_hz``.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in (".csv", ".txt", ".npz"):
        raise DemonstrationError(_unknown_type(ext))
    if not os.path.isfile(path):
        raise DemonstrationError(f"demonstration file not found: {path}")
    if ext == ".npz":
        t, q, names = _read_npz(path, n_joints)
    else:
        t, q, names = _read_csv(path, n_joints)
    if names is not None and joint_names is not None:
        q = q[:, _column_order(path, names, [str(n) for n in joint_names])]
    stem = os.path.splitext(os.path.basename(path))[0]
    return demonstration_from_samples(
        t, q, frequency_hz=frequency_hz, joint_names=joint_names or names, active=active, name=stem, source=path
    )


def _column_order(path: str, named: list[str], expected: list[str]) -> list[int]:
    """Indices of the file's columns in the robot's joint order; refuse other joints."""
    if sorted(named) == sorted(expected) and len(set(named)) == len(named):
        return [named.index(n) for n in expected]
    unknown = [n for n in named if n not in expected]
    missing = [n for n in expected if n not in named]
    raise DemonstrationError(
        f"{path}: a demonstration for other joints (a file for another robot?): it names "
        f"{', '.join(unknown) or 'a joint twice'}"
        + (f", lacks {', '.join(missing)}" if missing else "")
        + f"; this robot's joints are {', '.join(expected)}"
    )


def _header_names(cells: list[str]) -> list[str] | None:
    """Joint names of a header (cells after the time's), None if it only numbers them."""
    names = [c.strip().strip('"').strip("'") for c in cells[1:]]
    if all(_NUMBERED.match(n) or not n for n in names):
        return None
    return names


def _unknown_type(ext: str) -> str:
    return f"unknown demonstration file type {ext or '(none)'!r} (use .csv or .npz)"


def _read_npz(path: str, n_joints: int) -> tuple[np.ndarray, np.ndarray, list[str] | None]:
    try:
        with np.load(path, allow_pickle=False) as archive:
            keys = set(archive.files)
            for tk, qk in (("time", "positions"), ("t", "q")):
                if tk in keys and qk in keys:
                    t = np.array(archive[tk])
                    q = np.array(archive[qk])
                    names = np.array(archive["joint_names"]) if "joint_names" in keys else None
                    break
            else:
                raise DemonstrationError(
                    f"{path}: NPZ needs arrays 'time' and 'positions' (or 't' and 'q'), has {sorted(keys)}"
                )
    except DemonstrationError:
        raise
    except Exception as exc:  # bad zip, pickled objects, truncated file
        reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
        raise DemonstrationError(f"{path}: unreadable NPZ file ({reason})") from None
    # real numbers only: a complex array would lose its imaginary part in astype(float)
    if (
        not (np.issubdtype(t.dtype, np.number) and np.issubdtype(q.dtype, np.number))
        or np.iscomplexobj(t)
        or np.iscomplexobj(q)
    ):
        raise DemonstrationError(f"{path}: time and positions must be arrays of real numbers")
    t = t.astype(float)
    q = q.astype(float)
    if t.ndim == 2 and 1 in t.shape:
        t = t.ravel()
    if q.ndim == 1 and n_joints == 1:
        q = q[:, None]
    if t.ndim != 1:
        raise DemonstrationError(f"{path}: time must be 1-D, got shape {t.shape}")
    if q.ndim != 2 or q.shape[0] != t.shape[0]:
        raise DemonstrationError(f"{path}: positions must have shape ({t.shape[0]}, {n_joints}), got {q.shape}")
    if q.shape[1] != n_joints:
        raise DemonstrationError(f"{path}: expected {n_joints} joints, got {q.shape[1]}")
    if names is not None:
        if names.dtype.kind not in "US" or names.shape != (n_joints,):
            raise DemonstrationError(f"{path}: joint_names must be {n_joints} strings, got {names.shape}")
        names = _header_names([""] + [str(n) for n in names])
    return t, q, names


def _read_csv(path: str, n_joints: int) -> tuple[np.ndarray, np.ndarray, list[str] | None]:
    try:
        with open(path, encoding="utf-8-sig") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise DemonstrationError(f"{path}: unreadable CSV file ({type(exc).__name__})") from None
    lines = [
        (i + 1, line.strip())
        for i, line in enumerate(text.splitlines())
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not lines:
        raise DemonstrationError(f"{path}: empty CSV file")
    first = lines[0][1]
    sep = "," if "," in first else (";" if ";" in first else None)
    expected = 1 + n_joints
    rows, names = [], None
    for idx, (lineno, line) in enumerate(lines):
        cells = [c.strip() for c in line.split(sep)]
        try:
            values = [float(c) for c in cells]
        except ValueError:
            if idx == 0:  # a header line
                if len(cells) != expected:
                    raise DemonstrationError(
                        f"{path}: expected {n_joints} joints (time + {n_joints} columns), header has {len(cells) - 1}"
                    ) from None
                names = _header_names(cells)
                continue
            raise DemonstrationError(f"{path}: line {lineno}: not a number in {line[:60]!r}") from None
        if len(values) != expected:
            raise DemonstrationError(
                f"{path}: line {lineno}: expected {n_joints} joints (time + {n_joints} columns), got {len(values) - 1}"
            )
        if not all(math.isfinite(v) for v in values):
            raise DemonstrationError(f"{path}: line {lineno}: non-finite value")
        rows.append(values)
    if not rows:
        raise DemonstrationError(f"{path}: no data rows")
    data = np.array(rows, dtype=float)
    return data[:, 0], data[:, 1:], names


def save_demonstration(path, demo: Demonstration, joint_names: Sequence[str] | None = None) -> None:
    """Write a demonstration as CSV (header ``time,q1..qn`` or the joint names, 17 digits) or NPZ.

    Parameters
    ----------
    path : str or os.PathLike
        ``.csv`` or ``.npz``.
    demo : Demonstration
    joint_names : sequence of str, optional
        Written as the CSV header (or the NPZ array ``joint_names``), so that loading checks them.

    Raises
    ------
    DemonstrationError
        Unknown extension or the file cannot be written.
    """
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if joint_names is not None and len(joint_names) != demo.n_joints:
        raise DemonstrationError(f"{len(joint_names)} joint names for {demo.n_joints} joints")
    try:
        if ext in (".csv", ".txt"):
            names = list(joint_names) if joint_names is not None else [f"q{j + 1}" for j in range(demo.n_joints)]
            header = ",".join(["time"] + names)
            np.savetxt(
                path,
                np.column_stack([demo.time, demo.positions]),
                delimiter=",",
                header=header,
                comments="",
                fmt="%.17g",
            )
        elif ext == ".npz":
            extra = {} if joint_names is None else {"joint_names": np.array(list(joint_names), dtype=str)}
            np.savez(path, time=demo.time, positions=demo.positions, **extra)
        else:
            raise DemonstrationError(_unknown_type(ext))
    except OSError as exc:
        raise DemonstrationError(f"cannot write {path}: {exc.strerror or exc}") from None
