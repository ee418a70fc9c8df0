"""The moving cars: timed so that some of them cross the camera's and the Tele-15's view while
the vehicle stands at a station (so station frames hold objects the static TLS scans do not),
the others driving by during the drive.

Oncoming cars use the left lane heading -x; cars in the ego lane start ahead of the vehicle and
are faster than it, so nobody drives through anybody.
"""

from __future__ import annotations

import numpy as np

from rig.sim.scene import Mover, Street, make_car_mover
from rig.sim.trajectory import Trajectory

SENSOR_X_M = 2.45  # the sensors sit this far ahead of the vehicle origin


def plan_traffic(
    rng: np.random.Generator, street: Street, traj: Trajectory, n_cars: int, cruise_mps: float
) -> tuple[Mover, ...]:
    movers: list[Mover] = []
    for stop in traj.stops:
        if len(movers) >= n_cars:
            break
        # at the middle of the stop the car is 25-50 m ahead in the oncoming lane
        t_mid = (stop.start_ns + stop.end_ns) // 2
        x = stop.x_m + SENSOR_X_M + rng.uniform(25.0, 50.0)
        speed = rng.uniform(7.0, 12.0)
        movers.append(
            make_car_mover(
                rng, f"car_{len(movers):02d}", (x, street.oncoming_lane_y, 0.0), np.pi, speed, t_mid
            )
        )
    while len(movers) < n_cars:
        name = f"car_{len(movers):02d}"
        if len(movers) % 2:
            # same direction, starting ahead and pulling away
            x = rng.uniform(30.0, 70.0)
            speed = cruise_mps + rng.uniform(3.0, 6.0)
            origin = (x, street.ego_lane_y, 0.0)
            movers.append(make_car_mover(rng, name, origin, 0.0, speed, traj.t0_ns))
        else:
            t = int(rng.uniform(traj.t0_ns, traj.end_ns))
            xs, _ = traj.sample(np.array([t]))
            x = float(xs[0, 0]) + SENSOR_X_M + rng.uniform(30.0, 90.0)
            origin = (x, street.oncoming_lane_y, 0.0)
            movers.append(make_car_mover(rng, name, origin, np.pi, rng.uniform(8.0, 14.0), t))
    return tuple(movers)
