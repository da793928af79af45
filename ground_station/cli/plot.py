"""`mlcs plot RUN_DIR | FILE.mcap [--scene [T]]`: redraw a run's figures from its time series and report.json,
or from a recording's mlcs/formation/state channel (a run folder's flight.mcap, `mlcs record`).

For a run folder copied from elsewhere, or one whose figures were deleted: the report's
transient and paper bounds are reused, so the figures match what `mlcs fly` / `mlcs sim` drew.
From an MCAP file the figures show what the formation layer saw (mlcs fly records the ground
truth in its own channels, not in the formation state); a report.json beside it lends its T0.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from bridge.zenoh import keys, schemas
from ground_station.flight.series import FormationSeries
from ground_station.outputs.figures import write_figures
from ground_station.outputs.run_log import read_timeseries
from ground_station.outputs.scene_figure import render_scene


def series_from_mcap(path: Path) -> FormationSeries:
    """The formation time series of an MCAP recording (its mlcs/formation/state messages)."""
    rows = []
    with open(path, "rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=[keys.FORMATION_STATE]):
            st = schemas.decode(msg.data, schemas.encoding_of(schemas.FormationState))
            rows.append((st.t, st.q_d, st.q, st.xi_d, st.xi))
    if not rows:
        return FormationSeries(t=np.zeros(0), q_d=np.zeros((0, 9)), q=np.zeros((0, 9)), xi_d=np.zeros((0, 9)),
                               xi=np.zeros((0, 9)))
    t, q_d, q, xi_d, xi = (np.array(col, dtype=float) for col in zip(*rows))
    return FormationSeries(t=t, q_d=q_d, q=q, xi_d=xi_d, xi=xi)


def _load(source: Path) -> tuple[FormationSeries, dict, Path]:
    """(series, report or {}, the folder its report and figures belong to)."""
    if source.is_file():
        folder = source.parent
        report_file = folder / "report.json"
        report = json.loads(report_file.read_text()) if report_file.exists() else {}
        return series_from_mcap(source), report, folder
    return read_timeseries(source), json.loads((source / "report.json").read_text()), source


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mlcs plot", description=__doc__)
    p.add_argument("run_dir", type=Path, nargs="?", default=Path("runs/latest"),
                   help="run folder or .mcap file (default runs/latest)")
    p.add_argument("--out", type=Path, default=None, help="where the figures go (default beside the run)")
    p.add_argument("--scene", type=float, nargs="?", const=-1.0, default=None, metavar="T",
                   help="also draw the recording's Foxglove scene and errors at mission time T "
                        "(alone: mid-mission) as scene.png; a run folder uses its flight.mcap")
    a = p.parse_args(argv)
    source = a.run_dir.resolve()
    try:
        series, report, folder = _load(source)
    except Exception as e:  # noqa: BLE001 - a broken folder or MCAP file: say which and why
        kind = "MCAP file" if source.is_file() else "run folder"
        print(f"mlcs plot: {source} is not a readable {kind}: {e}", file=sys.stderr)
        return 2
    if not len(series):
        print(f"mlcs plot: {source}: the run has no mission samples to plot", file=sys.stderr)
        return 1
    out = a.out or folder
    out.mkdir(parents=True, exist_ok=True)
    figs = write_figures(out, series, float(report.get("transient_s", 0.0)), report.get("paper", {}),
                         title=f"{report.get('mission', folder.name)}: 3-D path")
    if a.scene is not None:
        mcap = source if source.is_file() else source / "flight.mcap"
        try:
            figs.append(render_scene(mcap, out / "scene.png", None if a.scene < 0 else a.scene))
        except (OSError, ValueError) as e:
            print(f"mlcs plot: --scene: {e}", file=sys.stderr)
            return 1
    for f in figs:
        print(f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
