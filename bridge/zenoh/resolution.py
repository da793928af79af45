"""How finely telemetry floats are written: what the sources resolve, not float64's noise.

A float64 in JSON takes up to 17 significant digits, and the digits below what a measurement
resolves neither compress nor mean anything: they only made flight.mcap larger (its size is one of
benchmarks/recording_cost.py's columns).
MAVLink carries positions, velocities and angles as float32 (≈ 0.5 µm at 8 m, 0.1 µrad at 1 rad),
so states, setpoints and the simulated truth are rounded to 1 µm, 1 µm/s and 0.1 µrad: below
what the link carries, and a thousand times below the formation's millimetres.
"""

from __future__ import annotations

from collections.abc import Iterable

METRES = 6          # decimal digits: 1 µm, 1 µm/s, 1 µrad/s
RADIANS = 7         # 0.1 µrad
RAD_PER_S_MOTOR = 3  # rotor speeds, 1 mrad/s


def rounded(values: Iterable[float], digits: int) -> tuple[float, ...]:
    """Each value rounded to `digits` decimals (NaN and inf stay as they are)."""
    if hasattr(values, "tolist"):       # a numpy array: Python floats round faster than numpy's
        values = values.tolist()
    return tuple([round(float(v), digits) for v in values])
