"""What a report's figures stand on: which mission ticks, split where, and how many of them each
figure has a value for (docs/design.md §9).

The ticks are the mission ticks after T0 the metrics are taken over: the series' rows with
t ≥ T0, one per mission tick flown (a tick skipped as late, or not flown while everyone held
under on_link_loss = "wait", has no row and is not counted). A figure's coverage is the fraction
of them where it is finite, counted only over the ticks where the flown slots define it
(formation.flown.defined_variables): a slot deliberately not flown after a loss (dropped, or a
spare still on its way into it: NaN ξ_d in the series) leaves its variables out of the count
instead of counting them missing. Below COVERAGE_MIN a figure is not a judgement of the flight:
truth that covers less does not judge it, and errors that cover less fail `ok`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ground_station.flight.series import FormationSeries
from ground_station.formation.flown import defined_variables
from ground_station.planner.trajectory import variables

COVERAGE_MIN = 0.95
"""The fraction of its ticks a source (truth, or what the ground station saw) must cover."""

BoolArray = NDArray[np.bool_]


def flown_slots(series: FormationSeries) -> BoolArray:
    """(T, N) whether each slot was flown at each tick: a robot nobody flies has no ξ_d."""
    return np.isfinite(series.xi_d).reshape(len(series), series.robots, 3).all(axis=2)


def loss_time(series: FormationSeries) -> float | None:
    """Mission time of the first tick with a slot not flown (the first on_loss reshape), or None."""
    lost = ~flown_slots(series).all(axis=1)
    return float(series.t[np.argmax(lost)]) if lost.any() else None


def truth_ticks(series: FormationSeries, ticks: BoolArray) -> int:
    """How many of `ticks` have the true position of every flown robot (0 without truth)."""
    if series.xi_meas is None:
        return 0
    return int((_flown_positions_known(series, flown_slots(series)) & ticks).sum())


def _flown_positions_known(series: FormationSeries, flown: BoolArray) -> BoolArray:
    """(T,) whether every flown robot's position is finite at each tick."""
    return np.all(np.isfinite(series.xi) | ~np.repeat(flown, 3, axis=1), axis=1)


def _fraction(finite: BoolArray, defined: BoolArray) -> float | None:
    n = int(defined.sum())
    return float((finite & defined).sum()) / n if n else None


def field_coverage(series: FormationSeries, ticks: BoolArray) -> dict[str, dict[str, float | None]]:
    """{"errors": {variable: fraction, …, "rot": …}, "vehicles": {"1": fraction, …}} over
    `ticks` (None for a figure no flown slot defines there)."""
    flown = flown_slots(series)
    defined = defined_variables(flown) & ticks[:, None]
    finite = np.isfinite(series.q_tilde)
    errors = {v: _fraction(finite[:, k], defined[:, k]) for k, v in enumerate(variables(series.robots))}
    errors["rot"] = _fraction(np.isfinite(series.rot), defined[:, 0])
    dist = np.isfinite(series.xi - series.xi_d).reshape(len(series), series.robots, 3).all(axis=2)
    vehicles = {str(i + 1): _fraction(dist[:, i], flown[:, i] & ticks) for i in range(series.robots)}
    return {"errors": errors, "vehicles": vehicles}


def invalid_ticks(series: FormationSeries, ticks: BoolArray) -> int:
    """How many of `ticks` lack a variable or a position the flown slots define (a failed fk, a
    tick without truth): counted, never silently left out."""
    flown = flown_slots(series)
    ok = np.all(np.isfinite(series.q_tilde) | ~defined_variables(flown), axis=1) & _flown_positions_known(series, flown)
    return int((~ok & ticks).sum())


def short_of_minimum(coverage: dict[str, dict[str, float | None]]) -> list[str]:
    """The figures of a field_coverage below COVERAGE_MIN ("x_F", "vehicle 2", …)."""
    short = [k for k, f in coverage["errors"].items() if f is not None and f < COVERAGE_MIN]
    return short + [f"vehicle {k}" for k, f in coverage["vehicles"].items() if f is not None and f < COVERAGE_MIN]
