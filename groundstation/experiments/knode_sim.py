"""The simulation study's KNODE model: data collection, training, and the shipped copy.

Data collection follows the paper (Sec. IV-A): the nominal MPC flies a circle of radius 3 m at
1 m/s with only the mass mismatch present (true 0.04 kg, nominal 0.03 kg); states and inputs
are recorded at the control period. The residual (32 tanh units) is then trained on that
record. The repository ships the result (``groundstation/data/knode32_sim.json``) so that
flights need no training first; ``groundstation train --sim`` regenerates it.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from firmware_sim.airframe import load_vehicle
from firmware_sim.scenario import load_scenario
from groundstation.control.controllers import build_controller, load_nominal
from groundstation.experiments.closed_loop import run_flight
from groundstation.learning.dataset import FlightData
from groundstation.learning.train import load_training_config, train_knode
from groundstation.models.knode import KnodeModel, load_model, save_model
from groundstation.models.knode_layout import KnodeLayout
from groundstation.models.nominal import quadrotor_xdot, torch_ops
from groundstation.reference import load_trajectory

__all__ = ["SHIPPED_SIM_MODEL", "collect_sim_training_data", "load_sim_knode", "train_sim_knode"]

SHIPPED_SIM_MODEL = Path(str(files("groundstation") / "data" / "knode32_sim.json"))
SIM_LAYOUT = KnodeLayout(hidden=32)

#: Data collection of the paper's simulation study.
COLLECTION = {
    "vehicle": "crazyflie_sim",
    "scenario": "nominal",
    "trajectory": "circle_3m_1mps",
    "controller": "mpc",
    "duration_s": 20.0,
}


def collect_sim_training_data(duration_s: float | None = None) -> FlightData:
    """Fly the nominal MPC on the 3 m / 1 m/s circle (mass mismatch only) and record it."""
    controller = build_controller(COLLECTION["controller"])
    result = run_flight(
        controller,
        load_vehicle(COLLECTION["vehicle"]),
        load_scenario(COLLECTION["scenario"]),
        load_trajectory(COLLECTION["trajectory"]),
        duration_s or COLLECTION["duration_s"],
    )
    if result.diverged:
        raise RuntimeError("data collection flight diverged; check the MPC configuration")
    return FlightData(t_s=result.t_s, x=result.x, u=result.u)


def train_sim_knode(
    out_path: str | Path | None = None, *, config: str = "sim_knode32"
) -> tuple[KnodeModel, object]:
    """Collect data, train the 32-unit residual, optionally save it; returns model and report."""
    data = collect_sim_training_data()
    nominal = load_nominal("crazyflie_sim")
    ops = torch_ops()
    model, report = train_knode(
        data,
        lambda x, u: quadrotor_xdot(x, u, nominal, ops),
        load_training_config(config),
        SIM_LAYOUT,
        nominal=nominal,
        collection=dict(COLLECTION),
    )
    if out_path is not None:
        save_model(model, out_path)
    return model, report


def load_sim_knode(path: str | Path | None = None) -> KnodeModel:
    """The simulation study's model: from ``path``, else the shipped copy."""
    path = Path(path) if path is not None else SHIPPED_SIM_MODEL
    return load_model(path, expected_layout=SIM_LAYOUT)
