"""A recording's Foxglove scene as a picture, headless: `mlcs plot FILE.mcap --scene [T]` (issue 12).

Draws what the layout's panels show at one moment, from the recording's own Foxglove channels
decoded as any MCAP tool decodes them (mcap-protobuf-support): the 3-D panel's /scene (the
mission's desired path, the centroid's trail, the desired and the actual structure, each
vehicle) and the plot of /errors up to that moment. The README's screenshot is made with it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from ground_station.outputs.figures import plt  # matplotlib on its Agg backend: no screen needed

BLUE, ORANGE = "#3399ff", "#ff7319"


def _points(line: Any) -> np.ndarray:
    return np.array([[p.x, p.y, p.z] for p in line.points]).reshape(-1, 3)


def _at(mcap: Path, mission_t: float | None) -> tuple[Any, Any, list[dict], float]:
    """(the scene's formation entity at T, the desired path, the /errors up to T, T); T None: the
    middle of the mission. ValueError when the file has no formation scene."""
    errors: list[dict] = []
    frames: list[tuple[int, Any]] = []
    path = None
    factory, decode = DecoderFactory(), None
    with open(mcap, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=["/scene", "/errors"]):
            if channel.topic == "/errors":
                errors.append({"log_time": message.log_time, **msgspec.json.decode(message.data)})
                continue
            decode = decode or factory.decoder_for(channel.message_encoding, schema)
            for e in decode(message.data).entities:
                if e.id == "desired_path" and path is None:
                    path = e
                elif e.id == "formation" and e.lines:
                    frames.append((message.log_time, e))
    if not frames or not errors:
        raise ValueError(f"{mcap} has no formation in its /scene and /errors channels")
    # mission time of a log time, from /errors (mission time t at log time)
    t0 = errors[0]["log_time"] - int(errors[0]["t"] * 1e9)
    target = mission_t if mission_t is not None else errors[-1]["t"] / 2.0
    log_time, entity = min(frames, key=lambda fe: abs((fe[0] - t0) / 1e9 - target))
    return entity, path, [e for e in errors if e["log_time"] <= log_time], (log_time - t0) / 1e9


def render_scene(mcap: Path, out: Path, mission_t: float | None = None) -> Path:
    """Writes `out` (PNG) and returns it; ValueError when the recording has no formation scene."""
    entity, path, errors, t = _at(mcap, mission_t)
    fig = plt.figure(figsize=(12, 5.6), dpi=110)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    if path is not None:
        p = _points(path.lines[0])
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=BLUE, lw=0.8, alpha=0.5, label="desired path (whole mission)")
    desired, actual, trail = (_points(line) for line in entity.lines[:3])
    ax.plot(trail[:, 0], trail[:, 1], trail[:, 2], color=ORANGE, lw=1.0, label="centroid, last 20 s")
    for pts, colour, style, label in ((desired, BLUE, "--", "desired structure"), (actual, ORANGE, "-", "actual structure")):
        loop = np.vstack([pts, pts[:1]])
        ax.plot(loop[:, 0], loop[:, 1], loop[:, 2], style, color=colour, lw=2.0, label=label)
    spheres = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in entity.spheres])
    ax.scatter(spheres[:, 0], spheres[:, 1], spheres[:, 2], s=80, color=ORANGE, depthshade=False)
    for text in entity.texts:
        ax.text(text.pose.position.x, text.pose.position.y, text.pose.position.z, text.text, fontsize=9)
    every = np.vstack([spheres, desired, actual] + ([_points(path.lines[0])] if path is not None else []))
    centre, half = every.mean(axis=0), max(1.0, 0.55 * float(np.ptp(every, axis=0).max()))
    ax.set_xlim(centre[0] - half, centre[0] + half)                  # one scale on every axis, as in Foxglove
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(max(0.0, centre[2] - half), max(0.0, centre[2] - half) + 2 * half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    ax.set_title(f"/scene at mission time {t:.1f} s")
    ax.legend(loc="upper left", fontsize=7)
    ax2 = fig.add_subplot(1, 2, 2)
    ts = np.array([e["t"] for e in errors])
    for key, colour in (("x_F_mm", "#d62728"), ("y_F_mm", "#2ca02c"), ("z_F_mm", "#1f77b4")):
        ax2.plot(ts, [e[key] for e in errors], color=colour, lw=1.0, label=key.replace("_mm", "") + " error")
    ax2.set_xlabel("mission time (s)")
    ax2.set_ylabel("formation position error (mm)")
    ax2.set_title("/errors")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    fig.suptitle(f"{mcap.name}: the Foxglove channels drawn headless (matplotlib)", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
