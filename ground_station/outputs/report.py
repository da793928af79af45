"""Metrics and the report of a formation flight: report.json and report.md (docs/design.md §9).

Shared by `mlcs sim` and `mlcs fly`: everything takes a `FormationSeries` (plain arrays) and
plain dicts. Errors are measured after the transient T0 (`transient_s`): RMS and peak of |q̃| per
formation variable (metres or radians), of the rotation error angle `rot`, and of each robot's
position error |ξ_i − ξ_d,i|. A flight is judged on the vehicles' true positions wherever the
fleet knows them for at least 95 % of the mission ticks after T0 (always in `mlcs sim`; `mlcs
fly` when SITL vehicles publish their truth): `errors` then come from truth and
`errors_estimated` from what the ground station saw; otherwise both come from what it saw
(`errors_source` says which) and truth over fewer ticks is kept apart (`errors_truth_partial`).
Every figure's coverage of its ticks is reported and a judgement (`passed`, `ok`) needs 95 %
(ground_station.outputs.coverage). After a loss (on_loss) the errors are those of the robots that fly
(formation.flown), and are also given before and after the first loss.

report.json (tools read it; fields may be added, never renamed):
    {"mission": NAME, "duration_s": T, "transient_s": T0,
     "errors": {"x_F": {"rms": E, "peak": E}, … "beta_F": …, "rot": …},   (the whole mission after T0)
     "vehicles": {"1": {"position": {"rms": E, "peak": E}}, "2": …, "3": …},
     "errors_source": "truth" | "telemetry", "errors_estimated": {like errors},
     "vehicles_estimated": {like vehicles}, "truth_samples": N (of "samples", those with truth),
     "errors_truth_partial", "vehicles_truth_partial": {like errors, vehicles} or null,
     "coverage": {"ticks": N, "truth": F or null, "errors": {"x_F": F, …}, "vehicles": {"1": F, …}},
     "under_covered": ["x_F", "vehicle 2 after loss", …],
     "loss_mission_time_s": t or null, "errors_before_loss", "errors_after_loss": {like errors} or null,
     "vehicles_before_loss", "vehicles_after_loss", "coverage_before_loss", "coverage_after_loss",
     "paper": {"y_F": {"peak": 0.05}, …} or {},
     "passed": {"y_F.peak": true, …}, "ended": "completed" | reason, "ok": bool,
     "conditions": {…}, "samples": N, …}
The figures are ground_station.outputs.figures'; the run folder is ground_station.outputs.run_folder's.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ground_station.flight.series import FormationSeries
from ground_station.outputs.coverage import (
    COVERAGE_MIN,
    field_coverage,
    invalid_ticks,
    loss_time,
    short_of_minimum,
    truth_ticks,
)
from ground_station.outputs.run_log import write_json
from ground_station.planner.mission import MIN_SAMPLES_AFTER_TRANSIENT, Mission
from ground_station.planner.trajectory import VARIABLES, variables

ERROR_KEYS: tuple[str, ...] = VARIABLES + ("rot",)
"""Keys of report["errors"] for the paper's formation: the nine formation variables and the
rotation error angle (a formation of N > 3 adds x4_F … zN_F before "rot")."""

ANGLE_KEYS = frozenset({"phi_F", "theta_F", "psi_F", "beta_F", "rot"})
"""Error keys in radians (the others are metres)."""

LABELS = {
    "x_F": "x̃_F", "y_F": "ỹ_F", "z_F": "z̃_F", "phi_F": "φ̃_F", "theta_F": "θ̃_F", "psi_F": "ψ̃_F",
    "p_F": "p̃_F", "q_F": "q̃_F", "beta_F": "β̃_F", "rot": "rot",
}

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


def error_metrics(series: FormationSeries, transient_s: float, ticks: np.ndarray | None = None) -> dict[str, Any]:
    """{"errors": {key: {"rms", "peak"}}, "vehicles": {"1": {"position": {...}}, …}} after T0, or
    over the boolean mask `ticks` when given."""
    mask = after_transient(series, transient_s) if ticks is None else ticks
    errors = {v: _stats(series.q_tilde[mask, k]) for k, v in enumerate(variables(series.robots))}
    errors["rot"] = _stats(series.rot[mask])
    d = (series.xi - series.xi_d)[mask].reshape(-1, series.robots, 3)
    dist = np.linalg.norm(d, axis=2)
    vehicles = {str(i + 1): {"position": _stats(dist[:, i])} for i in range(series.robots)}
    return {"errors": errors, "vehicles": vehicles}


def estimated_series(series: FormationSeries) -> FormationSeries:
    """What the ground station saw (q_meas, ξ_meas) as a series of its own; the series itself
    when it has no truth beside it."""
    if series.q_meas is None or series.xi_meas is None:
        return series
    return FormationSeries(t=series.t, q_d=series.q_d, q=series.q_meas, xi_d=series.xi_d, xi=series.xi_meas)


def invalid_samples(series: FormationSeries, transient_s: float) -> int:
    """Samples after T0 whose formation error or positions are not finite where the flown slots
    define them (coverage.invalid_ticks)."""
    return invalid_ticks(series, after_transient(series, transient_s))


def truth_samples(series: FormationSeries, transient_s: float) -> int:
    """Samples after T0 with the true positions of every flown vehicle (0 without truth)."""
    return truth_ticks(series, after_transient(series, transient_s))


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


def _coverage(judged: FormationSeries, series: FormationSeries, ticks: np.ndarray) -> dict[str, Any]:
    """{"ticks": n, "truth": fraction or None (no truth), "errors": {…}, "vehicles": {…}} over
    `ticks`: the truth's of `series`, the errors' and vehicles' of the `judged` one."""
    n = int(ticks.sum())
    truth = truth_ticks(series, ticks) / n if series.xi_meas is not None and n else None
    return {"ticks": n, "truth": truth, **field_coverage(judged, ticks)}


def _loss_split(judged: FormationSeries, series: FormationSeries, after: np.ndarray) -> dict[str, Any]:
    """errors, vehicles and coverage before and after the first loss (on_loss: a slot no longer
    flown); None without a loss, when `errors` is all of it."""
    t_loss = loss_time(series)
    before = None if t_loss is None else after & (series.t < t_loss)
    out: dict[str, Any] = {"loss_mission_time_s": t_loss}
    for part, ticks in (("before_loss", before), ("after_loss", None if before is None else after & ~before)):
        metrics = {"errors": None, "vehicles": None} if ticks is None else error_metrics(judged, 0.0, ticks)
        out[f"errors_{part}"], out[f"vehicles_{part}"] = metrics["errors"], metrics["vehicles"]
        out[f"coverage_{part}"] = None if ticks is None else _coverage(judged, series, ticks)
    return out


def _under_covered(report: Mapping[str, Any]) -> list[str]:
    """Every figure of the judged source below COVERAGE_MIN, in the whole flight or either part."""
    out = short_of_minimum(report["coverage"])
    for part in ("before_loss", "after_loss"):
        if report[f"coverage_{part}"] is not None:
            out += [f"{f} {part.replace('_', ' ')}" for f in short_of_minimum(report[f"coverage_{part}"])]
    return out


def build_report(mission: str, series: FormationSeries, transient_s: float, *,
                 duration_s: float | None = None, paper: Mapping[str, Any] | None = None,
                 conditions: Mapping[str, Any] | None = None, ended: str = "completed",
                 extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The report.json dict (shape in the module doc). duration_s defaults to the last sample.

    The errors come from truth only where it covers COVERAGE_MIN of the ticks after T0 (what it
    gives over fewer is kept as errors_truth_partial); `passed` and `ok` need the errors' source
    to cover as much, before and after a loss too (ground_station.outputs.coverage)."""
    seen = estimated_series(series)
    after = after_transient(series, transient_s)
    samples, n_truth = int(after.sum()), truth_samples(series, transient_s)
    by_truth = series.xi_meas is not None and samples > 0 and n_truth >= COVERAGE_MIN * samples
    judged = series if by_truth else seen
    metrics, estimated = error_metrics(judged, transient_s), error_metrics(seen, transient_s)
    partial = error_metrics(series, transient_s) if n_truth and not by_truth else {"errors": None, "vehicles": None}
    coverage = _coverage(judged, series, after)
    bounds = paper_bounds(paper)
    passed = {key: ok and (coverage["errors"].get(key.split(".")[0]) or 0.0) >= COVERAGE_MIN
              for key, ok in check_bounds(metrics["errors"], bounds).items()}
    invalid = invalid_samples(judged, transient_s)
    if duration_s is None:
        duration_s = float(series.t[-1]) if len(series) else 0.0
    report: dict[str, Any] = {
        "mission": mission,
        "duration_s": float(duration_s),
        "transient_s": float(transient_s),
        "errors": metrics["errors"],
        "vehicles": metrics["vehicles"],
        "errors_source": "truth" if by_truth else "telemetry",
        "errors_estimated": estimated["errors"],
        "vehicles_estimated": estimated["vehicles"],
        "errors_truth_partial": partial["errors"],
        "vehicles_truth_partial": partial["vehicles"],
        "paper": bounds,
        "passed": passed,
        "ended": ended,
        "ok": False,                                       # below, once every coverage is known
        "conditions": dict(conditions or {}),
        "samples": samples,
        "invalid_samples": invalid,
        "truth_samples": n_truth,
        "coverage": coverage,
        **_loss_split(judged, series, after),
    }
    report["under_covered"] = _under_covered(report)
    report["ok"] = (ended == "completed" and all(passed.values()) and not report["under_covered"]
                    and samples - invalid >= MIN_SAMPLES_AFTER_TRANSIENT)
    report.update(extra or {})
    return report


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


def _percent(fraction: float | None) -> str:
    return "—" if fraction is None else f"{100.0 * fraction:.1f} %"


def _coverage_line(report: Mapping[str, Any]) -> list[str]:
    """The status block's coverage: of truth, the lowest of the errors' fields, what falls short."""
    cov = report.get("coverage")
    if not cov:
        return []
    fields = [f for group in ("errors", "vehicles") for f in cov[group].values() if f is not None]
    line = (f"- **Coverage** of the {cov['ticks']} mission ticks after T0: truth {_percent(cov['truth'])}"
            f"; every error at least {_percent(min(fields) if fields else None)}")
    under = report.get("under_covered")
    if under:
        line += f" — below {COVERAGE_MIN:.0%}, so not judged OK: {', '.join(under)}"
    return [line]


def _source_note(report: Mapping[str, Any]) -> list[str]:
    """Where the errors come from, and why (nothing for a report older than errors_source)."""
    source = report.get("errors_source")
    if source is None:
        return []
    n, samples = report.get("truth_samples", "?"), report.get("samples", "?")
    truth = (report.get("coverage") or {}).get("truth")
    if source == "truth":
        return [f"Measured on the vehicles' true positions (truth at {n} of {samples} ticks, {_percent(truth)}); "
                "the ground station's own view follows below.", ""]
    if report.get("errors_truth_partial"):
        return [f"Measured on what the ground station saw (telemetry): the truth covered only {_percent(truth)} "
                f"of the mission ticks after T0 ({n} of {samples}), below the {COVERAGE_MIN:.0%} it needs to "
                "judge the flight; its figures over those ticks alone (report.json's `errors_truth_partial`) "
                "follow below.", ""]
    return ["Measured on what the ground station saw (telemetry): no ground truth was available.", ""]


def _error_table(errors: Mapping[str, Any], paper: Mapping[str, Any], passed: Mapping[str, bool]) -> list[str]:
    lines = ["| variable | RMS | peak | paper bound (peak) | within bound |", "|---|---|---|---|---|"]
    for key in [*VARIABLES, *(k for k in errors if k not in ERROR_KEYS), "rot"]:
        e = errors.get(key, {})
        bound = paper.get(key, {}).get("peak")
        ok = passed.get(f"{key}.peak")
        lines.append(f"| {LABELS.get(key, key)} ({key}) | {format_error(key, e.get('rms'))} | "
                     f"{format_error(key, e.get('peak'))} | "
                     f"{format_error(key, bound) if bound is not None else ''} | "
                     f"{'' if ok is None else ('yes' if ok else '**no**')} |")
    return lines


def _robot_table(vehicles: Mapping[str, Any], estimated: Mapping[str, Any] | None = None) -> list[str]:
    """|ξ_i − ξ_d,i| per robot; beside it what the ground station saw, when `estimated` is given."""
    if estimated is None:
        lines = ["| robot | RMS | peak |", "|---|---|---|"]
    else:
        lines = ["| robot | RMS | peak | RMS (estimated) | peak (estimated) |", "|---|---|---|---|---|"]
    for rid, v in vehicles.items():
        p = v.get("position", {})
        row = f"| {rid} | {format_error('x_F', p.get('rms'))} | {format_error('x_F', p.get('peak'))} |"
        if estimated is not None:
            e = estimated.get(rid, {}).get("position", {})
            row += f" {format_error('x_F', e.get('rms'))} | {format_error('x_F', e.get('peak'))} |"
        lines.append(row)
    return lines


LOSS_NOTE = (
    "After a loss (`on_loss`) the errors are those of the robots that fly: a slot dropped, or still "
    "being taken by a spare, is left out (NaN), never placed on its desired position; the pose is the "
    "triangle's while robots 1–3 fly, otherwise fitted to every flown robot, and p_F, q_F only where "
    "both robots of that side fly. `errors` above is the whole mission after T0; here it is split at "
    "the first loss.")


def _loss_sections(report: Mapping[str, Any], paper: Mapping[str, Any]) -> list[str]:
    """The errors before and after the first loss, each with its ticks and coverage."""
    t_loss = report.get("loss_mission_time_s")
    if t_loss is None:
        return []
    lines = ["", f"## Before and after the first loss (mission time {t_loss:.2f} s)", "", LOSS_NOTE]
    for part, title in (("before_loss", "Before the loss"), ("after_loss", "After the loss")):
        cov = report.get(f"coverage_{part}") or {}
        fields = [f for group in ("errors", "vehicles") for f in (cov.get(group) or {}).values() if f is not None]
        errors = report.get(f"errors_{part}") or {}
        lines += ["", f"### {title}: {cov.get('ticks', 0)} ticks after T0, every error covering at least "
                  f"{_percent(min(fields) if fields else None)}", "",
                  *_error_table(errors, paper, check_bounds(errors, paper)), "",
                  *_robot_table(report.get(f"vehicles_{part}") or {})]
    return lines


def _error_sections(report: Mapping[str, Any], paper: Mapping[str, Any]) -> list[str]:
    """The formation and robot errors: the judged ones, what the ground station saw beside truth,
    partial truth apart, and the split at a loss."""
    truth = report.get("errors_source") == "truth"
    estimated = report.get("errors_estimated")
    lines = ["## Formation errors after T0" + (" (ground truth)" if truth else ""), "",
             *_source_note(report), *_error_table(report["errors"], paper, report.get("passed", {}))]
    lines += ["", "Positions and shape lengths in mm, angles in degrees (report.json: metres and "
              "radians). `rot` is the angle of R_dᵀR; near θ_F = ±90° the split of a rotation "
              "between φ_F and ψ_F is unobservable, so judge orientation by `rot` there.", ""]
    if truth and estimated:
        lines += ["## Formation errors after T0 as the ground station saw them (estimated)", "",
                  *_error_table(estimated, paper, check_bounds(estimated, paper)), ""]
    partial = report.get("errors_truth_partial")
    if partial:
        lines += [f"## Formation errors on the partial truth ({report.get('truth_samples')} of "
                  f"{report.get('samples')} ticks after T0; not a judgement of the flight)", "",
                  *_error_table(partial, paper, {}), "",
                  *_robot_table(report.get("vehicles_truth_partial") or {}), ""]
    lines += ["## Robot position errors |ξ_i − ξ_d,i| after T0", "",
              *_robot_table(report.get("vehicles", {}), report.get("vehicles_estimated") or {} if truth else None)]
    return lines + _loss_sections(report, paper)


def render_markdown(report: Mapping[str, Any], figures: list[str] | tuple[str, ...] = (),
                    transient_note: str = DEFAULT_TRANSIENT_NOTE, description: str = "") -> str:
    """Human-readable report: status, conditions, error table with the paper's bounds, figures."""
    paper = report.get("paper", {})
    lines = [f"# Formation flight report: {report['mission']}", ""]
    if description:
        lines += [description, ""]
    status = "OK" if report.get("ok") else "NOT OK"
    lines += [f"- **Status:** {status} — ended: {report.get('ended')}",
              f"- **Mission time flown:** {report['duration_s']:.2f} s; metrics over t ≥ T0 = "
              f"{report['transient_s']:.2f} s ({report.get('samples', '?')} samples"
              + (f", {report['invalid_samples']} of them invalid: no finite error or position"
                 if report.get("invalid_samples") else "") + ")", *_coverage_line(report), ""]
    lines += ["## How T0 is chosen", "", transient_note, ""]
    cond = report.get("conditions") or {}
    if cond:
        lines += ["## Conditions", "", "| condition | value |", "|---|---|", *_fmt_conditions(cond), ""]
    lines += _error_sections(report, paper)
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


def write_report(folder: str | Path, report: Mapping[str, Any], figures: list[str] | tuple[str, ...] = (), *,
                 transient_note: str = DEFAULT_TRANSIENT_NOTE, description: str = "") -> dict[str, Path]:
    """report.json and report.md (which shows `figures`, PNG names in folder) into folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = {"report.json": write_json(folder / "report.json", dict(report))}
    md = folder / "report.md"
    md.write_text(render_markdown(report, figures, transient_note, description) + "\n", encoding="utf-8")
    out["report.md"] = md
    return out


def transient_note(mission: Mission) -> str:
    """How T0 was chosen: the comment block above `transient_s` in the mission file, if any."""
    try:
        lines = Path(mission.source).read_text(encoding="utf-8").splitlines()
    except OSError:
        return DEFAULT_TRANSIENT_NOTE
    for k, line in enumerate(lines):
        if re.match(r"\s*transient_s\s*=", line):
            comments = []
            j = k - 1
            while j >= 0 and lines[j].lstrip().startswith("#"):
                comments.insert(0, lines[j].lstrip()[1:].strip())
                j -= 1
            inline = line.split("#", 1)[1].strip() if "#" in line else ""
            text = " ".join(c for c in comments + [inline] if c)
            if text:
                return (f"T0 = {mission.transient_s:g} s is the mission file's `transient_s`; the file "
                        f"says: “{text}”")
    return DEFAULT_TRANSIENT_NOTE
