"""Run folders (docs/design.md §9): where a flight's time series and report files go.

Shared by the in-process simulator (`mlcs sim`) and the MAVLink ground station (`mlcs fly`): it
takes plain arrays (`FormationSeries`), never simulator or link objects.

Layout of a run folder:
    timeseries.csv   one row per formation-layer tick, named columns (see FormationSeries.columns)
    timeseries.npz   the same arrays, for fast reloading (read_timeseries)
    report.json, report.md, *.png   written by ground_station.outputs.report
    (mlcs fly adds per-vehicle MAVLink .tlog files)
`make_run_dir` creates runs/<UTC timestamp>-<mission>/ and points runs/latest at it.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from ground_station.flight.series import FormationSeries


def write_timeseries(folder: str | Path, series: FormationSeries) -> list[Path]:
    """timeseries.csv (header of column names, %.9g) and timeseries.npz; returns the paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cols = series.columns()
    names = list(cols)
    table = np.column_stack([cols[n] for n in names]) if len(series) else np.zeros((0, len(names)))
    csv = folder / "timeseries.csv"
    with open(csv, "w", encoding="utf-8") as fh:
        fh.write(",".join(names) + "\n")
        if len(table):
            fmt = ",".join(["%.9g"] * len(names)) + "\n"
            fh.write("".join(fmt % tuple(row) for row in table.tolist()))
    npz = folder / "timeseries.npz"
    np.savez_compressed(npz, **cols)
    return [csv, npz]


def read_timeseries(path: str | Path) -> FormationSeries:
    """Load a run folder's time series (the .npz if present, else the .csv)."""
    p = Path(path)
    if p.is_dir():
        p = p / ("timeseries.npz" if (p / "timeseries.npz").exists() else "timeseries.csv")
    if p.suffix == ".npz":
        with np.load(p) as data:
            return FormationSeries.from_columns({k: data[k] for k in data.files})
    with open(p, encoding="utf-8") as fh:
        names = fh.readline().strip().split(",")
    data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
    return FormationSeries.from_columns({n: data[:, k] for k, n in enumerate(names)})


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _finite(o: Any) -> Any:
    """NaN/inf → None, recursively (JSON has no NaN)."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, (float, np.floating)) and not math.isfinite(float(o)):
        return None
    return o


def write_json(path: str | Path, obj: Any) -> Path:
    """Indented JSON; numpy scalars/arrays converted, NaN written as null."""
    path = Path(path)
    path.write_text(json.dumps(_finite(obj), indent=2, default=_json_default) + "\n", encoding="utf-8")
    return path


def make_run_dir(root: str | Path = "runs", mission: str = "run",
                 when: _dt.datetime | None = None) -> Path:
    """Create root/<UTC timestamp>-<mission>/ (suffix -2, -3 … if taken) and point root/latest at it."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    stamp = (when or _dt.datetime.now(_dt.timezone.utc)).strftime("%Y%m%dT%H%M%SZ")
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", mission) or "run"
    base = root / f"{stamp}-{safe}"
    folder, k = base, 1
    while True:
        try:
            folder.mkdir()
            break
        except FileExistsError:
            k += 1
            folder = Path(f"{base}-{k}")
    latest = root / "latest"
    try:
        tmp = root / f".latest-{os.getpid()}"
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        tmp.symlink_to(folder.name)
        os.replace(tmp, latest)
    except OSError:
        pass  # no symlinks here (some file systems): the folder itself is what matters
    return folder
