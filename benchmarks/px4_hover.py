"""PX4 SIH holding a point on its own: its position's wander and EKF2's error against SIH's truth.

On SIH's GPS and on motion capture (`mlcs px4-sih --navigation mocap`). No formation layer is
involved: one PX4 takes off to 2 m and holds (AUTO.LOITER); after it settles, `--hold` seconds of
LOCAL_POSITION_NED are compared, sample by sample on arrival, with SIH's truth
(mlcs/sim/1/truth). What a formation on PX4 SIH can reach is bounded by this. Needs PX4_DIR.

    PX4_DIR=/path/to/PX4-Autopilot .venv/bin/python -m benchmarks px4_hover [--hold S] [--csv PATH]
"""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh

from benchmarks import common
from bridge.link.vehicle_link import VehicleLink
from bridge.zenoh import keys, schemas, sessions
from vehicle_sitl.peer import name_value
from vehicle_sitl.px4.sih import NAVIGATION_PARAMS, Px4SihFleet, px4_dir
from vehicle_sitl.testing.sitl_fleet import free_tcp_port

SETTLE_S = 10.0     # wall s after the take-off command before the hold is measured


def hover(navigation: str, hold_s: float, params: dict[str, str] | None = None,
          imu_noise_scale: float = 1.0) -> dict[str, np.ndarray]:
    """One PX4 on `navigation`, with PX4 `params` at start and SIH's IMU noise × imu_noise_scale:
    per NED axis, the std of the truth, of the estimate and of their difference, and the
    difference's mean (m)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = zenoh.open(sessions.router_config(endpoint))
    truth: list[tuple[float, np.ndarray]] = []
    est: list[tuple[float, np.ndarray]] = []
    lock = threading.Lock()

    def on_truth(sample) -> None:
        t = schemas.decode(sample.payload.to_bytes(), str(sample.encoding))
        e, n, u = t.local_position
        with lock:
            truth.append((time.monotonic(), np.array([n, e, -u])))

    sub = router.declare_subscriber(keys.SIM_TRUTH_ALL, on_truth)
    try:
        with Px4SihFleet(count=1, root=px4_dir(), truth=True, truth_endpoint=endpoint, navigation=navigation,
                         params=params or {}, imu_noise_scale=imu_noise_scale) as fleet:
            link = VehicleLink(fleet.instances[0].vehicle_url)
            link.open(timeout=10.0)
            try:
                link.add_listener(lambda m: est.append((time.monotonic(), np.array([m.x, m.y, m.z])))
                                  if m.get_type() == "LOCAL_POSITION_NED" else None)
                link.arm()
                link.takeoff(2.0)
                time.sleep(SETTLE_S)
                start = time.monotonic()
                time.sleep(hold_s)
                link.land()
            finally:
                link.close()
    finally:
        sub.undeclare()
        router.close()
    with lock:
        tt = np.array([t for t, _ in truth])
        tp = np.array([p for _, p in truth])
    held = [(t, p) for t, p in est if start <= t <= start + hold_s]
    et, ep = np.array([t for t, _ in held]), np.array([p for _, p in held])
    tru = np.stack([np.interp(et, tt, tp[:, k]) for k in range(3)], axis=1)
    return {"truth_std": tru.std(0), "est_std": ep.std(0), "err_std": (ep - tru).std(0), "err_mean": (ep - tru).mean(0)}


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("--hold", type=float, default=20.0, help="seconds of hold measured (default 20)")
    ap.add_argument("--navigation", default=",".join(NAVIGATION_PARAMS))
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="a PX4 parameter at start (as mlcs px4-sih --param), repeatable")
    ap.add_argument("--imu-noise-scales", default="1",
                    help="a row per scale of SIH's IMU noise (1: upstream; others need the SIH noise patch of docs/guide/real-drones.md)")
    a = ap.parse_args(argv)
    params = dict(name_value(t) for t in a.param)
    px4_dir()
    with common.start(a) as run:
        table = common.Table("hover", ["navigation", "SIH IMU noise", "position wander (truth std)", "estimate std",
                                       "estimate − truth std", "estimate − truth mean"], live=True,
                             title=f"PX4 SIH holding 2 m up in AUTO.LOITER, {a.hold:g} s after {SETTLE_S:g} s to "
                                   "settle; cm, N / E / D")
        for nav in a.navigation.split(","):
            for scale in (float(x) for x in a.imu_noise_scales.split(",")):
                r = hover(nav, a.hold, params, scale)
                table.add(nav, f"x{scale:g}", *(" / ".join(f"{100 * v:.1f}" for v in r[k])
                                                for k in ("truth_std", "est_std", "err_std", "err_mean")))
        run.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
