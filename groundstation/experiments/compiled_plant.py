"""The simulation study's plant step, compiled: the same arithmetic as ``Plant``, in C.

:class:`~firmware_sim.plant.Plant` steps in plain Python floats, about 40–90 µs per 2 ms step,
which is a third of an MPC flight of the study and a tenth of an online-learning one
(docs/performance.md, "Simulation sweep"). Its derivative is written once for any arithmetic
(``RigidBody.xdot``, the sources' ``components(t_s, s, ops)``, ``dopri5_step_floats``), so
the same code run on CasADi SX symbols gives the Dormand–Prince step as one expression,
compiled with gcc (:mod:`groundstation.codegen`, cached on disk). Built without CasADi's
on-the-fly simplification and compiled at ``-O2 -ffp-contract=off`` for the x86-64 baseline,
the C code performs the same IEEE-754 operations in the same order and calls the same ``sin``
and ``cos``; the quaternion is renormalised by the Python plant's own code afterwards. The
two plants agree bit for bit (``tests/test_compiled_plant.py``). A flags override
(``$L1KNODE_CODEGEN_FLAGS``) replaces these flags, as for every compiled library; with one
that lets gcc fuse multiply-adds (``-march=native`` without ``-ffp-contract=off``) the two
agree to rounding only.

Only a vehicle without a payload is compiled (the payload's attach schedule and cable are
Python): a scenario with a payload, a disturbance source that has only ``wrench``, or a
machine without a C compiler steps the Python way.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from firmware_sim.airframe import VehicleParams
from firmware_sim.plant import Plant
from firmware_sim.scenario import Scenario
from groundstation.codegen import bind_buffers, compile_functions, find_compiler
from quadcommon.integrators import dopri5_step_floats
from quadcommon.state import GRAVITY_MPS2, STATE_DIM

__all__ = ["PLANT_CODEGEN_FLAGS", "CompiledPlant", "plant_step_function"]

#: No fused multiply-adds and no target beyond x86-64: the Python plant's roundings exactly.
PLANT_CODEGEN_FLAGS = ("-O2", "-ffp-contract=off")

# The compiled steps of this process, by everything that determines them.
_STEPS: dict[tuple, ca.Function] = {}


def plant_step_function(plant: Plant) -> ca.Function | None:
    """``plant_step(t, y, u) -> y_next``: one Dormand–Prince step of ``plant`` without a
    payload (before the quaternion's renormalisation), compiled; None when it cannot be built
    (a payload, an uncompilable source, no C compiler)."""
    scenario = plant.scenario
    if scenario.payload is not None or find_compiler() is None:
        return None  # CasADi's virtual machine would be no faster than the Python plant
    body, dist, dt = plant._body, scenario.disturbance, plant.dt_s
    t, y, u = ca.SX.sym("t"), ca.SX.sym("y", STATE_DIM), ca.SX.sym("u", 4)
    eta, tx, ty, tz = (u[i] for i in range(4))
    null = dist.is_null

    def xdot(ts, s):
        if null:
            return body.xdot(s, eta, tx, ty, tz)
        return body.xdot(s, eta, tx, ty, tz, *dist.components(ts, s, ca))

    # CasADi folds constants on the fly, c1 * (c2 * x) -> (c1 c2) x, which rounds otherwise
    # than the Python plant; off while the step is built (the option is process-wide).
    simplify = ca.GlobalOptions.getSimplificationOnTheFly()
    ca.GlobalOptions.setSimplificationOnTheFly(False)
    try:
        ys = dopri5_step_floats(xdot, t, [y[i] for i in range(STATE_DIM)], dt)
        y_next = ca.vertcat(*ys)
    except TypeError:  # a source without components(t_s, s, ops)
        return None
    finally:
        ca.GlobalOptions.setSimplificationOnTheFly(simplify)
    fn = ca.Function("plant_step", [t, y, u], [y_next], ["t", "y", "u"], ["y_next"])
    return compile_functions("plant", [fn], flags=PLANT_CODEGEN_FLAGS)["plant_step"]


class CompiledPlant(Plant):
    """:class:`Plant` whose payload-free steps run the compiled function (module docstring).

    Everything else (reset, state, disturbance wrench, rotor steps) is the Python plant's.
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        scenario: Scenario | None = None,
        dt_s: float = 0.002,
        gravity_mps2: float = GRAVITY_MPS2,
    ) -> None:
        super().__init__(vehicle, scenario, dt_s, gravity_mps2)
        key = (repr(vehicle), repr(self.scenario), self.dt_s, self.gravity_mps2)
        if key not in _STEPS:
            _STEPS[key] = plant_step_function(self)
        fn = _STEPS[key]
        self._t_in = np.zeros(1)
        self._y_in = np.zeros(STATE_DIM)
        self._u_in = np.zeros(4)
        self._y_out = np.zeros(STATE_DIM)
        self._step_fn = None
        if fn is not None:
            self._step_fn = bind_buffers(
                fn, {"t": self._t_in, "y": self._y_in, "u": self._u_in}, {"y_next": self._y_out}
            )

    @property
    def compiled(self) -> bool:
        """Whether the steps run compiled (False: a payload, an uncompilable source or no C
        compiler)."""
        return self._step_fn is not None

    def _advance(self) -> None:
        if self._step_fn is None or self._payload_mass != 0.0:
            super()._advance()
            return
        self._t_in[0] = self.t_s
        self._y_in[:] = self._y
        self._u_in[:] = self._u
        self._step_fn()
        if not math.isfinite(self._y_out.sum()):
            raise FloatingPointError(f"plant state became non-finite at t={self.t_s:.4f} s")
        self._take_step(self._y_out.copy())
