"""Metrics and paper-style figures of a formation flight (DESIGN §9).

Shared by `mlcs sim` and `mlcs fly`: everything takes a `FormationSeries` (plain arrays) and
plain dicts. Errors are measured after the transient T0 (`transient_s`): RMS and peak of |q̃| per
formation variable (metres or radians), of the rotation error angle `rot`, and of each robot's
position error |ξ_i − ξ_d,i|.

report.json (tools read it; fields may be added, never renamed):
    {"mission": NAME, "duration_s": T, "transient_s": T0,
     "errors": {"x_F": {"rms": E, "peak": E}, … "beta_F": …, "rot": …},
     "vehicles": {"1": {"position": {"rms": E, "peak": E}}, "2": …, "3": …},
     "paper": {"y_F": {"peak": 0.05}, …} or {},
     "passed": {"y_F.peak": true, …}, "ended": "completed" | reason, "ok": bool,
     "conditions": {…}, "samples": N, …}
Figures (PNG, matplotlib Agg): path3d.png, position_errors.png, angle_errors.png, shape_errors.png.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ground_station.planner.trajectory import VARIABLES  # noqa: E402
from ground_station.run_log import FormationSeries, write_json  # noqa: E402

ERROR_KEYS: tuple[str, ...] = VARIABLES + ("rot",)
"""Keys of report["errors"]: the nine formation variables and the rotation error angle."""

ANGLE_KEYS = frozenset({"phi_F", "theta_F", "psi_F", "beta_F", "rot"})
"""Error keys in radians (the others are metres)."""

LABELS = {
    "x_F": "x̃_F", "y_F": "ỹ_F", "z_F": "z̃_F", "phi_F": "φ̃_F", "theta_F": "θ̃_F", "psi_F": "ψ̃_F",
    "p_F": "p̃_F", "q_F": "q̃_F", "beta_F": "β̃_F", "rot": "rot",
}

FIGURES = ("path3d.png", "position_errors.png", "angle_errors.png", "shape_errors.png")

ROBOT_COLOURS = ("tab:red", "tab:green", "tab:blue")

DEFAULT_TRANSIENT_NOTE = (
    "T0 is the mission file's `transient_s`. The formation starts at rest on q_d(0) (or, without an "
    "assembly phase, wherever take-off left it) while the mission may ask for motion from t = 0, so "
    "the first seconds measure the start transient of the control loops (formation gain K1·K2 ≈ "
    "1/s on top of the ≈ 1 s ArDrone attitude lag), not tracking; T0 is several of those time "
    "constants."
)


# --------------------------------------------------------------------------------------------
# metrics


def _stats(values: np.ndarray) -> dict[str, float]:
    v = np.abs(np.asarray(values, dtype=float))
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"rms": math.nan, "peak": math.nan}
    return {"rms": float(np.sqrt(np.mean(v * v))), "peak": float(v.max())}


def after_transient(series: FormationSeries, transient_s: float) -> np.ndarray:
    """Boolean mask of the samples used for metrics: t ≥ T0."""
    return series.t >= transient_s - 1e-9


def error_metrics(series: FormationSeries, transient_s: float) -> dict[str, Any]:
    """{"errors": {key: {"rms", "peak"}}, "vehicles": {"1": {"position": {...}}, …}} after T0."""
    mask = after_transient(series, transient_s)
    errors = {v: _stats(series.q_tilde[mask, k]) for k, v in enumerate(VARIABLES)}
    errors["rot"] = _stats(series.rot[mask])
    d = (series.xi - series.xi_d)[mask].reshape(-1, 3, 3)
    dist = np.linalg.norm(d, axis=2)
    vehicles = {str(i + 1): {"position": _stats(dist[:, i])} for i in range(3)}
    return {"errors": errors, "vehicles": vehicles}


def paper_bounds(peak_errors: Mapping[str, Any] | None) -> dict[str, dict[str, float]]:
    """Normalise bounds to {key: {"peak": b} or {"rms": b, …}}; a bare number is a peak bound
    (Mission.paper_peak_error_m gives {"y_F": 0.05, …})."""
    out: dict[str, dict[str, float]] = {}
    for key, val in (peak_errors or {}).items():
        out[key] = {k: float(b) for k, b in val.items()} if isinstance(val, Mapping) else {"peak": float(val)}
    return out


def check_bounds(errors: Mapping[str, Mapping[str, float]],
                 bounds: Mapping[str, Mapping[str, float]]) -> dict[str, bool]:
    """{"y_F.peak": errors.y_F.peak < bound, …}; a missing or NaN error fails."""
    passed = {}
    for key, kinds in bounds.items():
        for kind, bound in kinds.items():
            val = errors.get(key, {}).get(kind, math.nan)
            passed[f"{key}.{kind}"] = bool(math.isfinite(val) and val < bound)
    return passed


def build_report(mission: str, series: FormationSeries, transient_s: float, *,
                 duration_s: float | None = None, paper: Mapping[str, Any] | None = None,
                 conditions: Mapping[str, Any] | None = None, ended: str = "completed",
                 extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The report.json dict (shape in the module doc). duration_s defaults to the last sample."""
    metrics = error_metrics(series, transient_s)
    bounds = paper_bounds(paper)
    passed = check_bounds(metrics["errors"], bounds)
    if duration_s is None:
        duration_s = float(series.t[-1]) if len(series) else 0.0
    report: dict[str, Any] = {
        "mission": mission,
        "duration_s": float(duration_s),
        "transient_s": float(transient_s),
        "errors": metrics["errors"],
        "vehicles": metrics["vehicles"],
        "paper": bounds,
        "passed": passed,
        "ended": ended,
        "ok": ended == "completed" and all(passed.values()),
        "conditions": dict(conditions or {}),
        "samples": int(after_transient(series, transient_s).sum()),
    }
    report.update(extra or {})
    return report


# --------------------------------------------------------------------------------------------
# figures


def _mark_transient(ax: plt.Axes, transient_s: float) -> None:
    ax.axvline(transient_s, color="0.5", linestyle=":", linewidth=1.0)


def plot_path3d(series: FormationSeries, path: str | Path, snapshots: int = 6,
                title: str = "") -> Path:
    """3-D paths of the three robots (solid) and their desired paths (dashed), with the desired
    (black dashed) and actual (coloured) triangles at `snapshots` evenly spaced times."""
    fig = plt.figure(figsize=(7.5, 6.5))
    ax = fig.add_subplot(projection="3d")
    xi = series.xi.reshape(-1, 3, 3)
    xd = series.xi_d.reshape(-1, 3, 3)
    for i in range(3):
        ax.plot(xd[:, i, 0], xd[:, i, 1], xd[:, i, 2], "--", color="0.6", linewidth=0.8)
        ax.plot(xi[:, i, 0], xi[:, i, 1], xi[:, i, 2], color=ROBOT_COLOURS[i], linewidth=1.2,
                label=f"robot {i + 1}")
    n = len(series)
    if n:
        for k in np.linspace(0, n - 1, max(2, snapshots)).round().astype(int):
            tri_d = np.vstack((xd[k], xd[k][:1]))
            ax.plot(tri_d[:, 0], tri_d[:, 1], tri_d[:, 2], "k--", linewidth=0.9)
            if np.all(np.isfinite(xi[k])):
                tri = np.vstack((xi[k], xi[k][:1]))
                ax.plot(tri[:, 0], tri[:, 1], tri[:, 2], color="tab:orange", linewidth=1.0)
            for i in range(3):
                ax.scatter(*xi[k, i], color=ROBOT_COLOURS[i], s=12)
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
    for ax, key in zip(np.atleast_1d(axes), keys):
        angle = key in ANGLE_KEYS
        scale, unit = (180.0 / math.pi, "deg") if angle else (1000.0, "mm")
        y = series.rot if key == "rot" else series.q_tilde[:, VARIABLES.index(key)]
        ax.plot(series.t, y * scale, linewidth=0.9)
        _mark_transient(ax, transient_s)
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
        ax.set_ylabel(f"{LABELS[key]} [{unit}]")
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
    """p̃_F, q̃_F (mm) and β̃_F (deg) vs t."""
    return _plot_errors(series, path, ("p_F", "q_F", "beta_F"), transient_s, bounds or {},
                        "Formation shape errors")


def write_figures(folder: str | Path, series: FormationSeries, transient_s: float,
                  bounds: Mapping[str, Mapping[str, float]] | None = None, title: str = "") -> list[Path]:
    """The four PNG figures of FIGURES into folder."""
    folder = Path(folder)
    b = bounds or {}
    return [plot_path3d(series, folder / FIGURES[0], title=title),
            plot_position_errors(series, folder / FIGURES[1], transient_s, b),
            plot_angle_errors(series, folder / FIGURES[2], transient_s, b),
            plot_shape_errors(series, folder / FIGURES[3], transient_s, b)]


# --------------------------------------------------------------------------------------------
# report.md


def format_error(key: str, value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    if key in ANGLE_KEYS:
        return f"{math.degrees(value):.3f}°"
    return f"{1000.0 * value:.2f} mm"


def _fmt_conditions(cond: Mapping[str, Any]) -> list[str]:
    rows = []
    for k, v in cond.items():
        if isinstance(v, Mapping):
            v = ", ".join(f"{a} = {b}" for a, b in v.items())
        rows.append(f"| {k} | {v} |")
    return rows


def render_markdown(report: Mapping[str, Any], figures: list[str] | tuple[str, ...] = FIGURES,
                    transient_note: str = DEFAULT_TRANSIENT_NOTE, description: str = "") -> str:
    """Human-readable report: status, conditions, error table with the paper's bounds, figures."""
    paper = report.get("paper", {})
    passed = report.get("passed", {})
    lines = [f"# Formation flight report: {report['mission']}", ""]
    if description:
        lines += [description, ""]
    status = "OK" if report.get("ok") else "NOT OK"
    lines += [f"- **Status:** {status} — ended: {report.get('ended')}",
              f"- **Mission time flown:** {report['duration_s']:.2f} s; metrics over t ≥ T0 = "
              f"{report['transient_s']:.2f} s ({report.get('samples', '?')} samples)", ""]
    lines += ["## How T0 is chosen", "", transient_note, ""]
    cond = report.get("conditions") or {}
    if cond:
        lines += ["## Conditions", "", "| condition | value |", "|---|---|", *_fmt_conditions(cond), ""]
    lines += ["## Formation errors after T0", "",
              "| variable | RMS | peak | paper bound (peak) | within bound |", "|---|---|---|---|---|"]
    for key in ERROR_KEYS:
        e = report["errors"].get(key, {})
        bound = paper.get(key, {}).get("peak")
        ok = passed.get(f"{key}.peak")
        lines.append(f"| {LABELS[key]} ({key}) | {format_error(key, e.get('rms'))} | {format_error(key, e.get('peak'))} | "
                     f"{format_error(key, bound) if bound is not None else ''} | "
                     f"{'' if ok is None else ('yes' if ok else '**no**')} |")
    lines += ["", "Positions and shape lengths in mm, angles in degrees (report.json: metres and "
              "radians). `rot` is the angle of R_dᵀR; near θ_F = ±90° the split of a rotation "
              "between φ_F and ψ_F is unobservable, so judge orientation by `rot` there.", ""]
    lines += ["## Robot position errors |ξ_i − ξ_d,i| after T0", "", "| robot | RMS | peak |", "|---|---|---|"]
    for rid, v in report.get("vehicles", {}).items():
        p = v.get("position", {})
        lines.append(f"| {rid} | {format_error('x_F', p.get('rms'))} | {format_error('x_F', p.get('peak'))} |")
    sep = report.get("min_separation")
    if sep:
        lines += ["", "## Separation", "",
                  f"Closest measured approach: {format_error('x_F', sep.get('distance_m'))} (pair {sep.get('pair')}, "
                  f"t = {sep.get('t_s')} s, phase {sep.get('phase')}); limit {format_error('x_F', sep.get('limit_m'))}."]
    if report.get("phases"):
        lines += ["", "## Phases (simulation/flight time)", "", "| phase | start [s] | end [s] |", "|---|---|---|"]
        lines += [f"| {ph['name']} | {ph['start_s']:.2f} | {ph['end_s']:.2f} |" for ph in report["phases"]]
    if report.get("events"):
        lines += ["", "## Events", ""]
        lines += [f"- t = {ev.get('t_s')} s, {ev.get('kind')}: {ev.get('message')}" for ev in report["events"]]
    perf = report.get("performance")
    if perf:
        lines += ["", "## Performance", "", ", ".join(f"{k} = {v}" for k, v in perf.items())]
    lines += ["", "## Figures", ""]
    for f in figures:
        lines += [f"![{f}]({f})", ""]
    return "\n".join(lines)


def write_report(folder: str | Path, report: Mapping[str, Any], series: FormationSeries, *,
                 transient_note: str = DEFAULT_TRANSIENT_NOTE, description: str = "") -> dict[str, Path]:
    """report.json, report.md and the four figures into folder; returns {name: path}."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figs = write_figures(folder, series, report["transient_s"], report.get("paper", {}),
                         title=f"{report['mission']}: 3-D path")
    out = {p.name: p for p in figs}
    out["report.json"] = write_json(folder / "report.json", dict(report))
    md = folder / "report.md"
    md.write_text(render_markdown(report, [p.name for p in figs], transient_note, description) + "\n",
                  encoding="utf-8")
    out["report.md"] = md
    return out
