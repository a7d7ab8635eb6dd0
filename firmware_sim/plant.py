"""The true plant: rigid body + scenario disturbances + slung payload, stepped at a fixed dt.

One step advances the state by ``dt_s`` (2 ms by default, the paper's Sec. IV-A) with the
input ``u = [η, τx, τy, τz]`` held constant (zero-order hold), using the 5th-order
Dormand–Prince solution (``quadcommon.integrators.dopri5_step``, the paper's
"RK45" at a fixed step). The disturbance is evaluated at every Runge–Kutta stage, at the
stage's time and state, so time- and state-dependent cases keep 5th order. While a payload
hangs, its position and velocity are appended to the state (19 numbers) and integrated in
the same step. After each step the quaternion is renormalised to unit length (a projection
that keeps the method's order and stops the slow drift of |q|).

:meth:`Plant.step_rotors` is the firmware emulator's entry: four rotor-speed commands go
through the motor lag and saturation (``MotorBank``) and the mixer, and the resulting mean
wrench over the step is held like ``u`` in :meth:`Plant.step`.

The derivative is plain-float arithmetic (``RigidBody.xdot``, ``components``) because on
13-19 numbers that is several times faster than NumPy; see ``groundstation/bench/plant.py``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from firmware_sim.airframe import VehicleParams
from firmware_sim.disturbances import Wrench
from firmware_sim.payload import (
    PayloadState,
    attach_piece,
    cable_mode_amplification,
    cable_tension_N,
)
from firmware_sim.physics.rigid_body import RigidBody
from firmware_sim.physics.rotors import MotorBank, allocate, mixer_matrix
from firmware_sim.scenario import Scenario
from quadcommon.integrators import dopri5_step_floats
from quadcommon.state import GRAVITY_MPS2, STATE_DIM, hover_state

__all__ = ["Plant"]

_ATTACH_EPS_S = 1e-9  # a piece due at t is attached at the step starting at t (float slack)


class Plant:
    """The simulated true vehicle.

    Parameters
    ----------
    vehicle : true mass, inertia (full 3x3) and rotor constants.
    scenario : disturbances and payload; ``None`` means none.
    dt_s : fixed step, s.
    gravity_mps2 : magnitude of gravity along −z world, m/s².
    """

    def __init__(
        self,
        vehicle: VehicleParams,
        scenario: Scenario | None = None,
        dt_s: float = 0.002,
        gravity_mps2: float = GRAVITY_MPS2,
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be a positive number of seconds, got {dt_s}")
        self.vehicle = vehicle
        self.scenario = scenario if scenario is not None else Scenario.nominal()
        self.dt_s = float(dt_s)
        self.gravity_mps2 = float(gravity_mps2)
        self._body = RigidBody(vehicle.mass_kg, vehicle.inertia, gravity_mps2)
        self._dist = self.scenario.disturbance.components
        self._dist_null = self.scenario.disturbance.is_null
        self._schedule = self.scenario.payload
        if self._schedule is not None:
            growth = cable_mode_amplification(self._schedule, vehicle.mass_kg, self.dt_s)
            if growth > 1.0:
                raise ValueError(
                    f"scenario '{self.scenario.name}': the payload cable is too stiff for "
                    f"dt_s={self.dt_s} (its bounce grows {growth:.4f}x per step); lower "
                    "cable_stiffness_N_per_m, add cable_damping_Ns_per_m, or shorten the step"
                )
        self._mixer = mixer_matrix(vehicle.rotor)
        self._motors = MotorBank(vehicle.rotor)
        self._u = (0.0, 0.0, 0.0, 0.0)
        self._rotors_from_u = False
        self.reset(hover_state())

    # ----------------------------------------------------------------------------- state
    def reset(
        self, x0: ArrayLike, t_s: float = 0.0, rotor_speeds_radps: ArrayLike | None = None
    ) -> None:
        """Start again from state ``x0`` (13) at time ``t_s``.

        The payload starts detached; pieces due by ``t_s`` join at once (the first hanging
        still below the vehicle, the rest lumped with it). The motors start at
        ``rotor_speeds_radps`` or, by default, at the bare vehicle's hover speeds; they only
        advance in :meth:`step_rotors`.
        """
        x0 = np.array(x0, dtype=float)
        if x0.shape != (STATE_DIM,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0 must be 13 finite numbers, got {x0}")
        qn = float(np.linalg.norm(x0[6:10]))
        if qn < 1e-6:
            raise ValueError("x0's quaternion x0[6:10] must be non-zero")
        x0[6:10] /= qn
        self._y = x0
        self._t0 = float(t_s)
        self._k = 0
        self._payload_mass = 0.0
        self._next_piece = 0
        if rotor_speeds_radps is None:
            hover = [self.vehicle.mass_kg * self.gravity_mps2, 0.0, 0.0, 0.0]
            rotor_speeds_radps = allocate(hover, self.vehicle.rotor)
        self._motors.reset(rotor_speeds_radps)
        self._rotors_from_u = False
        self._attach_due()

    def set_state(self, x: ArrayLike) -> None:
        """Replace the vehicle's 13 state numbers now, keeping everything else.

        Unlike :meth:`reset`, the time, the payload (its schedule and, if one hangs, its
        position and velocity), the disturbances and the motor speeds carry on, so an edge
        that moves the vehicle (the emulator's floor) does not restart the scenario. The
        quaternion must be unit to within 1e-3 and is re-normalised; anything further off
        is refused, since it means a caller mixed up the layout or the convention.
        """
        x = np.array(x, dtype=float)
        if x.shape != (STATE_DIM,) or not np.all(np.isfinite(x)):
            raise ValueError(f"x must be 13 finite numbers [p, v, q_wxyz, omega], got {x}")
        qn = math.sqrt(float(x[6:10] @ x[6:10]))
        if abs(qn - 1.0) > 1e-3:
            raise ValueError(
                f"x's quaternion x[6:10] = {x[6:10]} has norm {qn:.6g}, expected a unit "
                "quaternion [qw, qx, qy, qz]"
            )
        x[6:10] /= qn
        y = self._y.copy()
        y[:STATE_DIM] = x
        self._y = y

    @property
    def t_s(self) -> float:
        """Plant time, s (``t0 + k dt``, so it does not accumulate rounding)."""
        return self._t0 + self._k * self.dt_s

    @property
    def x(self) -> np.ndarray:
        """(13,) vehicle state ``[p, v, q_wxyz, ω_body]`` (a copy)."""
        return self._y[:STATE_DIM].copy()

    @property
    def rotor_speeds_radps(self) -> np.ndarray:
        """(4,) rotor speeds M1..M4, rad/s: the motor states after :meth:`step_rotors`, or
        the (saturated) allocation of the last ``u`` after :meth:`step`."""
        if self._rotors_from_u:
            return allocate(np.array(self._u), self.vehicle.rotor)
        return self._motors.omega_radps

    @property
    def payload(self) -> PayloadState | None:
        """The slung payload, or None if the scenario has none."""
        if self._schedule is None:
            return None
        if self._payload_mass == 0.0:
            below = self._y[0:3] - np.array([0.0, 0.0, self._schedule.cable_length_m])
            return PayloadState(below, self._y[3:6].copy(), 0.0, False)
        y = self._y
        return PayloadState(y[13:16].copy(), y[16:19].copy(), self._payload_mass, True)

    def set_payload_state(self, position_m: ArrayLike, velocity_mps: ArrayLike) -> None:
        """Move the hanging payload (world position, m, and velocity, m/s), e.g. to start a
        swing; only while a payload hangs."""
        if self._payload_mass == 0.0:
            raise RuntimeError("no payload hangs from the vehicle yet")
        p = np.asarray(position_m, dtype=float)
        v = np.asarray(velocity_mps, dtype=float)
        if p.shape != (3,) or v.shape != (3,) or not np.all(np.isfinite(np.r_[p, v])):
            raise ValueError("payload position and velocity must be 3 finite numbers each")
        self._y[13:16] = p
        self._y[16:19] = v

    # ---------------------------------------------------------------------------- forces
    def disturbance_wrench(self) -> Wrench:
        """The scenario's wrench at the current (t, x), excluding the payload."""
        return Wrench.from_components(self._dist(self.t_s, self._y.tolist()))

    def payload_force_world_N(self) -> np.ndarray:
        """Cable force on the vehicle now, world frame, N (zeros if no payload hangs)."""
        if self._payload_mass == 0.0:
            return np.zeros(3)
        s = self._y.tolist()
        tension, ex, ey, ez = cable_tension_N(
            self._schedule,  # type: ignore[arg-type]
            (s[13] - s[0], s[14] - s[1], s[15] - s[2]),
            (s[16] - s[3], s[17] - s[4], s[18] - s[5]),
        )
        return np.array([tension * ex, tension * ey, tension * ez])

    # ------------------------------------------------------------------------- stepping
    def _attach_due(self) -> None:
        sched = self._schedule
        if sched is None:
            return
        t = self.t_s
        while (
            self._next_piece < len(sched.pieces)
            and sched.pieces[self._next_piece].attach_time_s <= t + _ATTACH_EPS_S
        ):
            piece = sched.pieces[self._next_piece]
            current = self.payload
            new = attach_piece(sched, current, piece, self._y[0:3], self._y[3:6], self.gravity_mps2)
            self._y = np.concatenate([self._y[:STATE_DIM], new.position_m, new.velocity_mps])
            self._payload_mass = new.mass_kg
            self._next_piece += 1

    def _xdot(self, t: float, s: list[float]) -> list[float]:
        """ẋ (13 or 19 floats) at time ``t`` and state ``s`` (a list of floats)."""
        eta, tx, ty, tz = self._u
        if self._dist_null:
            fx = fy = fz = mx = my = mz = 0.0
        else:
            fx, fy, fz, mx, my, mz = self._dist(t, s)
        mp = self._payload_mass
        if mp == 0.0:
            return self._body.xdot(s, eta, tx, ty, tz, fx, fy, fz, mx, my, mz)
        tension, ex, ey, ez = cable_tension_N(
            self._schedule,  # type: ignore[arg-type]
            (s[13] - s[0], s[14] - s[1], s[15] - s[2]),
            (s[16] - s[3], s[17] - s[4], s[18] - s[5]),
        )
        cx, cy, cz = tension * ex, tension * ey, tension * ez
        d = self._body.xdot(s, eta, tx, ty, tz, fx + cx, fy + cy, fz + cz, mx, my, mz)
        inv = 1.0 / mp
        d += (s[16], s[17], s[18], -cx * inv, -cy * inv, -cz * inv - self.gravity_mps2)
        return d

    def _advance(self) -> None:
        # Plain floats: on 13-19 numbers this is about twice as fast as the NumPy step and
        # gives the same bits (see dopri5_step_floats).
        ys = dopri5_step_floats(self._xdot, self.t_s, self._y.tolist(), self.dt_s)
        if not all(map(math.isfinite, ys)):
            raise FloatingPointError(f"plant state became non-finite at t={self.t_s:.4f} s")
        self._take_step(np.array(ys))

    def _take_step(self, y: np.ndarray) -> None:
        """Make ``y``, one Dormand–Prince step from the current state, the state: its
        quaternion renormalised, the clock advanced, pieces of payload due attached."""
        q = y[6:10]
        y[6:10] = q / math.sqrt(float(q @ q))
        self._y = y
        self._k += 1
        self._attach_due()

    def step(self, u: ArrayLike) -> None:
        """Advance ``dt_s`` with ``u = [η N, τx, τy, τz N·m]`` (body) held constant."""
        eta, tx, ty, tz = (float(a) for a in np.asarray(u, dtype=float).reshape(4))
        if not (math.isfinite(eta + tx + ty + tz)):
            raise ValueError(f"u must be finite, got {[eta, tx, ty, tz]}")
        self._u = (eta, tx, ty, tz)
        self._rotors_from_u = True
        self._advance()

    def step_rotors(self, omega_cmd_radps: ArrayLike) -> None:
        """Advance ``dt_s`` from four rotor-speed commands (rad/s, M1..M4): saturation and
        motor lag, then the mixer; the step holds the motors' mean wrench over the step."""
        w = omega_cmd_radps
        if not isinstance(w, np.ndarray) or w.dtype != np.float64:
            w = np.asarray(w, dtype=float)
        if w.shape != (4,):
            raise ValueError(f"omega_cmd_radps must be 4 finite numbers, got {w}")
        cmd = w.tolist()
        mean_sq = np.array(self._motors.step_floats(cmd, self.dt_s))
        u = self._mixer @ (self.vehicle.rotor.k_f_N_per_radps2 * mean_sq)
        self._u = tuple(u.tolist())  # type: ignore[assignment]
        self._rotors_from_u = False
        self._advance()

    def run(self, u: ArrayLike, n_steps: int) -> np.ndarray:
        """Take ``n_steps`` steps with the same ``u``; return the (n_steps+1, 13) states."""
        out = np.empty((n_steps + 1, STATE_DIM))
        out[0] = self.x
        for k in range(n_steps):
            self.step(u)
            out[k + 1] = self._y[:STATE_DIM]
        return out
