"""Control: the L1 adaptive module, the MPC back-ends and the six controllers."""
