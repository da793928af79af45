"""One recorder for both fleets: what a flight leaves behind for its run folder.

It keeps the mission's formation time series, the events, the phases with their times and the
closest approach of any two vehicles; `outcome()` hands them over as a `FlightOutcome`, which
`run_folder.write_run` turns into the run folder (docs/design.md §9).
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
from dataclasses import dataclass, field

import numpy as np

from ground_station.flight.observer import FlightEvent, FlightObserver, MissionTick
from ground_station.flight.series import FormationSeries
from ground_station.formation.flown import flown_formation
from ground_station.formation.layer import FormationLayer


@dataclass
class FlightOutcome:
    """How a flight went. `ended` is "completed" or the reason it stopped; times are flight
    time except the series' t (mission time) and `duration_s` (mission time flown)."""

    ended: str
    landed: bool
    series: FormationSeries
    events: list[dict] = field(default_factory=list)
    phases: list[dict] = field(default_factory=list)
    lost: list[dict] = field(default_factory=list)
    min_separation: dict = field(default_factory=dict)
    pads: list[list[float]] = field(default_factory=list)
    mission_start_s: float | None = None
    duration_s: float = 0.0
    requested_duration_s: float = 0.0
    performance: dict = field(default_factory=dict)
    assignment: dict = field(default_factory=dict)    # robot number -> the sysid that flew it
    reshapes: list[dict] = field(default_factory=list)  # on_loss: each time the formation went on without vehicles

    @property
    def completed(self) -> bool:
        return self.ended == "completed"


_BLOCKS = ("q_d", "q", "xi_d", "xi", "q_meas", "xi_meas", "sp_vel", "sp_acc")   # 3N floats each, after t


class FlightRecorder(FlightObserver):
    """Collects a flight as it happens (the flight sequence feeds it).

    The time series goes to an anonymous temporary file, one float64 row per mission tick, not
    into memory: a long flight would otherwise grow the ground station tick by tick
    (benchmarks/soak.py measures its memory); it is read back once, by series()."""

    def __init__(self, width: int = 9) -> None:
        """`width`: 3N, the floats of each block (the formation's variables)."""
        self._width = width
        self._no_values = np.full(width, np.nan)
        self._file = tempfile.TemporaryFile(prefix="mlcs-series-")
        self._ticks = 0
        self._has_truth = False
        self.events: list[FlightEvent] = []
        self.phases: list[dict] = []
        self.closest: dict = {"distance_m": math.inf, "pair": None, "t_s": None, "phase": None}

    def on_event(self, event: FlightEvent) -> None:
        self.events.append(event)
        if event.kind == "phase":
            self._close_phase(event.t)
            self.phases.append({"name": event.phase, "start_s": round(event.t, 4), "end_s": None})

    def _close_phase(self, t: float) -> None:
        if self.phases and self.phases[-1]["end_s"] is None:
            self.phases[-1]["end_s"] = round(t, 4)

    def separation(self, t: float, phase: str, distance: float, pair: tuple[int, int]) -> None:
        """A measured closest pair at a control tick; the closest of the flight is kept."""
        if distance < self.closest["distance_m"]:
            self.closest = {"distance_m": distance, "pair": list(pair), "t_s": round(t, 4), "phase": phase}

    def on_mission_tick(self, tick: MissionTick) -> None:
        """With truth, the series' q and ξ are the true ones and what the layer saw is kept
        beside (q_meas, xi_meas); a tick without truth in a flight that has it elsewhere is NaN
        in q and ξ (never what the layer saw in truth's place); without any, q and ξ are what the
        layer saw."""
        cmd, none = tick.command, self._no_values
        if tick.truth is not None:
            self._has_truth = True
        truth = tick.truth if tick.truth is not None else none
        q_true = tick.q_true if tick.q_true is not None else none
        blocks = (tick.q_d, q_true, cmd.xi_d, truth, tick.q, tick.xi, cmd.xi_dot_r, cmd.xi_ddot_ff)
        row = np.concatenate(([tick.t], *(np.asarray(b, dtype=float).reshape(self._width) for b in blocks)))
        self._file.write(row.tobytes())
        self._ticks += 1

    def series(self) -> FormationSeries:
        self._file.flush()
        self._file.seek(0)
        w = self._width
        data = np.frombuffer(self._file.read(), dtype=float).reshape(self._ticks, 1 + w * len(_BLOCKS))
        self._file.seek(0, 2)
        cols = {name: data[:, 1 + w * k:1 + w * (k + 1)].copy() for k, name in enumerate(_BLOCKS)}
        if not self._has_truth:
            cols["q"], cols["xi"] = cols.pop("q_meas"), cols.pop("xi_meas")
        return FormationSeries(t=data[:, 0].copy(), **cols)

    def outcome(self, ended: str, landed: bool, t_end: float, **extra: object) -> FlightOutcome:
        self._close_phase(t_end)
        closest = dict(self.closest)
        if not math.isfinite(closest["distance_m"]):
            closest["distance_m"] = None
        series = self.series()
        return FlightOutcome(ended=ended, landed=landed, series=series,
                             events=[e.as_dict() for e in self.events], phases=self.phases,
                             min_separation=closest,
                             duration_s=float(series.t[-1]) if len(series) else 0.0, **extra)  # type: ignore[arg-type]


def with_truth(outcome: FlightOutcome, truth: np.ndarray | None, performance: dict[str, object],
               layer: FormationLayer) -> FlightOutcome:
    """The outcome judged on truth that came in beside the flight (`mlcs fly` with SITL
    vehicles): truth (N, n, 3) at each mission tick, NaN where unknown, becomes the series' ξ
    and its formation q, what the layer saw is kept as q_meas, ξ_meas — as the recorder does with
    truth known at the tick, and as there a slot nobody flew at a tick (NaN ξ_d, on_loss) is left
    out of ξ and of q, which the robots that flew alone define (formation.flown). `performance`
    (how the truth was found) joins the outcome's; the series stays as it is without truth, or
    when it has truth already."""
    series = outcome.series
    outcome = dataclasses.replace(outcome, performance={**outcome.performance, **performance})
    if truth is None or series.q_meas is not None or not len(series) or not np.isfinite(truth).any():
        return outcome
    n = series.robots
    flown = np.isfinite(series.xi_d).reshape(len(series), n, 3).all(axis=2)
    xi = np.where(np.repeat(flown, 3, axis=1), np.asarray(truth, dtype=float).reshape(len(series), 3 * n), np.nan)
    q = np.full_like(xi, np.nan)
    for k in range(len(series)):          # NaN where truth is missing or its triangle is degenerate
        j = int(round(series.t[k] / layer.dt))
        q[k] = flown_formation(xi[k], flown[k], layer.q_d[j], layer.xi_d[j])
    judged = FormationSeries(t=series.t, q_d=series.q_d, q=q, xi_d=series.xi_d, xi=xi, q_meas=series.q,
                             xi_meas=series.xi, sp_vel=series.sp_vel, sp_acc=series.sp_acc)
    return dataclasses.replace(outcome, series=judged)
