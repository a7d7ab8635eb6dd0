"""Software-in-the-loop vehicle emulator: the true quadrotor, its disturbances and payload,
Crazyflie-like on-board controllers, and (later) the MAVLink and mocap edges.

Conventions (docs/conventions.md): world ENU, body FLU, quaternion scalar-first body->world,
state ``x = [p(3), v(3), q_wxyz(4), omega_body(3)]``, SI units.
"""
