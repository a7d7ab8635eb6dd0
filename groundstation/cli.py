"""``groundstation`` command line (the controllers' example replaces this plant demo soon)."""

from __future__ import annotations

import argparse
import sys


def _cmd_demo(args: argparse.Namespace) -> int:
    """Open-loop flatness feed-forward on the true plant: a 1 s check of plant and reference."""
    import numpy as np

    from firmware_sim.params import load_vehicle
    from firmware_sim.plant import Plant
    from groundstation.reference import flat_to_state, load_trajectory

    vehicle = load_vehicle("crazyflie_sim")
    traj = load_trajectory("circle_3m_1mps")
    plant = Plant(vehicle, None)
    x0, _ = flat_to_state(traj.flat(0.0), vehicle.mass_kg, vehicle.inertia)
    plant.reset(x0)
    worst = 0.0
    for _ in range(500):
        # Mid-step sampling of the feed-forward holds the reference to micrometres.
        _, u = flat_to_state(traj.flat(plant.t_s + 0.001), vehicle.mass_kg, vehicle.inertia)
        plant.step(u)
        worst = max(worst, float(np.linalg.norm(plant.x[:3] - traj.flat(plant.t_s).position_m)))
    print(f"plant demo: 1 s of open-loop flatness feed-forward on {traj}, max error {worst:.2e} m")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="groundstation")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("demo", help="plant demo").set_defaults(func=_cmd_demo)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
