"""Paper-style figures with matplotlib (headless Agg backend)."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from server.coaching.coupling import coupling_profile  # noqa: E402
from server.coaching.parameters import CouplingParameters  # noqa: E402
from server.experiments.metrics import period_at  # noqa: E402
from server.experiments.scenarios import RunRecord  # noqa: E402

AXES = {"x-y": (0, 1), "y-z": (1, 2), "x-z": (0, 2)}


def plane_for(record: RunRecord) -> str:
    """The plane a run is drawn in: x-y for planar robots, else the plane holding d."""
    if record.robot.task_dim == 2 or record.case.direction is None:
        return "x-y" if record.robot.task_dim == 2 else "y-z"
    d = np.abs(np.asarray(record.case.direction))
    return "x-y" if d[0] > max(d[1], d[2]) else "y-z"


def draw_path(ax, record: RunRecord, plane: str | None = None, n_grey: int = 8) -> None:
    """Initial path red, final green, the evolution between them grey (paper Fig. 2-4, 6, 9)."""
    plane = plane or plane_for(record)
    a, b = AXES[plane]
    case, period = record.case, 2 * math.pi / record.omega
    first, _ = period_at(record, case.coach_from)
    last, _ = period_at(record, case.duration)
    for end in np.linspace(case.coach_from + period, case.duration - period, n_grey):
        path, _ = period_at(record, end)
        ax.plot(np.append(path[:, a], path[0, a]), np.append(path[:, b], path[0, b]), color="0.7", lw=0.8)
    ax.plot(np.append(first[:, a], first[0, a]), np.append(first[:, b], first[0, b]), "r", lw=1.6, label="initial")
    ax.plot(np.append(last[:, a], last[0, a]), np.append(last[:, b], last[0, b]), "g", lw=1.6, label="final")
    coached = ~np.isnan(record.origin[:, 0])
    if np.any(coached) and case.follow is None:
        o = record.origin[coached][0]
        o3 = np.append(o, 0.0) if o.shape[0] == 2 else o
        d = record.direction[coached][0]
        d3 = np.append(d, 0.0) if d.shape[0] == 2 else d
        ax.plot(o3[a], o3[b], "ko", ms=5)
        scale = 2 * record.parameters.coupling.r_m / 3
        ax.annotate(
            "",
            xy=(o3[a] + scale * d3[a], o3[b] + scale * d3[b]),
            xytext=(o3[a], o3[b]),
            arrowprops={"arrowstyle": "->", "color": "k"},
        )
        ax.add_patch(plt.Circle((o3[a], o3[b]), record.parameters.coupling.r_m, fill=False, ls=":", color="k"))
    ax.set_xlabel(f"{plane[0]} [m]")
    ax.set_ylabel(f"{plane[2]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)


def run_figure(
    record: RunRecord, path: str | Path, title: str | None = None, events: dict[str, float] | None = None
) -> Path:
    """Joint trajectories over time, |C| over time, and the task-space path; saved as PNG."""
    k = record.robot.n_joints
    fig = plt.figure(figsize=(12, max(6, 1.3 * (k + 1))))
    grid = fig.add_gridspec(k + 1, 2, width_ratios=(1.2, 1))
    events = events if events is not None else _events(record)
    for j in range(k):
        ax = fig.add_subplot(grid[j, 0])
        ax.plot(record.t, record.q[:, j], lw=0.9)
        ax.set_ylabel(f"q{j + 1} [rad]", fontsize=8)
        ax.tick_params(labelbottom=False, labelsize=7)
        for when in events.values():
            ax.axvline(when, color="k", lw=0.6, ls="--")
    ax = fig.add_subplot(grid[k, 0])
    ax.plot(record.t, record.coupling, lw=0.9, color="tab:purple")
    ax.set_ylabel("|C|", fontsize=8)
    ax.set_xlabel("t [s]")
    for when in events.values():
        ax.axvline(when, color="k", lw=0.6, ls="--")
    draw_path(fig.add_subplot(grid[:, 1]), record)
    fig.suptitle(title or f"{record.robot.name}: {record.case.name} ({record.parameters.learning.learner} learner)")
    fig.tight_layout()
    return _save(fig, path)


def coupling_figure(path: str | Path, parameters: CouplingParameters | None = None) -> Path:
    """Fig. 1: the 1-DOF coupling term over distance |o - x| and angle phi_x."""
    parameters = parameters or CouplingParameters(gamma=1.0, eta=30.0, r_m=0.2, beta=-20.0 / math.pi)
    distances = np.linspace(0.0, 0.5, 201)
    angles = np.linspace(0.0, math.pi, 181)
    values = coupling_profile(distances[:, None], angles[None, :], parameters)  # (distance, angle)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    mesh = ax1.pcolormesh(distances, np.degrees(angles), values.T, shading="auto", cmap="viridis")
    fig.colorbar(mesh, ax=ax1, label="C_y")
    ax1.set_xlabel("|o - x| [m]")
    ax1.set_ylabel("phi_x [deg]")
    for angle_deg in (0, 5, 10, 20, 45):
        column = int(round(angle_deg / 180 * (angles.size - 1)))
        ax2.plot(distances, values[:, column], label=f"phi_x = {angle_deg} deg")
    ax2.set_xlabel("|o - x| [m]")
    ax2.set_ylabel("C_y")
    ax2.legend(fontsize=8)
    fig.suptitle(
        f"Coupling term (eq. 14-16): gamma={parameters.gamma:g}, eta={parameters.eta:g}, "
        f"r_m={parameters.r_m:g}, beta={parameters.beta:.3g}; A = exp(-|beta| phi_x)"
    )
    fig.tight_layout()
    return _save(fig, path)


def cases_figure(records: dict[str, RunRecord], path: str | Path, title: str) -> Path:
    """Fig. 9: several coaching cases side by side, each in its own plane."""
    fig, axes = plt.subplots(2, math.ceil(len(records) / 2), figsize=(11, 9))
    for ax, (name, record) in zip(np.ravel(axes), records.items()):
        draw_path(ax, record)
        ax.set_title(f"{name}: {record.case.description}", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _events(record: RunRecord) -> dict[str, float]:
    case = record.case
    events = {"coaching on": case.coach_from}
    if case.coach_until is not None:
        events["coaching off"] = case.coach_until
    if case.switch_back_at is not None:
        events["original"] = case.switch_back_at
    return events


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
