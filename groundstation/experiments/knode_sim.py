"""The simulation study's KNODE model: data collection, training, checks and the shipped copy.

Data collection follows the paper (Sec. IV-A): the nominal MPC flies a circle of radius 3 m at
1 m/s with only the mass mismatch present (true 0.04 kg, nominal 0.03 kg); states and inputs
are recorded at the control period. Optionally (``excitation``) a bounded pseudo-random
binary dither is added to the MPC's command (:class:`Excitation`). The epoch is chosen on a
different flight (a 3 m lemniscate at 1 m/s), and a third flight (a 6 m circle at 1.5 m/s)
is the test that chooses nothing. The residual (32 tanh units) is trained with
``configs/learning/sim_knode32.toml``; the model card beside the model carries the held-out
1 s prediction errors and the physics checks against the truth (:func:`physics_checks`).

The flights are committed (``groundstation/data/training/*.npz``, :func:`flight_files`) so
that ``groundstation train --sim`` (``make models``) regenerates the shipped model
(``groundstation/data/knode32_sim.json``) from the repository; ``--collect`` flies them again.
See ``docs/learning.md``, section "Simulation-study model".
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np
import torch

from firmware_sim.airframe import load_vehicle
from firmware_sim.scenario import load_scenario
from groundstation.control.controllers import build_controller, load_nominal
from groundstation.experiments.closed_loop import run_flight
from groundstation.learning.dataset import FlightData
from groundstation.learning.model_card import (
    Check,
    ResidualSlice,
    card_document,
    card_paths,
    plot_card,
    write_card,
)
from groundstation.learning.train import (
    SOLVERS,
    TrainingReport,
    load_training_config,
    residual_jacobian,
    train_knode,
)
from groundstation.models.knode import KnodeModel, hover_thrust_N, load_model, save_model
from groundstation.models.knode_layout import KnodeLayout
from groundstation.models.nominal import NominalParams, quadrotor_xdot, torch_ops
from groundstation.reference import load_trajectory
from quadcommon.rotation import rotmat_to_quat
from quadcommon.state import GRAVITY_MPS2

__all__ = [
    "COLLECTION",
    "FLIGHTS",
    "SHIPPED_SIM_MODEL",
    "Excitation",
    "collect_sim_flight",
    "collect_sim_training_data",
    "flight_files",
    "load_flight",
    "load_sim_knode",
    "physics_checks",
    "residual_slices",
    "save_flight",
    "train_sim_knode",
    "truth_residual",
    "write_sim_card",
]

DATA_DIR = Path(str(files("groundstation") / "data"))
SHIPPED_SIM_MODEL = DATA_DIR / "knode32_sim.json"
SIM_LAYOUT = KnodeLayout(hidden=32)

#: Data collection of the paper's simulation study (the training flight).
COLLECTION = {
    "vehicle": "crazyflie_sim",
    "scenario": "nominal",
    "trajectory": "circle_3m_1mps",
    "controller": "mpc",
    "duration_s": 20.0,
}

#: role -> (trajectory, duration s): the training, validation and test flights.
FLIGHTS: dict[str, tuple[str, float]] = {
    "train": ("circle_3m_1mps", 20.0),
    "validation": ("lemniscate_3m_1mps", 15.0),
    "test": ("circle_6m_1p5mps", 15.0),
}


@dataclass(frozen=True)
class Excitation:
    """A bounded pseudo-random binary dither added to the MPC's command ``[η, τ]``.

    Each input gets ``± amplitude`` held for ``bit_s`` (several control periods, so the
    12.5 ms motor lag passes most of it), the signs drawn from a seeded generator: the
    command then varies independently of the state, which is what makes ``∂d/∂u``
    identifiable from closed-loop data. The dither is bounded by its amplitudes, and
    ``start_s`` leaves the first seconds undisturbed.
    """

    eta_N: float = 0.03
    """Collective thrust dither, N (8 % of the hover thrust 0.39 N)."""
    tau_Nm: tuple[float, float, float] = (2e-4, 2e-4, 1e-4)
    """Body torque dither, N·m (3 % of the rotors' roll authority): the vehicle tilts by up to
    about ±8°, the steady tilt of the grid's fastest circle (3 m at 2 m/s: 7.7°)."""
    bit_s: float = 0.1
    """Hold of each random sign, s (edges at the float ``(t − start_s) // bit_s``, so a bit
    can be one control step shorter or longer: kept, the committed flight was made so)."""
    start_s: float = 1.0
    seed: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"kind": "prbs", **dataclasses.asdict(self)}


class _Dithered:
    """A controller whose command carries an :class:`Excitation` (the applied one is logged).

    Everything but ``update`` is the wrapped controller's."""

    def __init__(self, inner, excitation: Excitation):
        self._inner, self._ex = inner, excitation
        self._amp = np.array([excitation.eta_N, *excitation.tau_Nm])
        self._signs: list[np.ndarray] = []
        self._rng = np.random.default_rng(excitation.seed)

    def __getattr__(self, name: str):
        return getattr(self._inner, name)

    def _sign(self, bit: int) -> np.ndarray:
        while len(self._signs) <= bit:  # drawn in order: independent of the call pattern
            self._signs.append(self._rng.choice([-1.0, 1.0], size=4))
        return self._signs[bit]

    def update(self, t_s: float, x: np.ndarray, *args, **kwargs):
        out = self._inner.update(t_s, x, *args, **kwargs)
        if t_s < self._ex.start_s:
            return out
        # float floor division: a bit's edge can fall one control step early or late
        bit = int((t_s - self._ex.start_s) // self._ex.bit_s)
        u = np.asarray(out.u, dtype=float) + self._amp * self._sign(bit)
        u[0] = max(u[0], 0.0)
        return dataclasses.replace(out, u=u)


def collect_sim_flight(
    trajectory: str, duration_s: float, excitation: Excitation | None = None
) -> FlightData:
    """Fly the nominal MPC (mass mismatch only) on ``trajectory`` and record it.

    The MPC gets a 60 s budget per step, so no step falls back and the record does not
    depend on the machine's load.
    """
    controller = build_controller(COLLECTION["controller"], mpc_budget_s=60.0)
    if excitation is not None:
        controller = _Dithered(controller, excitation)
    result = run_flight(
        controller,
        load_vehicle(COLLECTION["vehicle"]),
        load_scenario(COLLECTION["scenario"]),
        load_trajectory(trajectory),
        duration_s,
    )
    if result.diverged:
        raise RuntimeError(f"data collection flight on {trajectory} diverged")
    return FlightData(t_s=result.t_s, x=result.x, u=result.u)


def collect_sim_training_data(
    duration_s: float | None = None, excitation: Excitation | None = None
) -> FlightData:
    """The training flight: the 3 m / 1 m/s circle (paper Sec. IV-A)."""
    trajectory, default_s = FLIGHTS["train"]
    return collect_sim_flight(trajectory, duration_s or default_s, excitation)


# --------------------------------------------------------------------------------------------
# Committed flights
# --------------------------------------------------------------------------------------------


def flight_files(excited: bool) -> dict[str, Path]:
    """role -> committed record of the flight (the training flight with or without dither)."""
    train = "sim_train_excited.npz" if excited else "sim_train.npz"
    return {
        "train": DATA_DIR / "training" / train,
        "validation": DATA_DIR / "training" / "sim_validation.npz",
        "test": DATA_DIR / "training" / "sim_test.npz",
    }


def save_flight(data: FlightData, path: Path, description: dict[str, Any]) -> None:
    """A flight as ``.npz`` (t_s, x, u float64 and a JSON description; no pickle)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = json.dumps({**description, "sha256": data.content_hash()})
    with path.open("wb") as fh:
        np.savez_compressed(fh, t_s=data.t_s, x=data.x, u=data.u, meta=np.array(meta))


def load_flight(path: Path) -> tuple[FlightData, dict[str, Any]]:
    with np.load(path, allow_pickle=False) as npz:
        data = FlightData(npz["t_s"], npz["x"], npz["u"])
        meta = json.loads(str(npz["meta"]))
    if meta.get("sha256") != data.content_hash():
        raise ValueError(f"{path}: the samples do not match their recorded SHA-256")
    return data, meta


# --------------------------------------------------------------------------------------------
# The truth and the physics checks
# --------------------------------------------------------------------------------------------


def _truth_params() -> tuple[NominalParams, NominalParams]:
    vehicle = load_vehicle(COLLECTION["vehicle"])
    nominal = load_nominal("crazyflie_sim")
    truth = NominalParams(
        mass_kg=vehicle.mass_kg,
        inertia_diag_kgm2=tuple(float(v) for v in np.diag(vehicle.inertia)),
        gravity_mps2=nominal.gravity_mps2,
    )
    return truth, nominal


def truth_residual(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``f_true(x, u) − f(x, u)``: the rigid body at the vehicle's true mass and inertia
    minus the nominal model (the motors' 12.5 ms lag and saturation are not in it)."""
    truth, nominal = _truth_params()
    return quadrotor_xdot(x, u, truth) - quadrotor_xdot(x, u, nominal)


def _level(position_m=(0.0, 0.0, 1.0), velocity_mps=(0.0, 0.0, 0.0), roll_rad=0.0, pitch_rad=0.0):
    cr, sr, cp, sp = np.cos(roll_rad), np.sin(roll_rad), np.cos(pitch_rad), np.sin(pitch_rad)
    rot_x = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    rot_y = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    q = rotmat_to_quat(rot_y @ rot_x)
    return np.concatenate([position_m, velocity_mps, q, np.zeros(3)])


def _hover_u() -> np.ndarray:
    truth, _ = _truth_params()
    return np.array([truth.mass_kg * GRAVITY_MPS2, 0.0, 0.0, 0.0])


def _d(model: KnodeModel, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model.residual()(torch.tensor(x), torch.tensor(u)).numpy()


def _jac(model: KnodeModel, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return residual_jacobian(model.residual(), torch.tensor(x[None]), torch.tensor(u[None]))[
            0
        ].numpy()


#: roll/pitch of the attitude checks, rad (5.7°).
TILT_RAD = 0.1


def physics_checks(model: KnodeModel) -> list[Check]:
    """The full-state model's response to small changes against the truth (level hover at
    (0, 0, 1) at the true hover thrust unless said otherwise).

    Bounds: 0.1 m/s² (1 % of g) on an acceleration response; 0.2 /s on ``∂d_v/∂v`` (the
    truth has no drag: 0); 0.05 /s² on ``∂d_v/∂p`` (0); 10 % on ``∂d_z/∂η``; 3 % on the
    hover thrust; 0.5 rad/s² on the rotational residual (0).
    """
    truth, _ = _truth_params()
    u = _hover_u()
    x0 = _level()
    d0, t0 = _d(model, x0, u), truth_residual(x0, u)
    checks = []
    for name, roll, pitch in (
        ("roll", TILT_RAD, 0.0),
        ("roll", -TILT_RAD, 0.0),
        ("pitch", 0.0, TILT_RAD),
    ):
        angle = roll if name == "roll" else pitch
        x = _level(roll_rad=roll, pitch_rad=pitch)
        d, t = _d(model, x, u), truth_residual(x, u)
        deg = f"{np.degrees(angle):+.1f}deg"
        checks.append(
            Check.near(
                f"{name}_{deg}_delta_d_z",
                d[5] - d0[5],
                t[5] - t0[5],
                0.1,
                "m/s²",
                f"change of d_z when the vehicle {name}s {deg} at hover",
            )
        )
        axis = 4 if name == "roll" else 3  # a roll tilts thrust into y, a pitch into x
        checks.append(
            Check.near(
                f"{name}_{deg}_delta_d_{'y' if axis == 4 else 'x'}",
                d[axis] - d0[axis],
                t[axis] - t0[axis],
                0.1,
                "m/s²",
                f"horizontal residual when the vehicle {name}s {deg} (the thrust error tilts)",
            )
        )
    for where, x in (("hover", x0), ("1mps", _level(velocity_mps=(1.0, 0.0, 0.0)))):
        j = _jac(model, x, u)
        checks.append(
            Check.near(f"dd_z/dv_z_{where}", j[5, 5], 0.0, 0.2, "1/s", f"∂d_z/∂v_z at {where}")
        )
        checks.append(
            Check.at_most(
                f"max|dd_v/dv|_{where}",
                np.max(np.abs(j[3:6, 3:6])),
                0.2,
                "1/s",
                f"largest |∂d_v/∂v| at {where} (truth 0: no drag)",
            )
        )
        checks.append(
            Check.at_most(
                f"max|dd_v/dp|_{where}",
                np.max(np.abs(j[3:6, 0:3])),
                0.05,
                "1/s²",
                f"largest |∂d_v/∂p| at {where} (truth 0)",
            )
        )
    j = _jac(model, x0, u)
    slope = 1.0 / truth.mass_kg - 1.0 / load_nominal("crazyflie_sim").mass_kg
    checks.append(
        Check.near("dd_z/deta", j[5, 13], slope, 0.1 * abs(slope), "1/kg", "∂d_z/∂η at hover")
    )
    dv = _d(model, _level(velocity_mps=(1.0, 0.0, 0.0)), u) - d0
    checks.append(
        Check.at_most(
            "max|delta_d_v|_v_1mps",
            np.max(np.abs(dv[3:6])),
            0.1,
            "m/s²",
            "change of d_v from hover to 1 m/s level flight along x (truth 0)",
        )
    )
    eta = hover_thrust_N(model, (0.0, 0.0, 1.0))
    true_eta = truth.mass_kg * GRAVITY_MPS2
    checks.append(
        Check.near(
            "hover_thrust", eta, true_eta, 0.03 * true_eta, "N", "η with v̇_z = 0 at level hover"
        )
    )
    checks.append(
        Check.at_most(
            "max|d_omega|_hover",
            np.max(np.abs(d0[10:13])),
            0.5,
            "rad/s²",
            "rotational residual at hover (truth 0)",
        )
    )
    return checks


def residual_slices(model: KnodeModel) -> list[ResidualSlice]:
    """The card's slices through hover at the true hover thrust, with the truth."""
    u = _hover_u()
    x0 = _level()
    out = []
    roll = np.linspace(-0.3, 0.3, 31)
    xs = np.array([_level(roll_rad=r) for r in roll])
    # A slice along a single quaternion component: q_x ≈ roll / 2 (q_w held at 1 is close).
    qx = xs[:, 7]
    for comp, label in ((5, "d_z (m/s²)"), (4, "d_y (m/s²)")):
        truth = np.array([truth_residual(x, u)[comp] for x in xs])
        out.append(
            ResidualSlice(f"roll at hover: {label[:3]}", x0, u, 7, qx, comp, "q_x", label, truth)
        )
    vz = np.linspace(-1.5, 1.5, 31)
    truth = np.array([truth_residual(x0 + np.eye(13)[5] * v, u)[5] for v in vz])
    out.append(ResidualSlice("v_z at hover", x0, u, 5, vz, 5, "v_z (m/s)", "d_z (m/s²)", truth))
    eta = np.linspace(0.25, 0.55, 31)
    truth = np.array([truth_residual(x0, np.array([e, 0, 0, 0]))[5] for e in eta])
    out.append(ResidualSlice("η at hover", x0, u, 13, eta, 5, "η (N)", "d_z (m/s²)", truth))
    return out


# --------------------------------------------------------------------------------------------
# Training and the shipped model
# --------------------------------------------------------------------------------------------


def _flights(collect: bool, excitation: Excitation | None):
    files = flight_files(excitation is not None)
    out = {}
    for role, (trajectory, duration) in FLIGHTS.items():
        path = files[role]
        desc = {"trajectory": trajectory, "duration_s": duration, **COLLECTION}
        desc["trajectory"], desc["duration_s"] = trajectory, duration
        if role == "train" and excitation is not None:
            desc["excitation"] = excitation.as_dict()
        if collect or not path.exists():
            data = collect_sim_flight(trajectory, duration, excitation if role == "train" else None)
            save_flight(data, path, desc)
        out[role] = load_flight(path)
    return out


def _source(meta: dict[str, Any]) -> str:
    s = f"nominal MPC on {meta['trajectory']}, {meta['duration_s']:g} s, mass mismatch only"
    if meta.get("excitation"):
        e = meta["excitation"]
        s += f", PRBS dither ±{e['eta_N']} N / ±{list(e['tau_Nm'])} N·m, {e['bit_s']} s bits"
    return s


def train_sim_knode(
    out_path: str | Path | None = None,
    *,
    config: str = "sim_knode32",
    excitation: Excitation | None = None,
    collect: bool = False,
    command: str = "groundstation train --sim",
) -> tuple[KnodeModel, TrainingReport, dict[str, Any] | None]:
    """Train the 32-unit residual on the committed flights (``collect``: fly them again).

    With ``out_path``, writes the model and its card beside it; returns the model, the
    report and the card (None without ``out_path``).
    """
    flights = _flights(collect, excitation)
    (train, train_meta), (val, val_meta), (test, test_meta) = (
        flights["train"],
        flights["validation"],
        flights["test"],
    )
    nominal = load_nominal("crazyflie_sim")
    ops = torch_ops()
    cfg = load_training_config(config)
    model, report = train_knode(
        train,
        lambda x, u: quadrotor_xdot(x, u, nominal, ops),
        cfg,
        SIM_LAYOUT,
        nominal=nominal,
        collection={"train": train_meta, "validation": val_meta, "test": test_meta},
        validation=val,
        test=test,
    )
    if out_path is None:
        return model, report, None
    save_model(model, out_path)
    return model, report, write_sim_card(out_path, report, command=command, config=config)


def write_sim_card(
    model_path: str | Path,
    report: TrainingReport | None = None,
    *,
    command: str = "groundstation train --sim",
    config: str = "sim_knode32",
) -> dict[str, Any]:
    """Write the card beside a simulation-study model file (``report``: the training's;
    None: rebuilt from the model's training record). Returns the card."""
    model_path = Path(model_path)
    model = load_model(model_path, expected_layout=SIM_LAYOUT)
    if report is None:
        report = TrainingReport.from_record(model.training)
    coll = model.training["collection"]
    excited = bool(coll["train"].get("excitation"))
    files = flight_files(excited)
    (train, _), (val, _), (test, _) = (
        load_flight(files[r]) for r in ("train", "validation", "test")
    )
    if train.content_hash() != model.training["data_sha256"]:
        raise ValueError(f"{model_path}: trained on other data than {files['train']}")
    cfg = load_training_config(config)
    doc = card_document(
        model,
        report,
        model_file=model_path.name,
        command=command,
        train=train,
        train_source=_source(coll["train"]),
        validation=val,
        validation_source=_source(coll["validation"]),
        test=test,
        test_source=_source(coll["test"]),
        physics_checks=physics_checks(model),
        notes=[
            "physics checks compare with the rigid body at the true mass (0.04 kg) minus the "
            "nominal (0.03 kg); the plant's motor lag (12.5 ms) is not in that truth",
        ],
    )
    write_card(model_path, doc)
    plot_card(
        card_paths(model_path)["png"],
        model,
        val,
        state_indices=[2, 3, 4, 5],
        state_labels=["z (m)", "v_x (m/s)", "v_y (m/s)", "v_z (m/s)"],
        slices=residual_slices(model),
        horizon_s=cfg.eval_horizon_s,
        odeint_kwargs=SOLVERS[cfg.solver](cfg),
    )
    return doc


def load_sim_knode(path: str | Path | None = None) -> KnodeModel:
    """The simulation study's model: from ``path``, else the shipped copy."""
    path = Path(path) if path is not None else SHIPPED_SIM_MODEL
    return load_model(path, expected_layout=SIM_LAYOUT)
