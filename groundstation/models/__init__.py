"""Dynamics models: the nominal quadrotor (eq. 1/3) and the KNODE residual (eq. 5)."""
