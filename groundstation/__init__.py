"""L1-KNODE-MPC ground station: models, learning, L1 adaptation, MPC, the station loop and
the paper's experiments. Conventions as in ``quadcommon`` (ENU/FLU, scalar-first quaternions)."""
