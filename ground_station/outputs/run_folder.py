"""The one run-folder writer: what `mlcs sim` and `mlcs fly` leave behind (docs/design.md §9).

    timeseries.csv / .npz   one row per formation-layer tick (run_log.FormationSeries)
    report.json, report.md  metrics after T0 beside the paper's bounds, how the run ended
    *.png                   the paper-style figures (only when the mission produced samples)
    events.json, ended.txt  every event with its time; the reason the run ended
    phase                   the current phase while flying (PhaseFile), for tools and tests
(`mlcs fly` adds one MAVLink .tlog per vehicle.)
Complete whatever the ending: a run aborted before the mission still has its report, with
null errors, and its events.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ground_station.flight.observer import FlightEvent, FlightObserver
from ground_station.flight.recorder import FlightOutcome
from ground_station.outputs.figures import write_figures
from ground_station.outputs.report import build_report, transient_note, write_report
from ground_station.outputs.run_log import write_json, write_timeseries
from ground_station.planner.mission import Mission


class PhaseFile(FlightObserver):
    """The run folder's `phase` file holds the current phase: what a tool or a test outside the
    process waits on (e.g. the mission phase before it interrupts the flight)."""

    def __init__(self, run_dir: Path) -> None:
        self.path = Path(run_dir) / "phase"

    def on_event(self, event: FlightEvent) -> None:
        if event.kind == "phase":
            self.path.write_text(event.phase + "\n")


def write_run(folder: str | Path, mission: Mission, outcome: FlightOutcome, conditions: Mapping[str, Any],
              extra: Mapping[str, Any] | None = None, plots: bool = True) -> dict[str, Path]:
    """Write the run folder; returns {file name: path}. plots=False leaves the figures out (they
    cost seconds; `mlcs plot` draws them later from the time series)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    series = outcome.series
    files = {p.name: p for p in write_timeseries(folder, series)}
    files["events.json"] = write_json(folder / "events.json", outcome.events)
    report = build_report(
        mission.name, series, mission.transient_s, duration_s=outcome.duration_s,
        paper=mission.paper_peak_error_m, conditions=conditions, ended=outcome.ended,
        extra={
            "source": mission.source,
            "requested_duration_s": outcome.requested_duration_s,
            "min_separation": {"limit_m": mission.min_separation_m, **outcome.min_separation},
            "phases": outcome.phases,
            "events": [{"t_s": e["t"], **{k: v for k, v in e.items() if k != "t"}} for e in outcome.events],
            "landed": outcome.landed,
            "on_link_loss": str(mission.on_link_loss),
            "vehicles_lost": outcome.lost,
            "pads": outcome.pads,
            "assignment": outcome.assignment,
            "on_loss": mission.on_loss,
            "reshapes": outcome.reshapes,
            "mission_start_s": outcome.mission_start_s,
            "performance": outcome.performance,
            **(extra or {}),
        })
    figures = write_figures(folder, series, mission.transient_s, report["paper"],
                            title=f"{mission.name}: 3-D path") if len(series) and plots else []
    files.update({p.name: p for p in figures})
    files.update(write_report(folder, report, [p.name for p in figures], transient_note=transient_note(mission),
                              description=mission.description))
    ended = folder / "ended.txt"
    ended.write_text(outcome.ended + "\n", encoding="utf-8")
    files["ended.txt"] = ended
    return files
