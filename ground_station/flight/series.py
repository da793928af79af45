"""A flight's time series as plain arrays, one row per formation-layer tick: what the recorder
fills, the run folder writes (outputs/run_log.py) and the report judges. Both fleets produce it
and it holds no simulator or link objects."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from ground_station.formation.batch import errors_many, rotation_errors_many
from ground_station.planner.trajectory import variables

AXES = ("x", "y", "z")


def robot_columns(prefix: str, robots: int = 3) -> list[str]:
    """Column names of a (T, 3N) robot array: prefix + robot number + axis, e.g. xi1_x … xi3_z."""
    return [f"{prefix}{i + 1}_{a}" for i in range(robots) for a in AXES]


def formation_columns(prefix: str, robots: int = 3) -> list[str]:
    """Column names of a (T, 3N) formation array, e.g. qd_x_F … qd_beta_F, qd_x4_F … qd_zN_F."""
    return [f"{prefix}_{v}" for v in variables(robots)]


def _robots_in(cols: dict[str, np.ndarray]) -> int:
    """N of a run's columns: the paper's three, plus each further robot with a desired position."""
    n = 3
    while f"xid{n + 1}_x" in cols:
        n += 1
    return n


@dataclass(eq=False)
class FormationSeries:
    """Formation time series, one row per formation-layer tick (plain numpy arrays).

    t        (T,)     mission time, s (0 = start of the mission proper)
    q_d      (T, 3N)  desired formation [x_F y_F z_F φ_F θ_F ψ_F p_F q_F β_F x4_F … zN_F] (m, rad)
    q        (T, 3N)  formation computed from the best positions available (simulator: the true
                      positions; flight: telemetry), Euler branch nearest q_d
    xi_d     (T, 3N)  desired robot positions ik(q_d) = position setpoints (m, ENU)
    xi       (T, 3N)  robot positions behind q
    q_meas, xi_meas  (T, 3N) or None: what the formation layer saw (simulator: delayed, noisy,
                      predicted); None means the same as q, xi
    sp_vel, sp_acc   (T, 3N) or None: velocity (ξ̇_r) and acceleration (ξ̈_ff) setpoints sent
    q_tilde  (T, 3N)  q_d − q, angles wrapped (computed if not given)
    rot      (T,)     rotation error angle of R_dᵀR, rad (computed if not given)
    lyapunov (T,)     V = ½ q̃ᵀq̃ (computed if not given)
    N, the robots, is q_d's width / 3 (3 for the paper's formation).
    """

    t: np.ndarray
    q_d: np.ndarray
    q: np.ndarray
    xi_d: np.ndarray
    xi: np.ndarray
    q_meas: np.ndarray | None = None
    xi_meas: np.ndarray | None = None
    sp_vel: np.ndarray | None = None
    sp_acc: np.ndarray | None = None
    q_tilde: np.ndarray | None = None
    rot: np.ndarray | None = None
    lyapunov: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float).reshape(-1)
        n = len(self.t)
        width = np.shape(self.q_d)[1] if np.ndim(self.q_d) == 2 else 9
        if width < 9 or width % 3:
            raise ValueError(f"FormationSeries.q_d must have 3N >= 9 columns, got {np.shape(self.q_d)}")
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None or f.name == "t":
                continue
            arr = np.asarray(v, dtype=float)
            want = (n,) if f.name in ("rot", "lyapunov") else (n, width)
            if arr.shape != want:
                raise ValueError(f"FormationSeries.{f.name} must have shape {want}, got {arr.shape}")
            setattr(self, f.name, arr)
        if self.q_tilde is None:
            self.q_tilde = errors_many(self.q_d, self.q) if n else np.zeros((0, width))
        if self.rot is None:
            self.rot = rotation_errors_many(self.q_d, self.q) if n else np.zeros(0)
        if self.lyapunov is None:
            self.lyapunov = 0.5 * np.einsum("ni,ni->n", self.q_tilde, self.q_tilde)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def robots(self) -> int:
        """N: how many robots the series holds."""
        return self.q_d.shape[1] // 3

    _LAYOUT = (("q_d", "qd", "f"), ("q", "q", "f"), ("q_meas", "qm", "f"), ("q_tilde", "err", "f"),
               ("xi_d", "xid", "r"), ("xi", "xi", "r"), ("xi_meas", "xim", "r"),
               ("sp_vel", "spv", "r"), ("sp_acc", "spa", "r"))

    def columns(self) -> dict[str, np.ndarray]:
        """Named columns: t, qd_<var>, q_<var>, qm_<var>, err_<var>, rot, V, xid<i>_<axis>,
        xi<i>_<axis>, xim<i>_<axis>, spv<i>_<axis>, spa<i>_<axis> (optional groups only if set)."""
        out: dict[str, np.ndarray] = {"t": self.t}
        for attr, prefix, kind in self._LAYOUT:
            arr = getattr(self, attr)
            if arr is None:
                continue
            names = formation_columns(prefix, self.robots) if kind == "f" else robot_columns(prefix, self.robots)
            out.update({name: arr[:, k] for k, name in enumerate(names)})
            if attr == "q_tilde":
                out["rot"] = self.rot
                out["V"] = self.lyapunov
        return out

    @classmethod
    def from_columns(cls, cols: dict[str, np.ndarray]) -> "FormationSeries":
        """Inverse of columns()."""
        kw: dict[str, Any] = {"t": np.asarray(cols["t"], dtype=float)}
        robots = _robots_in(cols)
        for attr, prefix, kind in cls._LAYOUT:
            names = formation_columns(prefix, robots) if kind == "f" else robot_columns(prefix, robots)
            if all(n in cols for n in names):
                kw[attr] = np.column_stack([np.asarray(cols[n], dtype=float) for n in names])
        if "rot" in cols:
            kw["rot"] = np.asarray(cols["rot"], dtype=float)
        if "V" in cols:
            kw["lyapunov"] = np.asarray(cols["V"], dtype=float)
        return cls(**kw)
