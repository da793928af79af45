"""Paper-style figures of a formation flight (Figs. 5–6 of the paper): PNGs in the run folder.

matplotlib with the Agg backend (no screen needed): path3d.png, position_errors.png,
angle_errors.png, shape_errors.png (docs/design.md §9). They show the truth where the run has it,
and what the ground station saw as a second, thinner line wherever that differs; after a loss
(on_loss) the error plots shade the rest of the mission from the first loss on.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ground_station.flight.series import FormationSeries  # noqa: E402
from ground_station.outputs.coverage import loss_time  # noqa: E402
from ground_station.outputs.report import ANGLE_KEYS, LABELS, after_transient, estimated_series  # noqa: E402
from ground_station.planner.trajectory import VARIABLES  # noqa: E402

FIGURES = ("path3d.png", "position_errors.png", "angle_errors.png", "shape_errors.png")

ROBOT_COLOURS = ("tab:red", "tab:green", "tab:blue")
"""Robots 1–3, the paper's triangle; further robots take matplotlib's other tab colours."""


def _colour(i: int) -> str:
    others = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
    return ROBOT_COLOURS[i] if i < 3 else others[(i - 3) % len(others)]


ESTIMATE_STYLE = {"color": "tab:orange", "linewidth": 0.5, "alpha": 0.9}
SAME_ATOL = 1e-9     # m or rad: an estimate this close to the truth is the truth (no second line)


def _mark_transient(ax: plt.Axes, transient_s: float) -> None:
    ax.axvline(transient_s, color="0.5", linestyle=":", linewidth=1.0)


LOSS_STYLE = {"color": "tab:red", "alpha": 0.08}


def _mark_loss(ax: plt.Axes, series: FormationSeries, label: bool) -> None:
    """The first loss (on_loss) as a line, and the mission after it shaded: report.json's
    errors_after_loss are taken there, on the robots that fly."""
    t_loss = loss_time(series)
    if t_loss is None:
        return
    ax.axvspan(t_loss, float(series.t[-1]), **LOSS_STYLE)
    ax.axvline(t_loss, color="tab:red", linestyle="-.", linewidth=1.0)
    if label:
        ax.text(t_loss, 0.97, " first loss: after it, the robots that fly", transform=ax.get_xaxis_transform(),
                ha="left", va="top", fontsize=7, color="tab:red")


def _differs(a: np.ndarray, b: np.ndarray) -> bool:
    return not np.allclose(a, b, rtol=0.0, atol=SAME_ATOL, equal_nan=True)


FURTHER_KEY = "s_F"
"""shape_errors.png's extra row for N > 3: the largest |s̃_k| (m) of the robots past the third."""


def _error_of(series: FormationSeries, key: str) -> np.ndarray:
    if key == FURTHER_KEY:
        return np.linalg.norm(series.q_tilde[:, 9:].reshape(len(series), -1, 3), axis=2).max(axis=1)
    return series.rot if key == "rot" else series.q_tilde[:, VARIABLES.index(key)]


def plot_path3d(series: FormationSeries, path: str | Path, snapshots: int = 6,
                title: str = "") -> Path:
    """3-D paths of the robots (solid) and their desired paths (dashed), with the desired (black
    dashed) and actual (coloured) triangles of robots 1–3 at `snapshots` evenly spaced times."""
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    robots = series.robots
    xi = series.xi.reshape(-1, robots, 3)
    xd = series.xi_d.reshape(-1, robots, 3)
    seen = series.xi_meas.reshape(-1, robots, 3) \
        if series.xi_meas is not None and _differs(series.xi_meas, series.xi) else None
    for i in range(robots):
        ax.plot(xd[:, i, 0], xd[:, i, 1], xd[:, i, 2], "--", color="0.6", linewidth=0.8)
        ax.plot(xi[:, i, 0], xi[:, i, 1], xi[:, i, 2], color=_colour(i), linewidth=1.2,
                label=f"robot {i + 1}" + (" (truth)" if seen is not None else ""))
        if seen is not None:
            ax.plot(seen[:, i, 0], seen[:, i, 1], seen[:, i, 2], ":", color=_colour(i), linewidth=0.6)
    if seen is not None:
        ax.plot([], [], ":", color="0.3", linewidth=0.6, label="estimated (ground station)")
    n = len(series)
    if n:
        for k in np.linspace(0, n - 1, max(2, snapshots)).round().astype(int):
            tri_d = np.vstack((xd[k, :3], xd[k, :1]))
            ax.plot(tri_d[:, 0], tri_d[:, 1], tri_d[:, 2], "k--", linewidth=0.9)
            if np.all(np.isfinite(xi[k, :3])):
                tri = np.vstack((xi[k, :3], xi[k, :1]))
                ax.plot(tri[:, 0], tri[:, 1], tri[:, 2], color="tab:orange", linewidth=1.0)
            for i in range(robots):
                ax.scatter(*xi[k, i], color=_colour(i), s=12)
        pts = np.concatenate((xi.reshape(-1, 3), xd.reshape(-1, 3)))
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        span = np.maximum(hi - lo, 1.0) * 1.05
        span[2] = max(span[2], 0.3 * max(span[0], span[1]))   # a flat path keeps a readable z axis
        mid = 0.5 * (lo + hi)
        ax.set_xlim(mid[0] - span[0] / 2, mid[0] + span[0] / 2)
        ax.set_ylim(mid[1] - span[1] / 2, mid[1] + span[1] / 2)
        ax.set_zlim(mid[2] - span[2] / 2, mid[2] + span[2] / 2)
        ax.set_box_aspect(tuple(span))  # equal scale on x and y
    ax.plot([], [], "k--", label="desired triangle")
    ax.plot([], [], color="tab:orange", label="actual triangle")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title or "3-D path")
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def _plot_errors(series: FormationSeries, path: str | Path, keys: tuple[str, ...], transient_s: float,
                 bounds: Mapping[str, Mapping[str, float]], title: str) -> Path:
    fig, axes = plt.subplots(len(keys), 1, sharex=True, figsize=(8, 1.9 * len(keys) + 0.6))
    seen = estimated_series(series)
    legend = False
    for ax, key in zip(np.atleast_1d(axes), keys):
        angle = key in ANGLE_KEYS
        scale, unit = (180.0 / math.pi, "deg") if angle else (1000.0, "mm")
        y, y_seen = _error_of(series, key), _error_of(seen, key)
        ax.plot(series.t, y * scale, linewidth=0.9, label="truth")
        if seen is not series and _differs(y, y_seen):
            ax.plot(series.t, y_seen * scale, label="estimated (ground station)", **ESTIMATE_STYLE)
            if not legend:
                ax.legend(loc="best", fontsize=7)
                legend = True
        _mark_transient(ax, transient_s)
        _mark_loss(ax, series, label=ax is np.atleast_1d(axes)[0])
        peak = bounds.get(key, {}).get("peak")
        if peak is not None:
            after = np.abs(y[after_transient(series, transient_s) & np.isfinite(y)])
            data_peak = float(after.max()) if after.size else 0.0
            if peak <= 5.0 * data_peak:
                for sgn in (1, -1) if key != "rot" else (1,):
                    ax.axhline(sgn * peak * scale, color="tab:red", linestyle="--", linewidth=0.8)
            else:   # drawing it would flatten the error curve to a line
                ax.text(0.99, 0.92, f"paper bound ±{peak * scale:g} {unit} (off scale)",
                        transform=ax.transAxes, ha="right", va="top", fontsize=8, color="tab:red")
        ax.set_ylabel(f"{LABELS.get(key, 'max |s̃_k|')} [{unit}]")
        ax.grid(True, alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel("t [s]")
    np.atleast_1d(axes)[0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def plot_position_errors(series: FormationSeries, path: str | Path, transient_s: float,
                         bounds: Mapping[str, Mapping[str, float]] | None = None) -> Path:
    """x̃_F, ỹ_F, z̃_F (mm) vs t; dotted line at T0, red dashed at the paper's bounds."""
    return _plot_errors(series, path, ("x_F", "y_F", "z_F"), transient_s, bounds or {},
                        "Formation position errors (T0 dotted, paper bound dashed)")


def plot_angle_errors(series: FormationSeries, path: str | Path, transient_s: float,
                      bounds: Mapping[str, Mapping[str, float]] | None = None) -> Path:
    """φ̃_F, θ̃_F, ψ̃_F and the rotation error angle rot (deg) vs t."""
    return _plot_errors(series, path, ("phi_F", "theta_F", "psi_F", "rot"), transient_s, bounds or {},
                        "Formation orientation errors (Euler; judge by rot near θ_F = ±90°)")


def plot_shape_errors(series: FormationSeries, path: str | Path, transient_s: float,
                      bounds: Mapping[str, Mapping[str, float]] | None = None) -> Path:
    """p̃_F, q̃_F (mm) and β̃_F (deg) vs t; for N > 3 also the largest error of a further robot's
    place in the formation frame, max_k |s̃_k| (mm)."""
    keys = ("p_F", "q_F", "beta_F") + ((FURTHER_KEY,) if series.robots > 3 else ())
    return _plot_errors(series, path, keys, transient_s, bounds or {}, "Formation shape errors")


def write_figures(folder: str | Path, series: FormationSeries, transient_s: float,
                  bounds: Mapping[str, Mapping[str, float]] | None = None, title: str = "") -> list[Path]:
    """The four PNG figures of FIGURES into folder."""
    folder = Path(folder)
    b = bounds or {}
    return [plot_path3d(series, folder / FIGURES[0], title=title),
            plot_position_errors(series, folder / FIGURES[1], transient_s, b),
            plot_angle_errors(series, folder / FIGURES[2], transient_s, b),
            plot_shape_errors(series, folder / FIGURES[3], transient_s, b)]
