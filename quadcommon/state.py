"""Layout of the 13-number rigid-body state and the 4-number wrench input.

``x = [p(3) m world ENU, v(3) m/s world ENU, q_wxyz(4) body->world, omega(3) rad/s body FLU]``
``u = [eta N (collective thrust along body z), tau_x, tau_y, tau_z N·m (body)]``
"""

from __future__ import annotations

import numpy as np

POS = slice(0, 3)
VEL = slice(3, 6)
QUAT = slice(6, 10)
OMEGA = slice(10, 13)
STATE_DIM = 13
INPUT_DIM = 4
GRAVITY_MPS2 = 9.81  # m/s², standard value used by the paper's authors' code


def hover_state(position_m=(0.0, 0.0, 0.0), yaw_rad: float = 0.0) -> np.ndarray:
    """State at rest at ``position_m`` with the given yaw."""
    x = np.zeros(STATE_DIM)
    x[POS] = position_m
    x[QUAT] = [np.cos(yaw_rad / 2), 0.0, 0.0, np.sin(yaw_rad / 2)]
    return x
