"""The MPC's wall-clock budget when simulated time waits for the controller (lockstep)."""

__all__ = ["LOCKSTEP_BUDGET_S"]

LOCKSTEP_BUDGET_S = 10.0
"""MPC budget per step for lockstep and in-process flights, s: simulated time does not pass
while the controller computes, so the realtime budget would only make results depend on the
machine's load. Pass it as ``build_controller(..., mpc_budget_s=LOCKSTEP_BUDGET_S)``."""
