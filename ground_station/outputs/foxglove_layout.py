"""The Foxglove layout that shows our channels: docs/foxglove-layout.json (issue 12).

In the form the Foxglove app exports and imports ("Layouts → Import from file…": panels by
"Type!id" in configById, a split tree in layout): a 3-D panel following the formation frame
(/scene, /tf), a map of every vehicle's /location/uav<id>, plots of the formation errors
x̃/ỹ/z̃_F (mm) and the rotation error (deg) from /errors, and the event log (/log).
`python -m ground_station.outputs.foxglove_layout FILE` writes it; a test keeps the file equal to it
and every topic it names one the view advertises.
"""

from __future__ import annotations

import json
import sys
from typing import Any

POSITION_ERRORS = ("x_F_mm", "y_F_mm", "z_F_mm")
ROTATION_ERROR = "rot_deg"
_3D, _MAP, _POS, _ROT, _LOG = "3D!formation", "Map!fleet", "Plot!position", "Plot!rotation", "RosOut!events"


def _plot(title: str, fields: tuple[str, ...]) -> dict[str, Any]:
    return {"title": title, "paths": [{"value": f"/errors.{f}", "enabled": True, "timestampMethod": "receiveTime"}
                                      for f in fields],
            "showLegend": True, "legendDisplay": "floating", "showXAxisLabels": True, "showYAxisLabels": True,
            "isSynced": True, "xAxisVal": "timestamp"}


def layout() -> dict[str, Any]:
    config = {
        _3D: {"followTf": "formation", "followMode": "follow-position",
              "cameraState": {"distance": 14.0, "perspective": True, "phi": 55.0, "thetaOffset": 35.0,
                              "target": [0, 0, 0], "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                              "fovy": 45.0, "near": 0.1, "far": 500.0},
              "scene": {}, "transforms": {}, "topics": {"/scene": {"visible": True}},
              "layers": {"grid": {"visible": True, "layerId": "foxglove.Grid", "frameId": "world", "size": 40,
                                  "divisions": 40}}},
        _MAP: {"followTopic": "/location/uav1", "layer": "map", "disabledTopics": [], "zoomLevel": 20},
        _POS: _plot("formation position error (mm)", POSITION_ERRORS),
        _ROT: _plot("rotation error (deg)", (ROTATION_ERROR,)),
        _LOG: {"searchTerms": [], "minLogLevel": 1},
    }
    tree = {"direction": "row", "splitPercentage": 60,
            "first": {"direction": "column", "splitPercentage": 70, "first": _3D, "second": _LOG},
            "second": {"direction": "column", "splitPercentage": 34, "first": _MAP,
                       "second": {"direction": "column", "splitPercentage": 50, "first": _POS, "second": _ROT}}}
    return {"configById": config, "globalVariables": {}, "userNodes": {}, "linkedGlobalVariables": [],
            "playbackConfig": {"speed": 1}, "layout": tree}


def topics(doc: dict[str, Any]) -> set[str]:
    """Every topic the layout names (the part of a path before its first field)."""
    out = set()
    for panel in doc["configById"].values():
        out |= set(panel.get("topics", {}))
        out |= {p["value"].split(".")[0] for p in panel.get("paths", [])}
        if "followTopic" in panel:
            out.add(panel["followTopic"])
    return out


def layout_json() -> str:
    """The layout as the file holds it (indented, so a diff of the file reads)."""
    return json.dumps(layout(), indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m ground_station.outputs.foxglove_layout FILE", file=sys.stderr)
        return 2
    with open(args[0], "w", encoding="utf-8") as f:
        f.write(layout_json())
    return 0


if __name__ == "__main__":
    sys.exit(main())
