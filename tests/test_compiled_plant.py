"""The study's compiled plant step agrees with the Python plant bit for bit."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware_sim.airframe import load_vehicle
from firmware_sim.disturbances import DisturbanceSum, RollMoment, Wrench
from firmware_sim.plant import Plant
from firmware_sim.scenario import load_scenario
from groundstation.codegen import find_compiler
from groundstation.experiments.compiled_plant import CompiledPlant
from quadcommon.state import hover_state

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="needs a C compiler")

# A full, non-diagonal inertia, so that every term of Euler's equations is exercised.
J_FULL = (
    (16.571710e-6, 0.830806e-6, 0.718277e-6),
    (0.830806e-6, 16.655602e-6, 1.800197e-6),
    (0.718277e-6, 1.800197e-6, 29.261652e-6),
)


def _fly_both(vehicle, scenario, n_steps: int, seed: int, rotors: bool = False):
    """The states of a Python and a compiled plant under the same random inputs."""
    rng = np.random.default_rng(seed)
    python, compiled = Plant(vehicle, scenario), CompiledPlant(vehicle, scenario)
    x0 = hover_state((0.1, -0.2, 1.0))
    x0[3:6] = [1.2, -0.7, 0.3]  # moving and turning, so drag and ω × Jω are not zero
    x0[6:10] = [0.98, 0.1, -0.12, 0.11]
    x0[10:13] = [0.4, -0.3, 0.2]
    python.reset(x0, 0.25)
    compiled.reset(x0, 0.25)
    hover = vehicle.mass_kg * 9.81
    states = []
    for _ in range(n_steps):
        if rotors:
            w = 2000.0 + 200.0 * rng.normal(size=4)
            python.step_rotors(w)
            compiled.step_rotors(w)
        else:
            u = np.array([hover * (1 + 0.2 * rng.normal()), *(2e-5 * rng.normal(size=3))])
            python.step(u)
            compiled.step(u)
        states.append((python.x, compiled.x))
    return python, compiled, states


@pytest.mark.parametrize("case", ["nominal", "case1", "case2", "case3"])
def test_compiled_plant_equals_python_plant_bit_for_bit(case):
    vehicle = load_vehicle("crazyflie_sim")
    python, compiled, states = _fly_both(vehicle, load_scenario(case), 1500, seed=3)
    assert compiled.compiled
    for k, (a, b) in enumerate(states):
        assert np.array_equal(a, b), f"step {k}: max |Δx| = {np.max(np.abs(a - b)):.3g}"
    assert python.t_s == compiled.t_s
    wa, wb = python.disturbance_wrench(), compiled.disturbance_wrench()
    assert np.array_equal(wa.force_world_N, wb.force_world_N)
    assert np.array_equal(wa.moment_body_Nm, wb.moment_body_Nm)


def test_full_inertia_and_rotor_path_equal_too():
    vehicle = dataclasses.replace(load_vehicle("crazyflie_sim"), inertia_kgm2=J_FULL)
    _, compiled, states = _fly_both(vehicle, load_scenario("case3"), 600, seed=4, rotors=True)
    assert compiled.compiled
    assert all(np.array_equal(a, b) for a, b in states)


def test_payload_scenario_steps_the_python_way():
    vehicle = load_vehicle("crazyflie_sim")
    _, compiled, states = _fly_both(vehicle, load_scenario("payload_2g_early"), 1200, seed=5)
    assert not compiled.compiled
    assert compiled.payload.attached  # the flight passes the attach at 2 s
    assert all(np.array_equal(a, b) for a, b in states)


@dataclasses.dataclass(frozen=True)
class _WrenchOnly:
    """A source with only ``wrench``: it cannot be traced symbolically."""

    def wrench(self, t_s: float, x: np.ndarray) -> Wrench:
        return Wrench(np.array([0.0, 0.01 * math.sin(t_s), 0.0]), np.zeros(3))


def test_a_source_without_ops_falls_back_to_python():
    vehicle = load_vehicle("crazyflie_sim")
    base = load_scenario("case1")
    scenario = dataclasses.replace(base, disturbance=DisturbanceSum((RollMoment(), _WrenchOnly())))
    _, compiled, states = _fly_both(vehicle, scenario, 200, seed=6)
    assert not compiled.compiled
    assert all(np.array_equal(a, b) for a, b in states)


def test_non_finite_state_raises_like_the_python_plant():
    vehicle = load_vehicle("crazyflie_sim")
    plant = CompiledPlant(vehicle, load_scenario("case1"))
    x = hover_state((0.0, 0.0, 1.0))
    x[10] = 1e200  # ω × Jω overflows within one step
    plant.reset(x)
    with pytest.raises(FloatingPointError, match="non-finite"):
        for _ in range(5):
            plant.step([0.3, 0.0, 0.0, 0.0])
